"""The chat backend against the real `dvvln serve` chat endpoint on 127.0.0.1 (tiny
random model with a chat template; one slow test with the embedded SmolLM2), the
chat form of the prompts, and `dvvln eval --backend openai-chat` end to end."""

from __future__ import annotations

import json
import threading
import warnings
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import httpx
import pytest
from typer.testing import CliRunner

from dvvln.agent.prompts import (build_mev_prompt, build_navigation_prompt, chat_messages, letter_options,
                                 mask_entity, prompt_from_messages, tfv_prompt_from_navigation, IN_CONTEXT_EXAMPLE,
                                 MEV_TASK_LINE, NAVIGATION_TASK_LINE, TFV_QUESTION)
from dvvln.llm.hf import HFBackend
from dvvln.llm.openai_chat import OpenAIChatBackend
from dvvln.llm.openai_compat import BackendError
from dvvln.llm.server import CompletionServer, CompletionService, make_server
from dvvln.llm.tiny import build_tiny_llama, build_tiny_tokenizer

from tests.servers import loopback_servers

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py

CHATML = ("{% for m in messages %}<|im_start|>{{ m['role'] }}\n{{ m['content'] }}<|im_end|>\n{% endfor %}"
          "{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}")
OPTIONS = letter_options(["stop", "go forward to <a sofa>", "turn left to <a door>"])
SECRET = "sk-test-7f3a9c2e51d04b8b"


@pytest.fixture(scope="module")
def chat_dir(tmp_path_factory):
    tokenizer = build_tiny_tokenizer()
    tokenizer.chat_template = CHATML
    return build_tiny_llama(tmp_path_factory.mktemp("tiny-chat") / "model", seed=5, tokenizer=tokenizer)


@pytest.fixture(scope="module")
def local(chat_dir):
    return HFBackend(chat_dir, device="cpu", dtype="fp32", autocast=False, batch_size=8)


@pytest.fixture
def serve(local):
    def make(service=None, **options):
        return make_server(local, "tiny-chat", **options) if service is None else CompletionServer(service, **options)

    with loopback_servers(make) as start:
        yield start


def rendered(local, prompt):
    return local.tokenizer.apply_chat_template(chat_messages(prompt), tokenize=False, add_generation_prompt=True)


def navigation(example=True, history=("go forward to <a rug>",)):
    return build_navigation_prompt("Walk past the sofa and stop at the door.", OPTIONS, list(history), example)


# -- the prompts as messages ---------------------------------------------------------------

def test_chat_messages_carry_the_completion_prompts_content():
    nav = navigation()
    tfv = tfv_prompt_from_navigation(nav, "Prediction: door. View match: C supports the prediction. Action: C.")
    mev = build_mev_prompt(mask_entity("Walk past the sofa and stop at the door.", "door"), OPTIONS, [], OPTIONS[2])
    for prompt in (nav, navigation(example=False, history=()), tfv, mev, "any other text"):
        assert prompt_from_messages(chat_messages(prompt)) == prompt  # same content, both ways
    messages = chat_messages(nav)
    assert [m["role"] for m in messages] == ["system", "user", "assistant", "user"]
    assert messages[0]["content"] == NAVIGATION_TASK_LINE
    assert messages[1]["content"] + "\nOutput: " + messages[2]["content"] == IN_CONTEXT_EXAMPLE
    assert messages[3]["content"].startswith("Input: Instruction: Walk past the sofa")
    assert [m["role"] for m in chat_messages(navigation(example=False))] == ["system", "user"]  # --no-example
    tfv_messages = chat_messages(tfv)
    assert tfv_messages[:4] == messages and tfv_messages[4]["role"] == "assistant"
    assert tfv_messages[4]["content"].startswith("Prediction: door.") and tfv_messages[5]["content"] == TFV_QUESTION
    mev_messages = chat_messages(mev)
    assert mev_messages[0]["content"] == MEV_TASK_LINE and "[MASK]" in mev_messages[1]["content"]
    assert mev_messages[1]["content"].endswith("Action taken: C. turn left to <a door>")


# -- the chat endpoint and the client ------------------------------------------------------

