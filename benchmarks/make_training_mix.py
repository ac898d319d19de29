"""Sample a seeded training mix of tasks from full label files (CPU training cannot
use all of them): N cot, N tfv, N mev records, shuffled; plus a validation mix.

    python benchmarks/make_training_mix.py --train T.jsonl --val V.jsonl --out PREFIX --cot 2400 --tfv 1200 --mev 600
"""

from __future__ import annotations

import argparse
import json
import random


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--train", required=True)
    parser.add_argument("--val", required=True)
    parser.add_argument("--out", required=True, help="prefix: writes PREFIX_train_mix.jsonl and PREFIX_val_mix.jsonl")
    parser.add_argument("--cot", type=int, default=2400)
    parser.add_argument("--tfv", type=int, default=1200)
    parser.add_argument("--mev", type=int, default=600)
    parser.add_argument("--val-records", "--val-n", dest="val_n", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    by_task: dict[str, list[str]] = {"cot": [], "tfv": [], "mev": []}
    with open(args.train) as handle:
        for line in handle:
            task = json.loads(line)["task"]
            if task in by_task:
                by_task[task].append(line)
    rng = random.Random(args.seed)
    mix: list[str] = []
    for task, count in (("cot", args.cot), ("tfv", args.tfv), ("mev", args.mev)):
        mix += rng.sample(by_task[task], min(count, len(by_task[task])))
    rng.shuffle(mix)
    with open(f"{args.out}_train_mix.jsonl", "w") as handle:
        handle.writelines(mix)
    val = [line for line in open(args.val) if json.loads(line)["task"] in by_task]
    rng.shuffle(val)
    with open(f"{args.out}_val_mix.jsonl", "w") as handle:
        handle.writelines(val[: args.val_n])
    print(f"{len(mix)} training records, {min(len(val), args.val_n)} validation records")


if __name__ == "__main__":
    main()
