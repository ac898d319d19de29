"""Wall time of a dual decision relative to a greedy one, on the same backend and the
same episodes, in one process (target: dual <= 2x greedy).

    python benchmarks/bench_decision.py --data DIR --split val_unseen --adapter world --episodes 8

Prints per-decision seconds for greedy, dual, dual-ev and dual-adaptive and their ratio
to greedy, with how many decisions were verified or skipped (all samples agreed).
``--sharing both`` (the default) runs every mode twice, with the HF backend's shared
prompt-head prefill on and off, so the saving of prefix reuse is measured in the same
process; ratios are always against greedy with sharing on.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from dvvln.eval.experiments import run_one
from dvvln.eval.setup import EvalSettings, load_eval_data, make_backend


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--data", default=None)
    parser.add_argument("--dataset", default="r2r")
    parser.add_argument("--split", default="val_unseen")
    parser.add_argument("--adapter", default="none")
    parser.add_argument("--model", default=None)
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--modes", default="greedy,dual,dual-ev,dual-adaptive")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--sharing", choices=("both", "on", "off"), default="both")
    args = parser.parse_args()

    from dvvln.env.data_root import resolve_data_root

    root = resolve_data_root(args.data)
    settings = EvalSettings(dataset=args.dataset, split=args.split, limit=args.episodes, K=4, P=4, R=1)
    data = load_eval_data(root, settings)
    backend = make_backend("hf", model=args.model, adapter=args.adapter, threads=args.threads)
    rows = {}
    variants = {"both": (True, False), "on": (True,), "off": (False,)}[args.sharing]
    with tempfile.TemporaryDirectory() as tmp:
        for mode in args.modes.split(","):
            for sharing in variants:
                backend.prefix_sharing = sharing
                settings.selector = mode
                label = mode if sharing else f"{mode} (no reuse)"
                before = backend.usage.cached_prompt_tokens
                begin = time.perf_counter()
                metrics = run_one(backend, data, settings, Path(tmp) / label.replace(" ", "_"))
                seconds = time.perf_counter() - begin
                decisions = metrics["navigator_counts"].get("decisions", 0)
                cached = backend.usage.cached_prompt_tokens - before
                rows[label] = (seconds / max(decisions, 1), decisions, metrics["decision_flags"], metrics["SR"], cached)
    base = rows.get("greedy", next(iter(rows.values())))[0]
    print(f"backend {backend.name}; {len(data.episodes)} episodes of {args.dataset}/{args.split}; K=4 P=4 R=1")
    print(f"{'mode':<24} {'s/decision':>10} {'vs greedy':>9} {'decisions':>9} {'verified':>8} {'agreed':>7} "
          f"{'SR':>6} {'reused tok':>10}")
    for mode, (per, decisions, flags, sr, cached) in rows.items():
        print(f"{mode:<24} {per:>10.3f} {per / base:>8.2f}x {decisions:>9} {flags.get('verified', 0):>8} "
              f"{flags.get('skipped_verification', 0):>7} {sr:>6.1f} {cached:>10}")

if __name__ == "__main__":
    main()
