"""A run's cost you can see and cap, over the real `dvvln serve` chat endpoint on
127.0.0.1 (tiny random model with a chat template): cache hits and token totals in
metrics.json, --max-tokens-total and --max-cost stopping at an episode boundary with
exit 75 and resuming, --dry-run's estimate, and neither --concurrency nor injected
failures (a loopback proxy: 429, 500, dropped connections, slow answers) changing the
results."""

from __future__ import annotations

import json
import re
import threading

import pytest
from typer.testing import CliRunner

from dvvln.cli import app
from dvvln.eval.budget import Budget, Spent
from dvvln.llm.hf import HFBackend
from dvvln.llm.server import CompletionServer, CompletionService
from dvvln.llm.tiny import build_tiny_llama, build_tiny_tokenizer

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py

CHATML = ("{% for m in messages %}<|im_start|>{{ m['role'] }}\n{{ m['content'] }}<|im_end|>\n{% endfor %}"
          "{% if add_generation_prompt %}<|im_start|>assistant\n{% endif %}")
CLOCK = re.compile(r'"wall_seconds": [0-9.eE+-]+')  # as benchmarks/same_results.py masks it


@pytest.fixture(scope="module")
def local(tmp_path_factory):
    tokenizer = build_tiny_tokenizer()
    tokenizer.chat_template = CHATML
    model = build_tiny_llama(tmp_path_factory.mktemp("tiny-chat") / "model", seed=5, tokenizer=tokenizer)
    return HFBackend(model, device="cpu", dtype="fp32", autocast=False, batch_size=8)


