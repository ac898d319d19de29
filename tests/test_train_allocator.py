"""train.allocator: jemalloc's page decay turned off at run time, MALLOC_CONF respected,
other allocators left alone; each case in a fresh process with the real allocator preloaded."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ray = pytest.importorskip("ray")
JEMALLOC = Path(ray.__file__).parent / "core" / "libjemalloc.so"
needs_jemalloc = pytest.mark.skipif(not JEMALLOC.exists(), reason="ray ships no libjemalloc.so here")

READ = """
import json
from dvvln.train.allocator import keep_freed_pages, read_decay
names = ["arenas.dirty_decay_ms", "arenas.muzzy_decay_ms", "arena.0.dirty_decay_ms", "arena.0.muzzy_decay_ms"]
before = [read_decay(n) for n in names]
said = keep_freed_pages()
print(json.dumps({"before": before, "said": said, "after": [read_decay(n) for n in names]}))
"""


def _run(script: str, preload: bool, conf: str | None = None) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("LD_PRELOAD", "MALLOC_CONF")}
    if preload:
        env["LD_PRELOAD"] = str(JEMALLOC)
    if conf is not None:
        env["MALLOC_CONF"] = conf
    done = subprocess.run([sys.executable, "-c", textwrap.dedent(script)], env=env, capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_without_jemalloc_nothing_is_set():
    seen = _run(READ, preload=False)
    assert seen["before"] == seen["after"] == [None] * 4
    assert seen["said"].startswith("not jemalloc")


@needs_jemalloc
def test_jemalloc_decay_goes_off_for_existing_and_new_arenas():
    seen = _run(READ, preload=True)
    assert seen["before"][0] > 0  # jemalloc's default dirty decay
    assert seen["after"] == [-1, -1, -1, -1]
    assert "decay off" in seen["said"]


@needs_jemalloc
def test_a_malloc_conf_decay_is_the_users_choice():
    seen = _run(READ, preload=True, conf="dirty_decay_ms:5000")
    assert seen["before"] == seen["after"] and seen["after"][0] == 5000
    assert "as given" in seen["said"]
    # other MALLOC_CONF settings do not count as a decay choice
    other = _run(READ, preload=True, conf="narenas:2")
    assert other["after"] == [-1, -1, -1, -1]


@needs_jemalloc
def test_training_under_jemalloc_runs_with_decay_off(tiny_llama, tmp_path):
    """dvvln's trainer, in a process with jemalloc preloaded: its log names the
    allocator, and the arenas that trained keep their freed pages."""
    script = f"""
    import json
    from dvvln.agent import prompts
    from dvvln.train.allocator import read_decay
    from dvvln.train.config import TrainConfig
    from dvvln.train.labels import write_jsonl
    from dvvln.train.trainer import train
    options = prompts.letter_options(["stop", "go forward to a sofa", "turn left to a door"])
    records = [dict(task="cot", episode_id=str(i), step=0,
                    prompt=prompts.build_task_prompt("cot", "Walk to the sofa.", options, []),
                    target=prompts.task_target("cot", "sofa", "B")) for i in range(4)]
    write_jsonl(records, {str(tmp_path / 'train.jsonl')!r})
    lines = []
    train(TrainConfig(train={str(tmp_path / 'train.jsonl')!r}, out={str(tmp_path / 'run')!r},
                      model={str(tiny_llama)!r}, stage="finetune", steps=2, threads=1, autocast="none",
                      save_every=100, eval_every=100), progress=False, log=lines.append)
    print(json.dumps({{"said": [l for l in lines if l.startswith("allocator:")],
                      "after": [read_decay("arenas.dirty_decay_ms"), read_decay("arena.0.muzzy_decay_ms")]}}))
    """
    seen = _run(script, preload=True)
    assert seen["said"] == ["allocator: jemalloc, freed pages kept (dirty and muzzy decay off; MALLOC_CONF can set them)"]
    assert seen["after"] == [-1, -1]
