"""Checkpoints and resume: the run folder, the trainer state, and the memory stop.

A run folder holds ``checkpoints/step-XXXXXXXX/`` (adapter + optimizer + scheduler +
RNG + step + loss history, each written atomically; the newest ``keep_checkpoints``
are kept, and every one at a multiple of ``keep_every`` for a learning curve),
``train_log.jsonl`` and, once the run is complete, the final ``adapter/``.

Resume restores the newest checkpoint after checking that the settings of the resume
key and the training data are those it was written with; the loop then continues at the
saved step with the same data order and RNG state, so the final weights equal an
uninterrupted run's bit for bit. That is what makes the ``--max-resident-gb`` stop safe:
a run that has grown too large stops right after a checkpoint, and ``--resume`` finishes
the same run.
"""

from __future__ import annotations

import ast
import hashlib
import json
import os
import random
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Callable, Optional, Sequence

import torch

from dvvln.llm.hub import atomic_directory
from dvvln.train.adapter import load_adapter_weights, save_adapter
from dvvln.train.config import TrainConfig

STATE_FILE = "trainer_state.pt"
CHECKPOINTS = "checkpoints"
FINAL_ADAPTER = "adapter"
LOG_FILE = "train_log.jsonl"
CONFIG_FILE = "train_config.json"


def checkpoint_dirs(out: Path) -> list[Path]:
    """Complete checkpoints, oldest first."""
    folder = Path(out) / CHECKPOINTS
    if not folder.is_dir():
        return []
    found = [p for p in folder.iterdir() if p.is_dir() and p.name.startswith("step-") and (p / STATE_FILE).is_file()]
    return sorted(found, key=checkpoint_step)


def run_config(out: Path) -> dict:
    """The settings a run recorded in ``out/train_config.json``; empty before it wrote them."""
    path = Path(out) / CONFIG_FILE
    return json.loads(path.read_text()) if path.is_file() else {}


def kept_for_curve(step: int, keep_every: int) -> bool:
    """Whether checkpoint ``step`` stays for a learning curve (``--keep-every``)."""
    return keep_every > 0 and step % keep_every == 0


def checkpoint_step(path: Path) -> int:
    """The optimizer step of a checkpoint folder ``step-NNNNNNNN``."""
    return int(Path(path).name.split("-")[1])


def save_checkpoint(model, optimizer, scheduler, config: TrainConfig, step: int, history: list[dict], data_hash: str,
                    adapter_meta: Optional[dict] = None) -> Path:
    target = Path(config.out) / CHECKPOINTS / f"step-{step:08d}"
    with atomic_directory(target) as scratch:
        save_adapter(model, scratch / "adapter", config, extra={"step": step, **(adapter_meta or {})})
        state = {
            "step": step,
            "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict(),
            "torch_rng": torch.get_rng_state(),
            "python_rng": repr(random.getstate()),
            "config": config.resume_key(),
            "data_hash": data_hash,
            "history": history,
            "commands": list((adapter_meta or {}).get("commands", [config.command])),
        }
        torch.save(state, scratch / STATE_FILE)
    for old in checkpoint_dirs(Path(config.out))[: -max(1, config.keep_checkpoints)]:
        if kept_for_curve(checkpoint_step(old), config.keep_every):
            continue
        shutil.rmtree(old, ignore_errors=True)
    return target


def load_checkpoint(model, optimizer, scheduler, config: TrainConfig,
                    data_hash: str) -> tuple[int, list[dict], list[str]]:
    """Restore the latest checkpoint: its step, its loss history, and the commands of the
    segments that wrote it (empty for checkpoints written before they were recorded)."""
    dirs = checkpoint_dirs(Path(config.out))
    if not dirs:
        return 0, [], []
    latest = dirs[-1]
    state = torch.load(latest / STATE_FILE, map_location="cpu", weights_only=True)
    saved, now = state["config"], config.resume_key()
    changed = sorted(k for k in now if saved.get(k) != now[k])
    if changed:
        raise ValueError(
            f"cannot resume from {latest}: settings changed since it was written: "
            + ", ".join(f"{k} {saved.get(k)!r} -> {now[k]!r}" for k in changed)
        )
    if state["data_hash"] != data_hash:
        raise ValueError(f"cannot resume from {latest}: the training data changed (content hash differs)")
    load_adapter_weights(model, latest / "adapter", config.method)
    optimizer.load_state_dict(state["optimizer"])
    scheduler.load_state_dict(state["scheduler"])
    torch.set_rng_state(state["torch_rng"])
    random.setstate(ast.literal_eval(state["python_rng"]))
    return int(state["step"]), list(state["history"]), list(state.get("commands", []))


