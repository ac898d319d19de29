"""Sharded evaluation on a real local Ray cluster, fault wrappers, resume.

The Ray tests share one local cluster (num_cpus=2) and one single-process reference
run. Workers load a tiny random Llama from disk with ``make_backend("hf")``; the
:class:`DigestAnswers` wrapper turns its random text into well-formed answers chosen by
a hash of that text, so trajectories depend on every sampled token and a sharded run
that sampled differently would not match the reference.

The backend runs in fp32 with one prompt per forward pass (batch_size=1): with bf16
autocast, and rarely even in fp32, HFBackend's samples depend on which prompts share a
padded batch, and a shard batches different prompts together than a single run does.
"""

from __future__ import annotations

import json
import re
import warnings
from pathlib import Path

import pytest

from dvvln.agent.prompts import build_navigation_prompt, build_tfv_prompt
from dvvln.eval.backends import make_backend
from dvvln.eval.distributed import run_sharded
from dvvln.eval.experiments import run_one
from dvvln.eval.faults import (
    BackendRetryError,
    DigestAnswers,
    FaultPlan,
    FlakyBackend,
    InjectedFault,
    RetryingBackend,
    fault_counts,
    prompt_letters,
)
from dvvln.eval.results_file import read_results
from dvvln.eval.setup import EvalSettings, load_eval_data
from dvvln.eval.shards import SHARDS_DIR, ResultSink, ShardFailed, assign_shards, merge_shard_files
from dvvln.llm.scripted import ScriptedBackend
from tests.conftest import LINE_EDGES, LINE_NODES, write_connectivity

HF_OPTIONS = {"autocast": False, "batch_size": 1}
SETTINGS = dict(selector="dual", K=4, P=2, R=1, seed=3, max_new_tokens=10)  # short: only their digest matters


# ------------------------------------------------------------------ no Ray needed


def test_assign_shards_is_deterministic_complete_and_balanced():
    ids = [f"e{i}" for i in range(11)]
    shards = assign_shards(ids, 3)
    assert shards == assign_shards(list(ids), 3)
    assert sorted(sum(shards, [])) == sorted(ids)
    assert [len(s) for s in shards] == [4, 4, 3]
    assert shards[1][:2] == ["e1", "e4"]
    assert assign_shards(ids[:2], 4)[2:] == [[], []]
    with pytest.raises(ValueError, match="workers"):
        assign_shards(ids, 0)


def _record(episode_id: str) -> dict:
    return {"episode_id": episode_id, "trajectory": [["A", 0.0, 0.0]], "decisions": 1, "steps": []}


def test_sink_and_shard_merge_write_each_episode_once(tmp_path):
    out = tmp_path / "run"
    (out / SHARDS_DIR).mkdir(parents=True)
    (out / "results.jsonl").write_text(json.dumps(_record("a")) + "\n" + '{"episode_id": "b", "tra')
    (out / SHARDS_DIR / "0.jsonl").write_text(
        "\n".join(json.dumps(_record(i)) for i in ("a", "c", "zz")) + "\n" + '{"episode_id": "d"'
    )
    (out / SHARDS_DIR / "1.jsonl").write_text(json.dumps(_record("d")) + "\n")
    sink = ResultSink(out, wanted={"a", "b", "c", "d"})
    assert sink.done == {"a"}  # the torn line was cut
    assert merge_shard_files(out, sink) == 2  # c and d; a is a copy, zz is not wanted
    assert not list((out / SHARDS_DIR).iterdir())
    assert sink.add([_record("c"), _record("b")]) == 1
    assert sink.duplicates_dropped == 1
    sink.close()
    lines = (out / "results.jsonl").read_text().splitlines()
    assert [json.loads(line)["episode_id"] for line in lines] == ["a", "c", "d", "b"]
    with pytest.raises(ValueError, match="episode_id"):
        ResultSink(out).add([{"trajectory": []}])


