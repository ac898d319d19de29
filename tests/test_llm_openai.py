"""OpenAI-compatible client against the real `dvvln serve` server (thread and
subprocess), including injected 503s, refused requests and dead ports."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time

import httpx
import pytest
import torch

from dvvln.llm.hf import HFBackend
from dvvln.llm.openai_compat import BackendError, OpenAICompatBackend
from dvvln.llm.server import make_server
from dvvln.llm.tiny import build_tiny_llama

from tests.servers import loopback_servers

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py

PROMPTS = ["Walk past the kitchen", "Action:", "Answer: ", "Go", "Turn left at the painting"]


@pytest.fixture(scope="module")
def tiny_dir(tmp_path_factory):
    return build_tiny_llama(tmp_path_factory.mktemp("tiny") / "model", seed=3)


@pytest.fixture(scope="module")
def local(tiny_dir):
    return HFBackend(tiny_dir, device="cpu", dtype="fp32", autocast=False, batch_size=8)


@pytest.fixture
def server_factory(local):
    with loopback_servers(lambda **options: make_server(local, "tiny", **options)) as start:
        yield start


def test_remote_equals_local(server_factory, local):
    server = server_factory()
    with OpenAICompatBackend(server.url, prompts_per_request=2, concurrency=3) as client:
        assert client.model == "tiny"  # discovered from /v1/models
        remote = client.generate(PROMPTS, n=3, temperature=1.0, top_p=0.9, max_new_tokens=6, seed=9)
        assert remote == local.generate(PROMPTS, n=3, temperature=1.0, top_p=0.9, max_new_tokens=6, seed=9)
        greedy = client.generate(PROMPTS, n=2, max_new_tokens=5)
        assert greedy == local.generate(PROMPTS, n=2, max_new_tokens=5)
        continuations = [" the stairs", " C.", "True", "ward", ""]
        assert client.score(PROMPTS, continuations) == pytest.approx(local.score(PROMPTS, continuations), abs=1e-4)
        probs = client.score_choices("Answer:", [" True", " False"])
        assert probs == pytest.approx(local.score_choices("Answer:", [" True", " False"]), abs=1e-4)
        assert client.usage.calls == 4 and client.usage.generated_tokens > 0
        assert client.retries == 0


def test_stop_strings_beyond_the_api_limit_are_applied_client_side(server_factory, local):
    server = server_factory()
    full = local.generate(PROMPTS[:1], max_new_tokens=12)[0][0]
    stops = ["\u2603", "\u2604", "\u2605", "\u2606", full[3:5]]
    with OpenAICompatBackend(server.url) as client:
        assert client.generate(PROMPTS[:1], max_new_tokens=12, stop=stops)[0][0] == full[: full.find(full[3:5])]


def test_injected_failures_are_retried(server_factory, local):
    server = server_factory(fail_rate=0.3, fail_seed=4)
    with OpenAICompatBackend(server.url, model="tiny", prompts_per_request=1, backoff=0.0, max_retries=12) as client:
        out = client.generate(PROMPTS, n=2, temperature=0.8, max_new_tokens=4, seed=1)
        assert out == local.generate(PROMPTS, n=2, temperature=0.8, max_new_tokens=4, seed=1)
        assert client.retries > 0 and server.failures == client.retries


def test_gives_up_after_max_retries(server_factory):
    server = server_factory(fail_rate=0.99, fail_seed=0)
    with OpenAICompatBackend(server.url, model="tiny", max_retries=2, backoff=0.0) as client:
        with pytest.raises(BackendError, match="gave up after 3 attempts.*503"):
            client.generate(PROMPTS[:1], max_new_tokens=2)
        assert client.retries == 2


def test_client_errors_are_not_retried(server_factory):
    server = server_factory()
    with OpenAICompatBackend(server.url, model="other-model", backoff=0.0) as client:
        with pytest.raises(BackendError, match="HTTP 400.*unknown model"):
            client.generate(PROMPTS[:1], max_new_tokens=2)
        assert client.retries == 0
    response = httpx.post(f"{server.url}/completions", json={"prompt": "x", "n": 0})
    assert response.status_code == 400 and "'n'" in response.json()["error"]["message"]
    response = httpx.post(f"{server.url}/completions", content=b"{oops")
    assert response.status_code == 400
    assert httpx.get(f"{server.url}/nothing").status_code == 404


def test_connection_errors_retry_then_fail():
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    with OpenAICompatBackend(f"http://127.0.0.1:{port}/v1", model="m", max_retries=2, backoff=0.01) as client:
        with pytest.raises(BackendError, match="gave up after 3 attempts.*ConnectError"):
            client.generate(["x"], max_new_tokens=1)
        assert client.retries == 2


def test_api_key_from_environment(server_factory, monkeypatch):
    server = server_factory(api_key="s3cret")
    monkeypatch.delenv("DVVLN_API_KEY", raising=False)
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    with OpenAICompatBackend(server.url, model="tiny") as client:
        with pytest.raises(BackendError, match="HTTP 401"):
            client.generate(["x"], max_new_tokens=1)
    monkeypatch.setenv("DVVLN_API_KEY", "s3cret")
    with OpenAICompatBackend(server.url, model="tiny") as client:
        assert len(client.generate(["x"], max_new_tokens=1)[0]) == 1


SERVE_SCRIPT = (
    "import typer\n"
    "from dvvln.cli import serve\n"
    "app = typer.Typer()\n"
    "@app.callback()\n"
    "def main():\n"
    "    pass\n"
    "serve.register(app)\n"
    "app()\n"
)


def test_serve_command_in_a_subprocess(tiny_dir, local):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    process = subprocess.Popen(
        [sys.executable, "-c", SERVE_SCRIPT, "serve", "--model", str(tiny_dir), "--port", "0",
         "--device", "cpu", "--dtype", "fp32", "--autocast", "off", "--threads", "1",
         "--fail-rate", "0.3", "--fail-seed", "2",
         "--served-model-name", "tiny-sub"],
        stderr=subprocess.PIPE, text=True, env=env,
    )
    try:
        url = None
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            line = process.stderr.readline()
            if not line:
                if process.poll() is not None:
                    break
                continue
            if line.startswith("serving "):
                url = line.split(" at ")[-1].strip()
                break
        assert url, "server did not start"
        health = httpx.get(url.replace("/v1", "/health")).json()
        assert health == {"status": "ok", "model": "tiny-sub"}
        with OpenAICompatBackend(url, backoff=0.0, prompts_per_request=1) as client:
            out = client.generate(PROMPTS, n=2, temperature=1.0, max_new_tokens=5, seed=3)
            assert out == local.generate(PROMPTS, n=2, temperature=1.0, max_new_tokens=5, seed=3)
            assert client.model == "tiny-sub"
            assert client.retries > 0
        models = httpx.get(f"{url}/models")
        assert models.status_code in (200, 503)
        if models.status_code == 200:
            assert json.loads(models.text)["data"][0]["id"] == "tiny-sub"
    finally:
        process.terminate()
        process.wait(timeout=30)
        process.stderr.close()


def test_a_served_adapter_lends_its_prompt_settings_to_the_client(server_factory):
    """`--backend openai --adapter r2r` against a server of the merged adapter: the
    weights stay on the server, but prompts and lettering follow the adapter's config."""
    from dvvln.eval.backends import make_backend
    from dvvln.eval.setup import EvalSettings, make_navigator, prompt_example_for

    server = server_factory()
    plain = make_backend("openai", base_url=server.url)
    served = make_backend("openai", base_url=server.url, adapter="r2r")
    try:
        assert plain.adapter_config is None
        assert served.adapter_config["option_order"] == "straight-first"
        settings = EvalSettings(selector="greedy")
        assert prompt_example_for(plain, settings) is True  # a bare model needs the example
        assert prompt_example_for(served, settings) is False  # the r2r adapter was trained without it
        assert make_navigator(served, settings).config.option_order == "straight-first"
        assert make_navigator(plain, settings).config.option_order is None
        assert served.generate(PROMPTS[:2], n=1, max_new_tokens=3) == plain.generate(PROMPTS[:2], n=1, max_new_tokens=3)
    finally:
        plain.close()
        served.close()