def resume_state(model, optimizer, scheduler, config: TrainConfig, data_hash: str,
                 log: Callable[[str], None] = print) -> tuple[int, list[dict], list[str]]:
    """Where a run starts: step 0 in an empty run folder, else (with ``config.resume``
    only) the newest checkpoint, restored as ``load_checkpoint`` does."""
    out = Path(config.out)
    if not checkpoint_dirs(out):
        return 0, [], []
    if not config.resume:
        raise FileExistsError(
            f"{out} already holds checkpoints of a run: pass --resume to continue it, or choose a new --out"
        )
    start_step, history, earlier_commands = load_checkpoint(model, optimizer, scheduler, config, data_hash)
    log(f"resumed from step {start_step}")
    return start_step, history, earlier_commands


def file_hash(path: Path) -> str:
    digest = hashlib.sha256()
    with Path(path).open("rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def data_hash_for(config: TrainConfig, tasks: Sequence[str]) -> str:
    """The training data's identity for resume checks: its file's content and the tasks."""
    return hashlib.sha256((file_hash(Path(config.train)) + ":" + ",".join(tasks)).encode()).hexdigest()


def write_text_atomic(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as handle:
            handle.write(text)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_log(out: Path, history: list[dict]) -> None:
    write_text_atomic(Path(out) / LOG_FILE, "".join(json.dumps(row) + "\n" for row in history))


# -- the memory stop ----------------------------------------------------------------


def resident_gb() -> float:
    """The process's resident memory now (Linux), else its peak so far, in GB.

    Why a limit at all: long CPU runs fragment the heap and grow (docs/training.md,
    section 3) until the kernel kills them between checkpoints."""
    try:
        with open("/proc/self/statm", encoding="ascii") as handle:
            pages = int(handle.read().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / 1e9
    except (OSError, ValueError, IndexError, AttributeError):
        import resource

        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return peak / 1e9 if sys.platform == "darwin" else peak * 1024 / 1e9


def stop_for_memory(config: TrainConfig, done: int, total_steps: int, log: Callable[[str], None] = print) -> bool:
    """Called right after the step-``done`` checkpoint: whether the run should stop there
    because the process holds more than ``max_resident_gb`` (never after the last step)."""
    if config.max_resident_gb is None or done >= total_steps:
        return False
    held = resident_gb()
    if held > config.max_resident_gb:
        log(f"stopped at the step-{done} checkpoint: the process holds {held:.1f} GB, more than "
            f"max_resident_gb={config.max_resident_gb:g}; rerun with --resume to continue")
        return True
    return False


def curve_points(runs: Sequence[Path]) -> list[dict]:
    """The points of a learning curve: every kept checkpoint and final adapter of ``runs``
    (run folders in training order, e.g. a pretraining stage and the finetuning that
    continued it), each named ``RUN@STEP`` or ``RUN@final``, with the training tokens
    computed up to it, those of earlier runs included (``train_log.jsonl``). A run that
    has not logged a step yet (a later stage still starting) adds no point. A run with
    ``keep_every`` (``train_config.json``) adds only the checkpoints that stay, those at
    its multiples, not the newest two that the next checkpoints replace."""
    points, before = [], 0
    for run in map(Path, runs):
        if not (run / LOG_FILE).is_file():
            continue
        log = [json.loads(line) for line in (run / LOG_FILE).read_text().splitlines() if line.strip()]
        keep_every = int(run_config(run).get("keep_every") or 0)
        tokens_at = {}
        total = before
        for row in log:
            total += int(row.get("tokens", 0))
            tokens_at[int(row["step"])] = total
        for folder in checkpoint_dirs(run):
            step = checkpoint_step(folder)
            if step in tokens_at and (keep_every <= 0 or kept_for_curve(step, keep_every)):
                points.append({"point": f"{run.name}@{step}", "adapter": str(folder / "adapter"), "step": step,
                               "tokens": tokens_at[step]})
        if (run / FINAL_ADAPTER).is_dir() and log:
            last = int(log[-1]["step"])
            points = [p for p in points if p["point"] != f"{run.name}@{last}"]
            points.append({"point": f"{run.name}@final", "adapter": str(run / FINAL_ADAPTER), "step": last,
                           "tokens": tokens_at[last]})
        before = total
    return points