def _scripted() -> ScriptedBackend:
    return ScriptedBackend(lambda prompt: [(prompt + " one", 0.5), (prompt + " two", 0.3), (prompt + " three", 0.2)])


def _calls(backend, count: int) -> list:
    return [backend.generate([f"p{i}", f"q{i}"], n=3, temperature=1.0, seed=i) for i in range(count)]


def test_flaky_backend_fails_a_seeded_share_of_calls():
    def pattern(seed):
        flaky = FlakyBackend(_scripted(), rate=0.1, seed=seed)
        failed = []
        for i in range(400):
            try:
                flaky.generate([f"p{i}"], n=1)
                failed.append(False)
            except InjectedFault:
                failed.append(True)
        return failed, flaky

    first, flaky = pattern(1)
    assert 20 <= sum(first) <= 60  # about 10% of 400
    assert fault_counts(flaky) == {"calls": 400, "injected": sum(first)}
    assert pattern(1)[0] == first
    assert pattern(2)[0] != first
    with pytest.raises(ValueError, match="rate"):
        FlakyBackend(_scripted(), rate=1.0)


@pytest.mark.parametrize("when", ["before", "after"])
def test_retries_give_the_undisturbed_outputs(when):
    reference = _calls(_scripted(), 60)
    wrapped = RetryingBackend(FlakyBackend(_scripted(), rate=0.3, seed=4, when=when), attempts=8)
    assert _calls(wrapped, 60) == reference
    counts = fault_counts(wrapped)
    assert counts["retries"] == counts["injected"] > 5
    assert wrapped.name == "scripted"
    if when == "after":  # the lost replies were computed: their usage is counted
        assert wrapped.usage.calls == 60 + counts["injected"]


def test_retrying_gives_up_with_a_clear_error():
    wrapped = RetryingBackend(FlakyBackend(_scripted(), rate=0.5, seed=0), attempts=1)
    with pytest.raises(BackendRetryError, match=r"generate failed 1 times; last error: injected"):
        _calls(wrapped, 20)
    # errors that are not transient are not retried
    broken = RetryingBackend(ScriptedBackend(lambda p: []), attempts=5)
    with pytest.raises(ValueError, match="no alternatives"):
        broken.generate(["x"])
    assert fault_counts(broken).get("retries", 0) == 0


def test_digest_answers_are_well_formed_and_follow_the_text():
    options = ["A. stop", "B. go forward to <a hall>", "C. turn left to <a kitchen, with a door>"]
    prompt = build_navigation_prompt("Walk to the kitchen.", options, [], in_context_example=True)
    assert prompt_letters(prompt) == ["A", "B", "C"]  # the query's, not the example's
    digest = DigestAnswers(ScriptedBackend(lambda p: [(f"t{i}", 1.0) for i in range(40)]))
    answers = digest.generate([prompt], n=40, temperature=1.0, seed=0)[0]
    letters = {a.rsplit("Action: ", 1)[1].rstrip(".") for a in answers}
    assert letters == {"A", "B", "C"}
    assert answers == digest.generate([prompt], n=40, temperature=1.0, seed=0)[0]
    tfv = build_tfv_prompt("Walk to the kitchen.", options, [], answers[0])
    verdicts = digest.generate([tfv], n=40, temperature=1.0, seed=0)[0]
    assert set(verdicts) == {" True", " False"}


# ------------------------------------------------------------------ on Ray