def test_chat_answers_are_the_local_backend_on_the_rendered_prompt(serve, local, tmp_path):
    server = serve()
    prompts = [navigation(), navigation(example=False), "Go"]
    with OpenAIChatBackend(server.url, messages=chat_messages, concurrency=3) as client:
        assert client.model == "tiny-chat"
        sampled = client.generate(prompts, n=3, temperature=1.0, top_p=0.9, max_new_tokens=6, seed=9)
        texts = [rendered(local, p) for p in prompts]
        assert sampled == local.generate(texts, n=3, temperature=1.0, top_p=0.9, max_new_tokens=6, seed=9)
        assert client.generate(prompts, n=3, temperature=1.0, top_p=0.9, max_new_tokens=6, seed=9) == sampled
        assert client.generate(prompts, n=3, temperature=1.0, top_p=0.9, max_new_tokens=6, seed=10) != sampled
        assert client.generate(prompts[:1], n=2, max_new_tokens=5) == local.generate(texts[:1], n=2, max_new_tokens=5)
        assert client.usage.requests == 3 * 3 + 1 and client.usage.cache_hits == 0  # one request per prompt
        assert client.usage.generated_tokens > 0 and client.retries == 0


def test_top_logprobs_give_closed_set_probabilities(serve, local):
    server = serve()
    body = httpx.post(f"{server.url}/chat/completions", json={
        "messages": [{"role": "user", "content": "Go"}], "max_tokens": 1, "temperature": 0,
        "logprobs": True, "top_logprobs": 5}).json()
    tops = body["choices"][0]["logprobs"]["content"][0]["top_logprobs"]
    assert len(tops) == 5 and [t["logprob"] for t in tops] == sorted((t["logprob"] for t in tops), reverse=True)
    first, second = tops[0]["token"], tops[1]["token"]
    with OpenAIChatBackend(server.url) as client:
        remote = client.score_choices("Go", [first, second])
        assert remote[0] > remote[1] and sum(remote) == pytest.approx(1.0)
        assert remote == pytest.approx(local.score_choices(rendered(local, "Go"), [first, second]), abs=1e-4)
        client.require_scores("tfv-ev", continuations=False)  # the server returns top_logprobs
        with pytest.raises(BackendError, match="dual-ev.*tiny-chat"):
            client.require_scores("dual-ev", continuations=True)
        with pytest.raises(BackendError, match="cannot score a given continuation"):
            client.score(["Go"], [" on"])


def test_dual_ev_fails_at_start_with_a_chat_server(serve):
    from dvvln.eval.backends import make_backend
    from dvvln.eval.setup import EvalSettings, make_navigator

    server = serve()
    backend = make_backend("openai-chat", base_url=server.url)
    with pytest.raises(ValueError, match=rf"selector dual-ev.*{server.url}"):
        make_navigator(backend, EvalSettings(selector="dual-ev"))
    assert make_navigator(backend, EvalSettings(selector="dual")).config.in_context_example is True
    assert make_navigator(backend, EvalSettings(selector="dual", in_context_example=False)).config.in_context_example \
        is False
    backend.close()


def test_a_server_without_n_is_asked_once_per_sample(serve, local):
    server = serve(CompletionService(local, "tiny-chat", max_n=1))  # answers 400 "field 'n' must be <= 1"
    with OpenAIChatBackend(server.url) as client:
        with pytest.warns(RuntimeWarning, match="once per sample") as caught:
            out = client.generate(["Go", "Turn"], n=3, temperature=1.0, max_new_tokens=5, seed=4)
            again = client.generate(["Go"], n=2, temperature=1.0, max_new_tokens=5, seed=4)
        assert len([w for w in caught if "once per sample" in str(w.message)]) == 1  # said once
        for prompt, samples in zip(["Go", "Turn"], out):
            expected = [local.generate([rendered(local, prompt)], n=1, temperature=1.0, max_new_tokens=5,
                                       seed=4 + i)[0][0] for i in range(3)]
            assert samples == expected
        assert again == [out[0][:2]]


class Counting(CompletionService):
    """The real service, counting the chat requests it answers."""

    requests = 0

    def chat(self, body):
        Counting.requests += 1
        return super().chat(body)


class FewerChoices(CompletionService):
    """A real server that returns one choice whatever ``n`` asks (as some do)."""

    def chat(self, body):
        answer = super().chat(body)
        answer["choices"] = answer["choices"][:1]
        return answer


def test_a_server_returning_fewer_choices_is_asked_once_per_sample(serve, local):
    server = serve(FewerChoices(local, "tiny-chat"))
    with OpenAIChatBackend(server.url) as client, warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = client.generate(["Go"], n=2, temperature=1.0, max_new_tokens=5, seed=2)
    assert any("answered 1" in str(w.message) for w in caught)
    assert out[0][1] == local.generate([rendered(local, "Go")], n=1, temperature=1.0, max_new_tokens=5, seed=3)[0][0]


