"""Progress on long jobs, and stopping them on SIGINT / SIGTERM without losing finished episodes."""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from dvvln.cli import app
from dvvln.cli.evaluate import running
from dvvln.eval.progress import (
    Interrupted,
    Reporter,
    clock_text,
    current_reporter,
    interrupted_message,
    reporting,
    resuming_message,
    signals_raise,
)
from dvvln.eval.results_file import read_results
from dvvln.eval.setup import EvalSettings

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


class Clock:
    def __init__(self):
        self.now = 100.0

    def __call__(self):
        return self.now


def test_messages():
    assert clock_text(None) == "?" and clock_text(3725.4) == "1:02:05" and clock_text(-1) == "0:00:00"
    assert resuming_message(2, 10, Path("runs/a")) == "resuming: 2 of 10 episodes already done in runs/a"
    assert interrupted_message(2, 10, "runs/a") == (
        "interrupted: 2 of 10 episodes saved in runs/a; run the same command again to resume")
    assert interrupted_message(0, None, "runs/a") == "interrupted while loading; run the same command again to continue"
    assert interrupted_message(None, None, "labels.jsonl") == "interrupted: nothing written to labels.jsonl"


def test_plain_lines_come_every_period_and_at_the_end():
    clock, stream = Clock(), io.StringIO()
    report = Reporter(stream=stream, terminal=False, every=30.0, clock=clock)
    report.status("loading data: r2r val_seen")
    with report.task("dual", total=10, done=2, rate_unit="decisions") as task:
        clock.now += 10
        task.count(20)
        task.advance()  # 10 s in: no line yet
        clock.now += 30
        task.advance()  # 40 s in: 2 new episodes, 6 left
        task.count(60)  # the line just written is not repeated
        clock.now += 5
        task.advance(6)
    assert stream.getvalue().splitlines() == [
        "loading data: r2r val_seen",
        "dual: 4/10 episodes, 0.50 decisions/s, ETA 0:02:00",
        "dual: 10/10 episodes, 1.78 decisions/s, 0:00:45 elapsed",
    ]
    quiet = io.StringIO()
    silent = Reporter(quiet=True, stream=quiet, terminal=True, clock=clock)
    silent.status("loading")
    with silent.task("dual", total=3) as task:
        task.advance(3)
    assert quiet.getvalue() == ""
    labels = io.StringIO()
    with Reporter(stream=labels, terminal=False, clock=clock).task("world", total=3, unit="houses") as task:
        assert task.line() == "world: 0/3 houses, ETA ?"
        task.advance(3)
    assert labels.getvalue() == "world: 3/3 houses, 0:00:00 elapsed\n"


def test_a_terminal_gets_a_rich_bar():
    stream = io.StringIO()
    with Reporter(stream=stream, terminal=True).task("greedy", total=10, rate_unit="decisions") as task:
        task.count(5)
        task.advance(3)
    text = stream.getvalue()
    assert "greedy" in text and "3/10" in text and "decisions/s" in text and "\x1b[" in text


def test_the_current_reporter_is_silent_outside_a_job():
    assert current_reporter().quiet
    mine = Reporter(stream=io.StringIO(), terminal=False)
    with reporting(mine):
        assert current_reporter() is mine
    assert current_reporter().quiet


def test_signals_raise_interrupted_and_restore_the_handlers():
    before = signal.getsignal(signal.SIGTERM)
    with pytest.raises(Interrupted) as stop:
        with signals_raise():
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)
    assert stop.value.exit_code == 143 and isinstance(stop.value, KeyboardInterrupt)
    assert signal.getsignal(signal.SIGTERM) is before
    with pytest.raises(Interrupted) as stop:
        with signals_raise():
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(5)
    assert stop.value.exit_code == 130


def test_a_job_that_keeps_nothing_says_so(tmp_path, capsys):
    with pytest.raises(typer.Exit) as done:
        with running(tmp_path / "labels.jsonl", quiet=True, keeps=False):
            raise Interrupted(signal.SIGTERM)
    assert done.value.exit_code == 143
    assert capsys.readouterr().err == f"interrupted: nothing written to {tmp_path / 'labels.jsonl'}\n"


def test_lock_step_groups_are_eight_episodes_by_default():
    assert EvalSettings().batch_episodes == 8


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from dvvln.world import WorldConfig, build_world

    root = tmp_path_factory.mktemp("progress") / "world"
    build_world(root, 0, WorldConfig.tiny())
    return root


def _args(world, model, out, command="eval"):
    args = [command, "--data", str(world), "--split", "val_unseen", "--model", str(model), "--max-new-tokens", "6",
            "--threads", "1", "--autocast", "off", "--out", str(out)]
    return args + (["--selector", "greedy"] if command == "eval" else ["--modes", "greedy"])


def _records(path):
    """Finished episodes without their measured cost (wall clock, and shares of the
    lock-step phases, which a resumed group splits among fewer members)."""
    return {key: {k: v for k, v in record.items() if k != "cost"} for key, record in read_results(path).items()}