@pytest.fixture(scope="module")
def ray_cluster():
    ray = pytest.importorskip("ray")
    if ray.is_initialized():
        ray.shutdown()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, object_store_memory=200 * 1024 * 1024,
             configure_logging=False)
    yield ray
    ray.shutdown()


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    """The conftest line world with eight episodes (two paths, four instructions each)."""
    root = tmp_path_factory.mktemp("dist") / "world"
    write_connectivity(root / "matterport" / "connectivity", "scanA", LINE_NODES, LINE_EDGES)
    (root / "matterport" / "connectivity" / "scans.txt").write_text("scanA\n")
    r2r = [
        {"scan": "scanA", "path_id": 7, "path": ["A", "B", "C", "D"], "heading": 0.0, "distance": 6.0,
         "instructions": ["Walk straight past the sofa and stop at the door.", "Go forward twice.",
                          "Head to the end of the hall.", "Pass the lamp and wait by the window."]},
        {"scan": "scanA", "path_id": 8, "path": ["E", "B", "A"], "heading": 4.71238898, "distance": 4.0,
         "instructions": ["Walk to the hall and turn left.", "Go back to the start.", "Leave the office.",
                          "Exit the study and stop near the plant."]},
    ]
    (root / "R2R").mkdir(parents=True)
    (root / "R2R" / "R2R_val_seen.json").write_text(json.dumps(r2r))
    return root


@pytest.fixture(scope="module")
def tiny_model(tiny_llama) -> str:
    return str(tiny_llama)  # tests/conftest.py


@pytest.fixture(scope="module")
def reference(world, tiny_model, tmp_path_factory) -> Path:
    """One undisturbed single-process run (no Ray)."""
    import torch

    settings = EvalSettings(**SETTINGS)
    data = load_eval_data(world, settings)
    threads = torch.get_num_threads()
    try:  # one thread like each worker: faster for a tiny model on a busy machine
        backend = FaultPlan(digest=True)(make_backend("hf", model=tiny_model, threads=1, **HF_OPTIONS))
        out = tmp_path_factory.mktemp("reference")
        metrics = run_one(backend, data, settings, out)
    finally:
        torch.set_num_threads(threads)
    assert metrics["episodes"] == 8
    assert metrics["decision_flags"]["verified"] > 0  # verification ran, so it is compared too
    return out


def _sharded(world, tiny_model, out, plan, **kwargs) -> dict:
    settings = EvalSettings(**SETTINGS)
    return run_sharded(load_eval_data(world, settings), settings, out, backend="hf", model=tiny_model,
                       workers=2, backend_options=HF_OPTIONS, wrap_backend=plan, **kwargs)


def _check_same_as_reference(out: Path, reference: Path, metrics: dict) -> None:
    assert (out / "submission.json").read_text() == (reference / "submission.json").read_text()
    ids = [json.loads(line)["episode_id"] for line in (out / "results.jsonl").read_text().splitlines()]
    assert len(ids) == len(set(ids)) == 8  # nothing lost, nothing repeated
    expected = json.loads((reference / "metrics.json").read_text())
    for key in ("SR", "SPL", "NE", "OSR", "nDTW", "CLS", "episodes", "decisions", "decision_flags", "ended_by"):
        assert metrics[key] == expected[key], key
    assert json.loads((out / "metrics.json").read_text())["distributed"] == metrics["distributed"]
    assert not (out / SHARDS_DIR).exists()


def test_sharded_run_with_injected_faults_matches_one_process(ray_cluster, world, tiny_model, reference, tmp_path):
    plan = FaultPlan(digest=True, rate=0.1, seed=11, attempts=6)
    metrics = _sharded(world, tiny_model, tmp_path / "run", plan)
    _check_same_as_reference(tmp_path / "run", reference, metrics)
    info = metrics["distributed"]
    assert [s["episodes"] for s in sorted(info["shards"], key=lambda s: s["shard"])] == [4, 4]
    assert len({s["pid"] for s in info["shards"]}) == 2  # two worker processes
    injected = sum(s["faults"].get("injected", 0) for s in info["shards"])
    retried = sum(s["faults"].get("retries", 0) for s in info["shards"])
    assert injected == retried > 0
    assert info["retries"] == info["worker_failures"] == 0
    assert metrics["backend"] == "hf:model" and metrics["usage_this_process"]["calls"] > 0