def test_the_cache_answers_a_rerun_without_requests(serve, tmp_path):
    server = serve()
    prompts = [navigation(), "Go"]
    with OpenAIChatBackend(server.url, cache=tmp_path / "cache") as client:
        first = client.generate(prompts, n=2, temperature=1.0, max_new_tokens=5, seed=1)
        assert client.usage.requests == 2 and client.usage.cache_hits == 0
    with OpenAIChatBackend(server.url, cache=tmp_path / "cache") as client:
        assert client.generate(prompts, n=2, temperature=1.0, max_new_tokens=5, seed=1) == first
        assert client.usage.requests == 0 and client.usage.cache_hits == 4
        assert client.usage.cache_counts() == {"cache_hits": 4, "requests": 0}
        assert client.usage.prompt_tokens == 0  # nothing paid
        client.generate(prompts, n=2, temperature=1.0, max_new_tokens=5, seed=2)  # another seed: asked
        assert client.usage.requests == 2
    for entry in (tmp_path / "cache").rglob("*.json"):
        entry.write_text(entry.read_text()[:20])  # torn
    with OpenAIChatBackend(server.url, cache=tmp_path / "cache") as client:
        assert client.generate(prompts, n=2, temperature=1.0, max_new_tokens=5, seed=1) == first
        assert client.usage.requests == 2 and client.cache.torn == 4  # ignored, asked again


def test_injected_failures_are_retried(serve, local):
    server = serve(fail_rate=0.4, fail_seed=1)
    with OpenAIChatBackend(server.url, model="tiny-chat", backoff=0.0, max_retries=12) as client:
        out = client.generate(["Go", "Turn", "Walk"], n=2, temperature=1.0, max_new_tokens=4, seed=3)
        texts = [rendered(local, p) for p in ["Go", "Turn", "Walk"]]
        assert out == local.generate(texts, n=2, temperature=1.0, max_new_tokens=4, seed=3)
        assert client.retries > 0 and client.retries == server.failures


class Answers(BaseHTTPRequestHandler):
    """A real server answering outside the protocol: the body a path names."""

    BODIES = {"/nochoices/v1/chat/completions": b'{"id": "x"}', "/notjson/v1/chat/completions": b"<html>oops",
              "/toomany/v1/chat/completions": json.dumps({"choices": [
                  {"index": i, "message": {"role": "assistant", "content": "x"}} for i in range(3)]}).encode(),
              "/nocontent/v1/chat/completions": b'{"choices": [{"index": 0, "message": {"content": 3}}]}',
              "/echo/v1/chat/completions": b""}

    def do_POST(self):  # noqa: N802
        self.rfile.read(int(self.headers.get("Content-Length") or 0))
        if self.path.startswith("/echo"):  # an error that quotes the key it was sent
            body = json.dumps({"error": {"message": f"bad key {self.headers['Authorization']}"}}).encode()
            status = 401
        else:
            body, status = self.BODIES[self.path], 200
        self.send_response(status)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *args):
        pass


def test_answers_outside_the_protocol_name_the_field(monkeypatch):
    monkeypatch.setenv("MY_CHAT_KEY", SECRET)
    server = ThreadingHTTPServer(("127.0.0.1", 0), Answers)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    base = f"http://127.0.0.1:{server.server_address[1]}"
    try:
        for path, pattern in (("nochoices", "'choices'"), ("notjson", "not JSON"), ("toomany", "n=2.*3"),
                              ("nocontent", r"choices\[0\].message.content")):
            with OpenAIChatBackend(f"{base}/{path}/v1", model="m", max_retries=0) as client:
                with pytest.raises(BackendError, match=pattern):
                    client.generate(["x"], n=2, temperature=1.0, max_new_tokens=2)
        with OpenAIChatBackend(f"{base}/echo/v1", model="m", api_key_env="MY_CHAT_KEY") as client:
            with pytest.raises(BackendError, match="HTTP 401") as raised:
                client.generate(["x"], max_new_tokens=2)
        assert SECRET not in str(raised.value) and "***" in str(raised.value)
        with pytest.raises(BackendError, match="UNSET_KEY_VAR"):
            OpenAIChatBackend(base, api_key_env="UNSET_KEY_VAR")
    finally:
        server.shutdown()
        server.server_close()