class Counting(CompletionService):
    """The real service, counting the chat requests it answers."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.requests = 0
        self.bodies: list[str] = []
        self.count_lock = threading.Lock()

    def chat(self, body):
        with self.count_lock:
            self.requests += 1
            self.bodies.append(json.dumps(body, sort_keys=True))
        return super().chat(body)


@pytest.fixture
def server(local):
    server = CompletionServer(Counting(local, "tiny-chat"))
    server.start_background()
    yield server
    server.shutdown()
    server.server_close()


def command(server, world, out, *extra):
    return ["eval", "--data", str(world), "--split", "val_seen", "--selector", "vote", "--backend", "openai-chat",
            "--base-url", server.url, "--K", "2", "--max-new-tokens", "6", "--seed", "3", "--temperature", "1.0",
            "--batch-episodes", "2", "--out", str(out), *extra]


def invoke(args):
    return CliRunner().invoke(app, args)


def records(out):
    return [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]


def masked(out):
    return [CLOCK.sub('"wall_seconds": null', line) for line in (out / "results.jsonl").read_text().splitlines()]


def paid(record):
    return record["cost"]["prompt_tokens"] + record["cost"]["generated_tokens"]


def without_cost(rows):
    return [{k: v for k, v in r.items() if k != "cost"} for r in rows]


# -- the budget, alone ---------------------------------------------------------------------

def test_the_budget_predicts_from_the_mean_of_the_finished_episodes():
    budget = Budget(max_tokens_total=1000)
    assert budget.fit(Spent(), 8) == 8  # nothing to predict from: the whole group
    assert budget.fit(Spent(2, 300.0, 100.0), 8) == 3  # 600 left at 200 an episode
    assert budget.fit(Spent(5, 900.0, 100.0), 8) == 0  # reached
    priced = Budget(price_in=1.0, price_out=3.0, max_cost=0.001)  # USD per million tokens
    assert priced.usd(400, 100) == pytest.approx(0.0007)
    assert priced.fit(Spent(1, 400.0, 100.0), 4) == 0 and priced.fit(Spent(1, 200.0, 50.0), 4) == 1
    assert Budget(price_in=1.0).fit(Spent(9, 1e9, 0), 4) == 4  # a price alone limits nothing
    for kwargs, message in (({"max_cost": 1.0}, "needs a price"), ({"max_tokens_total": 0}, ">= 1"),
                            ({"price_in": -1.0}, "--price-in")):
        with pytest.raises(ValueError, match=message):
            Budget(**kwargs)


def test_bad_budget_and_concurrency_options_fail_before_loading(line_world, tmp_path):
    base = ["eval", "--data", str(line_world), "--out", str(tmp_path / "x")]
    for extra, message in ((["--max-cost", "1"], "needs a price"), (["--concurrency", "2"], "--concurrency applies"),
                           (["--backend", "openai-chat", "--base-url", "http://127.0.0.1:9/v1", "--concurrency",
                             "0"], "--concurrency must be >= 1"),
                           (["--max-tokens-total", "9", "--ray", "local"], "without --ray")):
        result = invoke(base + extra)
        assert result.exit_code == 2 and message in result.output, result.output
    assert not (tmp_path / "x").exists()


# -- end to end over the chat server -------------------------------------------------------

def test_metrics_count_tokens_and_cache_hits(server, line_world, tmp_path):
    from dvvln.eval.report import build_report

    prices = ["--price-in", "0.5", "--price-out", "2"]
    first = invoke(command(server, line_world, tmp_path / "runs" / "a", *prices))
    assert first.exit_code == 0, first.output
    sent = server.service.requests
    metrics = json.loads((tmp_path / "runs" / "a" / "metrics.json").read_text())
    usage, total, per = metrics["usage_this_process"], metrics["cost_total"], metrics["cost_per_episode"]
    assert usage["requests"] == sent == round(total["requests"]) and usage["cache_hits"] == 0
    assert total["episodes"] == metrics["episodes"] == 6
    assert round(total["prompt_tokens"]) == usage["prompt_tokens"] > 0
    assert round(total["generated_tokens"]) == usage["generated_tokens"] > 0
    assert per["prompt_tokens"] == pytest.approx(total["prompt_tokens"] / 6, abs=0.01)
    assert metrics["cost_per_decision"]["requests"] == pytest.approx(sent / metrics["decisions"], abs=1e-4)
    assert metrics["cost_usd"]["total"] == pytest.approx(
        (0.5 * usage["prompt_tokens"] + 2 * usage["generated_tokens"]) / 1e6, abs=1e-6)
    again = invoke(command(server, line_world, tmp_path / "runs" / "b", *prices))  # the same cache
    assert again.exit_code == 0, again.output
    assert server.service.requests == sent  # every answer from the cache
    rerun = json.loads((tmp_path / "runs" / "b" / "metrics.json").read_text())
    answers = len(list((tmp_path / "runs" / ".dvvln-cache").rglob("*.json")))  # a request with n=2 holds two
    assert rerun["usage_this_process"]["cache_hits"] == answers >= sent and rerun["usage_this_process"]["requests"] == 0
    assert round(rerun["cost_total"]["cache_hits"]) == answers and rerun["cost_total"]["prompt_tokens"] == 0
    assert rerun["cost_usd"]["total"] == 0 and rerun["SR"] == metrics["SR"]
    page = build_report(tmp_path / "runs" / "a").read_text()
    assert "id='cost'" in page and "completion tokens" in page and f"{total['prompt_tokens']:.0f}" in page


def test_a_budget_stops_at_an_episode_boundary_and_resumes(server, line_world, tmp_path):
    reference = invoke(command(server, line_world, tmp_path / "ref", "--no-cache"))
    assert reference.exit_code == 0, reference.output
    full, sent = records(tmp_path / "ref"), server.service.requests
    first_group = paid(full[0]) + paid(full[1])  # --batch-episodes 2
    budgeted = command(server, line_world, tmp_path / "run", "--quiet", "--no-cache", "--max-tokens-total",
                       str(int(first_group) + 100))
    stopped = invoke(budgeted)
    assert stopped.exit_code == 75, stopped.output
    assert stopped.output.startswith("budget reached: 2 of 6 episodes saved in") and "--max-tokens-total" in stopped.output
    assert "run the same command again" in stopped.output and len(stopped.output.strip().splitlines()) == 1
    assert masked(tmp_path / "run") == masked(tmp_path / "ref")[:2]  # whole groups: costs equal too
    assert not (tmp_path / "run" / "metrics.json").exists()
    before = server.service.requests
    again = invoke(budgeted)  # the episodes in results.jsonl count: still over, nothing sent
    assert again.exit_code == 75 and "2 of 6" in again.output and server.service.requests == before
    # in USD: room for one and a half more episodes at the mean of the two finished: one runs
    room = (first_group + 1.5 * first_group / 2) / 1e6
    priced = command(server, line_world, tmp_path / "run", "--no-cache", "--price-in", "1", "--price-out", "1",
                     "--max-cost", f"{room:.9f}")
    stopped = invoke(priced)
    assert stopped.exit_code == 75 and "3 of 6" in stopped.output and "--max-cost" in stopped.output, stopped.output
    finished = invoke(command(server, line_world, tmp_path / "run", "--no-cache"))  # no limit: to the end
    assert finished.exit_code == 0, finished.output
    assert without_cost(records(tmp_path / "run")) == without_cost(full)  # the same episodes, steps, trajectories
    assert server.service.requests - sent == sent  # no request sent twice over the four invocations
    assert json.loads((tmp_path / "run" / "metrics.json").read_text())["episodes"] == 6


def test_dry_run_estimates_without_writing_into_out(server, line_world, tmp_path):
    out = tmp_path / "runs" / "a"
    dry = invoke(command(server, line_world, out, "--no-cache", "--dry-run", "--max-tokens-total", "20000"))
    assert dry.exit_code == 0, dry.output
    estimate = json.loads(dry.stdout.splitlines()[0])
    assert not out.exists()  # nothing written into --out
    assert estimate["estimate_from_episodes"] == 2 and estimate["to_run"] == estimate["episodes"] == 6
    assert "estimate from the first 2 episodes, run in a temporary folder" in dry.output
    assert estimate["per_episode"]["requests"] * 2 == server.service.requests
    assert 0 <= estimate["budget_fits_episodes"] < 6
    result = invoke(command(server, line_world, out, "--no-cache"))
    assert result.exit_code == 0, result.output
    done = records(out)
    assert estimate["per_episode"]["prompt_tokens"] == pytest.approx((done[0]["cost"]["prompt_tokens"]
                                                                      + done[1]["cost"]["prompt_tokens"]) / 2, abs=0.01)
    sent = server.service.requests
    again = invoke(command(server, line_world, out, "--no-cache", "--dry-run", "--price-in", "1", "--price-out", "4"))
    assert again.exit_code == 0, again.output
    estimate = json.loads(again.stdout.splitlines()[0])
    assert server.service.requests == sent and estimate["to_run"] == 0  # from the finished episodes: nothing sent
    assert estimate["source"] == f"the 6 finished episodes in {out}" and "usd_per_episode" in estimate
    metrics = json.loads((out / "metrics.json").read_text())
    assert estimate["per_episode"]["prompt_tokens"] == pytest.approx(metrics["cost_per_episode"]["prompt_tokens"],
                                                                     abs=0.01)


def test_concurrency_leaves_the_results_alone(server, line_world, tmp_path):
    for concurrency in ("1", "4"):
        result = invoke(command(server, line_world, tmp_path / concurrency, "--no-cache", "--concurrency", concurrency))
        assert result.exit_code == 0, result.output
    assert masked(tmp_path / "1") == masked(tmp_path / "4") and len(masked(tmp_path / "1")) == 6


def test_injected_failures_through_a_proxy_leave_the_results_alone(server, line_world, tmp_path):
    from dvvln.eval.fault_proxy import FAULT_KINDS, FaultProxy

    clean = invoke(command(server, line_world, tmp_path / "clean", "--no-cache"))
    assert clean.exit_code == 0, clean.output
    proxy = FaultProxy(server.url, rate=0.2, seed=1, slow_seconds=0.05)
    proxy.start_background()
    try:
        flaky = command(server, line_world, tmp_path / "flaky", "--no-cache", "--concurrency", "2")
        flaky[flaky.index(server.url)] = proxy.url
        result = invoke(flaky)
    finally:
        proxy.shutdown()
        proxy.server_close()
    assert result.exit_code == 0, result.output
    assert all(proxy.counts[kind] > 0 for kind in FAULT_KINDS), proxy.counts  # seeded: every kind happened
    assert masked(tmp_path / "flaky") == masked(tmp_path / "clean")


def test_a_killed_run_resumes_without_asking_again(server, line_world, tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    clean = invoke(command(server, line_world, tmp_path / "clean", "--cache", str(tmp_path / "cache-clean")))
    assert clean.exit_code == 0, clean.output
    asked = server.service.requests
    args = command(server, line_world, tmp_path / "killed", "--cache", str(tmp_path / "cache"), "--concurrency", "1")
    worker = subprocess.Popen([sys.executable, "-c", "from dvvln.cli import app; app()", *args],
                              env={**os.environ, "OMP_NUM_THREADS": "1"}, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    results = tmp_path / "killed" / "results.jsonl"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and worker.poll() is None:
        if results.is_file() and results.read_text().count("\n") >= 1:
            break
        time.sleep(0.02)
    worker.send_signal(signal.SIGKILL)
    worker.wait()
    assert 1 <= len(records(tmp_path / "killed")) < 6  # killed inside the run
    resumed = invoke(args)
    assert resumed.exit_code == 0, resumed.output
    assert without_cost(records(tmp_path / "killed")) == without_cost(records(tmp_path / "clean"))
    sent = server.service.bodies[asked:]
    assert len(sent) - len(set(sent)) <= 1  # at most the one request in flight at the kill is asked again
    assert len(set(sent)) == asked  # and every other answer came from the cache