def test_killed_worker_is_replaced_and_its_episodes_rerun(ray_cluster, world, tiny_model, reference, tmp_path):
    plan = FaultPlan(digest=True, crash_after_calls=9, crash_shards=(1,), crash_attempts=(0,))
    metrics = _sharded(world, tiny_model, tmp_path / "run", plan)
    _check_same_as_reference(tmp_path / "run", reference, metrics)
    info = metrics["distributed"]
    assert info["worker_failures"] == info["retries"] == 1
    assert 1 <= info["rerun_episodes"] <= 4
    assert info["failures"][0]["shard"] == 1 and "WorkerCrashedError" in info["failures"][0]["error"]
    attempts = {s["shard"]: s["attempt"] for s in info["shards"]}
    assert attempts == {0: 0, 1: 1}


def test_resume_from_a_killed_sharded_run(ray_cluster, world, tiny_model, reference, tmp_path):
    """The state a SIGKILLed driver leaves: some merged records, some only in shard
    files (one torn mid-write, one a copy of a merged record)."""
    finished = list(read_results(reference / "results.jsonl").values())
    assert {r["numerics"] for r in finished} == {finished[0]["numerics"]}
    for record in finished[:2]:  # as if the killed run had computed these on another CPU
        record["numerics"] = "cpu-amx:float32+bf16-autocast"
    records = [json.dumps(r) for r in finished]
    out = tmp_path / "run"
    (out / SHARDS_DIR).mkdir(parents=True)
    (out / "results.jsonl").write_text("\n".join(records[:2]) + "\n")
    (out / SHARDS_DIR / "0.jsonl").write_text(records[1] + "\n" + records[2] + "\n" + records[3][:40])
    (out / SHARDS_DIR / "1.jsonl").write_text(records[4] + "\n")
    with pytest.warns(RuntimeWarning, match=r"other numerics \(2 on cpu-amx:float32\+bf16-autocast\) on a backend "
                                             + re.escape(f"running {finished[5]['numerics']};")):
        metrics = _sharded(world, tiny_model, out, FaultPlan(digest=True))
    _check_same_as_reference(out, reference, metrics)
    assert metrics["numerics"] == {"cpu-amx:float32+bf16-autocast": 2, finished[5]["numerics"]: 6}
    info = metrics["distributed"]
    assert (info["resumed_episodes"], info["recovered_from_shard_files"], info["pending_episodes"]) == (2, 2, 4)
    assert sum(s["finished"] for s in info["shards"]) == 4


def test_a_shard_that_keeps_dying_stops_the_run_resumably(ray_cluster, world, tiny_model, reference, tmp_path):
    crash = FaultPlan(digest=True, crash_after_calls=3, crash_shards=(0,), crash_attempts=(0,))
    with pytest.raises(ShardFailed, match=r"shard 0 failed 1 times .*; last error: WorkerCrashedError.* rerun to resume"):
        _sharded(world, tiny_model, tmp_path / "run", crash, max_retries=0)
    kept = read_results(tmp_path / "run" / "results.jsonl")
    assert len(kept) < 8
    settings = EvalSettings(**SETTINGS)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        metrics = run_sharded(load_eval_data(world, settings), settings, tmp_path / "run", model=tiny_model,
                              workers=1, backend_options=HF_OPTIONS, wrap_backend=FaultPlan(digest=True))
    assert not [w for w in caught if "other numerics" in str(w.message)]  # same arithmetic: a silent resume
    _check_same_as_reference(tmp_path / "run", reference, metrics)
    assert metrics["distributed"]["resumed_episodes"] + metrics["distributed"]["recovered_from_shard_files"] >= len(kept)


def test_cli_eval_with_ray(ray_cluster, world, tiny_model, tmp_path):
    import typer
    from typer.testing import CliRunner

    from dvvln.cli import evaluate

    app = typer.Typer()
    evaluate.register(app)
    out = tmp_path / "cli"
    result = CliRunner().invoke(app, ["eval", "--data", str(world), "--model", tiny_model, "--selector", "greedy",
                                      "--out", str(out), "--ray", "local", "--workers", "1"])
    assert result.exit_code == 0, result.output
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["episodes"] == 8 and metrics["distributed"]["workers"] == 1
    assert len(json.loads((out / "submission.json").read_text())) == 8
