"""Learning curve of a training run: at each kept checkpoint (``dvvln train --keep-every``)
and final adapter of one or more run folders, taken in order (a pretraining stage, then
the finetuning stage that continued it), the training tokens seen so far, the greedy
step accuracy on labelled steps drawn with a seed (teacher forced, as
``benchmarks/step_accuracy.py``), and greedy SR on the first N episodes of a split.

    python benchmarks/learning_curve.py --runs runs/long/pretrain runs/long/finetune \\
        --labels runs/labels/holdout_sf.jsonl --sample-steps 100 --split train-holdout --episodes 50 \\
        --out runs/long/curve [--greedy-at finetune@80,finetune@final] [--start r2r]

A point is named ``RUN@STEP`` (``RUN@final`` for the run's adapter). Each point's greedy
run is a ``dvvln eval`` folder under OUT (``greedy-RUN-STEP``), which resumes, and
OUT/curve.json is rewritten after every measure, so a stopped curve picks up where it
was; ``--greedy-at`` limits the greedy runs (the costly part) to the points it names.
``--start ADAPTER`` adds the adapter the first run continued (``--init``) as the point
``start`` at 0 tokens, so the curve shows what the runs changed.
OUT/curve.png plots both measures against tokens.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from dvvln.train.checkpoint import curve_points


def write_json(path: Path, data) -> None:
    handle, scratch = tempfile.mkstemp(dir=path.parent, prefix=".curve-")
    with os.fdopen(handle, "w") as stream:
        json.dump(data, stream, indent=1)
    os.replace(scratch, path)


def drawn_steps(labels: Path, n: int, seed: int) -> list[dict]:
    from dvvln.train.data import draw_steps, read_records, step_key

    records = read_records(labels, tasks=("cot",))
    drawn = draw_steps(records, n, seed)
    return [r for r in records if step_key(r) in drawn]


def greedy_sr(adapter: str, split: str, episodes: int, folder: Path, threads: int, workers: int) -> dict:
    command = ["dvvln", "eval", "--split", split, "--selector", "greedy", "--adapter", adapter, "--limit",
               str(episodes), "--batch-episodes", str(min(episodes, 50)), "--seed", "0", "--threads", str(threads),
               "--out", str(folder), "--quiet"]
    if workers > 1:  # shards of one run on a local Ray cluster: the same results as one process
        command += ["--ray", "local", "--workers", str(workers)]
    subprocess.run(command, check=True)
    metrics = json.loads((folder / "metrics.json").read_text())
    return {"SR": metrics["SR"], "SR_CI": metrics.get("CI", {}).get("SR"), "episodes": metrics["episodes"],
            "ended_by": metrics.get("ended_by"), "greedy_run": str(folder)}


def plot(points: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(6.4, 3.8))
    for key, label, marker in (("step_accuracy", "step accuracy (teacher forced)", "o"), ("SR", "greedy SR", "s")):
        shown = [p for p in points if key in p]
        axis.plot([p["tokens"] / 1e6 for p in shown], [p[key] for p in shown], marker=marker, label=label)
    axis.set_xlabel("training tokens computed (millions)")
    axis.set_ylabel("%")
    axis.grid(alpha=0.3)
    axis.legend()
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--runs", nargs="+", required=True, help="run folders of `dvvln train`, in training order")
    parser.add_argument("--labels", required=True, help="labels JSONL with cot records, for step accuracy")
    parser.add_argument("--sample-steps", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--split", default="train-holdout")
    parser.add_argument("--episodes", type=int, default=50, help="greedy SR on the first N episodes (0: none)")
    parser.add_argument("--greedy-at", default=None, help="comma list of points (RUN@STEP, RUN@final) for greedy SR")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--workers", type=int, default=1, help="greedy runs over N local Ray workers")
    parser.add_argument("--start", default=None, help="the adapter the first run continued: point 'start', 0 tokens")
    parser.add_argument("--out", required=True)
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    curve_file = out / "curve.json"
    done = {p["point"]: p for p in json.loads(curve_file.read_text())["points"]} if curve_file.is_file() else {}
    start = [{"point": "start", "adapter": args.start, "step": 0, "tokens": 0}] if args.start else []
    points = [{**p, **done.get(p["point"], {})} for p in start + curve_points([Path(r) for r in args.runs])]
    greedy_at = None if args.greedy_at is None else set(args.greedy_at.split(","))
    steps = None
    from dvvln.eval.backends import make_backend
    from dvvln.train.evaluate import step_accuracy

    for point in points:
        if "step_accuracy" not in point:
            steps = steps if steps is not None else drawn_steps(Path(args.labels), args.sample_steps, args.seed)
            backend = make_backend("hf", adapter=point["adapter"], threads=args.threads)
            report = step_accuracy(backend, steps)
            del backend
            point["step_accuracy"] = round(100.0 * report["accuracy"], 2)
            point["steps_scored"] = report["steps"]
            point.update({key: report[key] for key in ("parsed", "stop_recall", "forward_with_oracle_stop",
                                                       "expert_move_where_forward_wrong",
                                                       "missed_move_where_forward_right")})
        if args.episodes and "SR" not in point and (greedy_at is None or point["point"] in greedy_at):
            folder = out / ("greedy-" + point["point"].replace("@", "-"))
            point.update(greedy_sr(point["adapter"], args.split, args.episodes, folder, args.threads, args.workers))
        write_json(curve_file, {"runs": args.runs, "labels": args.labels, "sample_steps": args.sample_steps,
                                "seed": args.seed, "split": args.split, "episodes": args.episodes,
                                "command": " ".join(["python", Path(sys.argv[0]).as_posix(), *sys.argv[1:]]),
                                "points": points})
        sr = f"{point['SR']:.1f}" if "SR" in point else "-"
        print(f"{point['point']:>20}  {point['tokens'] / 1e6:6.3f}M tokens  step acc {point['step_accuracy']:5.1f}"
              f"  greedy SR {sr}", flush=True)
    plot(points, out / "curve.png")


if __name__ == "__main__":
    main()