def test_eval_reports_its_phases_on_stderr_and_quiet_silences_them(line_world, tiny_llama, tmp_path):
    out = tmp_path / "run"
    args = ["eval", "--data", str(line_world), "--split", "val_seen", "--selector", "greedy", "--model",
            str(tiny_llama), "--limit", "2", "--max-new-tokens", "4", "--threads", "1", "--out", str(out)]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    lines = result.stderr.splitlines()
    assert lines[:2] == ["loading data: r2r val_seen, first 2 episodes", f"loading the model: hf {tiny_llama}"]
    assert lines[2].startswith("run: 2/2 episodes, ") and lines[2].endswith(" elapsed") and "decisions/s" in lines[2]
    assert json.loads(result.stdout.splitlines()[0])["episodes"] == 2  # stdout: the results only
    again = CliRunner().invoke(app, args)
    assert again.exit_code == 0 and f"resuming: 2 of 2 episodes already done in {out}" in again.stderr.splitlines()
    quiet = CliRunner().invoke(app, args + ["--quiet"])
    assert quiet.exit_code == 0 and quiet.stderr == "" and quiet.stdout == again.stdout


def test_world_build_and_labels_show_progress(tmp_path):
    from dvvln.world import WorldConfig

    config = WorldConfig.tiny()
    houses = config.houses + config.val_unseen_houses
    built = CliRunner().invoke(app, ["world", "build", "--size", "tiny", "--out", str(tmp_path / "w")])
    assert built.exit_code == 0, built.output
    assert built.stderr.startswith(f"world: {houses}/{houses} houses, ") and "viewpoints" in built.stdout
    labels = CliRunner().invoke(app, ["labels", "--data", str(tmp_path / "w"), "--split", "train", "--limit", "3",
                                      "--matcher", "lexical", "--out", str(tmp_path / "labels.jsonl")])
    assert labels.exit_code == 0, labels.output
    assert labels.stderr.splitlines()[:2] == ["loading data: r2r train, first 3 episodes",
                                             "loading the spacy entity extractor and the lexical matcher"]
    assert labels.stderr.splitlines()[2].startswith("labels: 3/3 episodes, ")
    quiet = CliRunner().invoke(app, ["world", "build", "--size", "tiny", "--quiet", "--out", str(tmp_path / "q")])
    assert quiet.exit_code == 0 and quiet.stderr == ""


#: `dvvln` as a fresh process (what the console script runs)
DVVLN = [sys.executable, "-c", "import sys; from dvvln.cli import main; sys.argv[0] = 'dvvln'; main()"]


def _interrupt(args, out: Path, signum: int, results: Path) -> subprocess.CompletedProcess:
    """Start a real `dvvln` run, send ``signum`` once an episode is saved, wait for the exit."""
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    process = subprocess.Popen([*DVVLN, *args], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True, env=env)
    deadline = time.monotonic() + 300
    while not read_results(results) and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    assert process.poll() is None, "the run ended before it could be interrupted"
    process.send_signal(signum)
    stdout, stderr = process.communicate(timeout=300)
    return subprocess.CompletedProcess(args, process.returncode, stdout, stderr)


def test_ctrl_c_keeps_the_finished_episodes_and_a_rerun_resumes_them(world, tiny_llama, tmp_path):
    reference = CliRunner().invoke(app, _args(world, tiny_llama, tmp_path / "ref"))
    assert reference.exit_code == 0, reference.output
    expected = _records(tmp_path / "ref" / "results.jsonl")
    total = len(expected)
    assert total == 18  # three lock-step groups of 8, 8 and 2 episodes

    out = tmp_path / "run"
    stopped = _interrupt(_args(world, tiny_llama, out), out, signal.SIGINT, out / "results.jsonl")
    saved = _records(out / "results.jsonl")
    assert stopped.returncode == 130, stopped.stderr
    assert 0 < len(saved) < total and all(saved[key] == expected[key] for key in saved)
    assert stopped.stderr.splitlines()[-1] == (
        f"interrupted: {len(saved)} of {total} episodes saved in {out}; run the same command again to resume")
    assert "Traceback" not in stopped.stderr and stopped.stdout == ""

    resumed = subprocess.run([*DVVLN, *_args(world, tiny_llama, out)], capture_output=True,
                             text=True, env=dict(os.environ, OMP_NUM_THREADS="1"), timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    assert f"resuming: {len(saved)} of {total} episodes already done in {out}" in resumed.stderr.splitlines()
    assert _records(out / "results.jsonl") == expected
    assert (out / "submission.json").read_text() == (tmp_path / "ref" / "submission.json").read_text()


def test_sigterm_stops_an_ablation_with_its_episodes_saved(world, tiny_llama, tmp_path):
    out = tmp_path / "ablation"
    stopped = _interrupt(_args(world, tiny_llama, out, "ablate"), out, signal.SIGTERM, out / "greedy" / "results.jsonl")
    saved = read_results(out / "greedy" / "results.jsonl")
    assert stopped.returncode == 143, stopped.stderr
    assert 0 < len(saved) < 18
    assert stopped.stderr.splitlines()[-1] == (
        f"interrupted: {len(saved)} of 18 episodes saved in {out}; run the same command again to resume")