def test_eval_end_to_end_over_chat_with_a_key_and_the_cache(serve, local, line_world, tmp_path, monkeypatch, capsys):
    from dvvln.cli import app

    monkeypatch.setenv("MY_CHAT_KEY", SECRET)
    server = serve(Counting(local, "tiny-chat"), api_key=SECRET)
    Counting.requests = 0
    args = ["eval", "--data", str(line_world), "--split", "val_seen", "--selector", "dual", "--backend", "openai-chat",
            "--base-url", server.url, "--api-key-env", "MY_CHAT_KEY", "--K", "2", "--P", "2", "--limit", "2",
            "--max-new-tokens", "6", "--seed", "3", "--temperature", "1.0"]
    first = CliRunner().invoke(app, args + ["--out", str(tmp_path / "runs" / "a")])
    assert first.exit_code == 0, first.output
    paid = Counting.requests
    assert paid > 0 and json.loads((tmp_path / "runs" / "a" / "metrics.json").read_text())["decisions"] > 0
    assert (tmp_path / "runs" / ".dvvln-cache").is_dir()  # beside the run folder
    again = CliRunner().invoke(app, args + ["--out", str(tmp_path / "runs" / "b")])
    assert again.exit_code == 0, again.output
    assert Counting.requests == paid  # nothing asked twice
    assert (tmp_path / "runs" / "b" / "submission.json").read_text() == \
        (tmp_path / "runs" / "a" / "submission.json").read_text()
    no_cache = CliRunner().invoke(app, args + ["--no-cache", "--out", str(tmp_path / "runs" / "c")])
    assert no_cache.exit_code == 0, no_cache.output
    assert Counting.requests == 2 * paid
    refused = CliRunner().invoke(app, [a if a != "dual" else "dual-ev" for a in args] + ["--out", str(tmp_path / "d")])
    assert refused.exit_code == 2 and "dual-ev" in refused.output and server.url in refused.output
    captured = capsys.readouterr()
    seen = [first.output, again.output, no_cache.output, refused.output, captured.out, captured.err]
    seen += [p.read_text(errors="replace") for p in tmp_path.rglob("*") if p.is_file()]
    assert not [text for text in seen if SECRET in text]  # never in a log, a run folder or the cache


@pytest.mark.slow
def test_the_embedded_model_over_chat():
    from dvvln.agent.parser import parse_cot

    embedded = HFBackend("embedded", device="cpu", dtype="fp32", autocast=False, threads=1)
    server = make_server(embedded, "smollm2")
    server.start_background()
    try:
        prompt = navigation()
        with OpenAIChatBackend(server.url, messages=chat_messages) as client:
            out = client.generate([prompt], n=2, temperature=0.7, max_new_tokens=24, seed=5, stop=("\n",))
            local_text = embedded.tokenizer.apply_chat_template(chat_messages(prompt), tokenize=False,
                                                                add_generation_prompt=True)
            assert out == embedded.generate([local_text], n=2, temperature=0.7, max_new_tokens=24, seed=5,
                                            stop=("\n",))
            assert all(isinstance(parse_cot(text, "ABC").valid, bool) for text in out[0])
            p_true, p_false = client.score_choices(TFV_QUESTION, ["True", "False"])
            assert p_true + p_false == pytest.approx(1.0)
    finally:
        server.shutdown()
        server.server_close()


def test_backoff_is_seeded_jittered_and_honours_retry_after():
    from dvvln.llm.openai_compat import JSONClient

    clients = [JSONClient("http://127.0.0.1:9", backoff=1.0, max_backoff=30.0, jitter_seed=s) for s in (7, 7, 8)]
    delays = [[client.delay(attempt, None) for attempt in range(5)] for client in clients]
    assert delays[0] == delays[1] != delays[2]  # seeded
    for attempt, value in enumerate(delays[0]):
        assert min(30.0, 2.0**attempt) / 2 <= value <= min(30.0, 2.0**attempt)
    later = httpx.Response(429, headers={"Retry-After": "3"})
    assert clients[0].delay(0, later) == 3.0 and clients[0].delay(0, httpx.Response(503, headers={
        "Retry-After": "900"})) == 30.0
    for client in clients:
        client.close()


def test_backend_spec_of_the_chat_kind():
    from dvvln.eval.backends import BackendSpec

    spec = BackendSpec(kind="openai-chat", base_url="http://127.0.0.1:9/v1", cache="c", api_key_env="MY_KEY")
    assert spec.use_cache and BackendSpec.of("openai-chat", base_url="u", use_cache=False).use_cache is False
    for kwargs, message in (({"kind": "openai-chat"}, "needs --base-url"),
                            ({"kind": "hf", "api_key_env": "K"}, "--api-key-env applies"),
                            ({"kind": "openai", "base_url": "u", "cache": "c"}, "--cache applies"),
                            ({"kind": "openai", "base_url": "u", "api_key_env": "sk-abc 1"}, "name of an environment")):
        with pytest.raises(ValueError, match=message):
            BackendSpec(**kwargs)
