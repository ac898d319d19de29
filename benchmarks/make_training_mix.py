"""Sample a seeded training mix of tasks from full label files (CPU training cannot
use all of them): N cot, N tfv, N mev records, shuffled; plus a validation mix.

    python benchmarks/make_training_mix.py --train T.jsonl --val V.jsonl --out PREFIX --cot 2400 --tfv 1200 --mev 600

``--exclude`` leaves out records already trained on (earlier mixes), so a continuation
sees new instructions; ``--first-step-share`` sets the share of cot records taken at an
episode's first step, where a wrong move loses most episodes (by default the share is
whatever the seeded sample gives, about the label file's own 17% on R2R).

``--on-path-only`` leaves out the off-path states (records with ``off_path: true``, from
``dvvln labels --off-path``), so a twin mix without them can be drawn from the same file
with the same seed and count.

``--overlap-agrees-only`` keeps, of the steps where the expert moves, only those where
the word-overlap rule given the label's landmark takes the expert's move
(``dvvln.train.matching.overlap_agrees``: the captions point at it, or say nothing and
the expert goes forward), so that the View match the CoT teaches is one the prompt's
captions show; stops are thinned by the same share (seeded), so the share of stops
stays the file's. A step's cot record decides for all of its records.
``--cue-agrees-only`` does the same with the cue agent's rule
(``dvvln.train.matching.cue_agrees``: the instruction's next turn word), so every move
kept is one that following the turn words takes.

``--forward-per-turn R`` then keeps at most R forward moves (the expert's letter is
the forward rule's) per turn (any other move), a seeded draw of them, and thins the
stops by the share of moves dropped: on R2R's labels forward moves outnumber turns about
three to two, and after ``--cue-agrees-only`` six to one.

``--steps-of MIX`` keeps only the steps that another mix holds (its records' episode,
step and deviation), so a label file built another way (e.g. ``dvvln labels
--option-order shuffled``) gives the twin of a mix drawn with a rule that needs
straight-first lettering; with ``--whole-steps`` and the same seed the steps come in
the same order.

``--whole-steps N`` instead draws N steps (episode, step, deviation) and keeps every
record of each whose task ``--tasks`` names (cot, tfv and mev by default; add pred, vm
and act for the pretraining stage): the mix shared-prefix packing (``dvvln train
--packing``) gains from, since a step's records that share a prompt then train as one row.

    python benchmarks/make_training_mix.py --train T.jsonl --val V.jsonl --out PREFIX --whole-steps 20000
"""

from __future__ import annotations

import argparse
import json
import random

from dvvln.train.data import read_records, step_key
from dvvln.train.matching import cue_agrees, overlap_agrees


def only_kept(by_step: dict, by_task: dict, *pools: list) -> tuple:
    """``by_task`` and each pool of lines, restricted to the lines of the steps left in ``by_step``."""
    kept = {line for lines in by_step.values() for line in lines}
    return ({task: [line for line in lines if line in kept] for task, lines in by_task.items()},
            *([line for line in pool if line in kept] for pool in pools))


def record_key(record: dict) -> tuple:
    return (record["task"], record.get("episode_id"), record.get("step"), record["prompt"], record["target"])


def balance_moves(steps, kinds: dict[tuple, str], forward_per_turn: float, seed: int) -> set[tuple]:
    """The step keys to drop so that at most ``forward_per_turn`` forward moves remain
    per turn (a seeded draw), and the stops by the share of moves dropped."""
    by_kind: dict[str, list[tuple]] = {"stop": [], "forward": [], "turn": []}
    for key in sorted(steps, key=repr):
        if key in kinds:
            by_kind[kinds[key]].append(key)
    forward, turns, stops = by_kind["forward"], by_kind["turn"], by_kind["stop"]
    keep_forward = min(len(forward), round(forward_per_turn * len(turns)))
    drop = set(random.Random(f"{seed}:forward").sample(forward, len(forward) - keep_forward))
    moves = len(forward) + len(turns)
    keep_stops = round(len(stops) * (keep_forward + len(turns)) / moves) if moves else len(stops)
    drop |= set(random.Random(f"{seed}:balance-stops").sample(stops, len(stops) - keep_stops))
    return drop


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--train", required=True)
    parser.add_argument("--val", required=True)
    parser.add_argument("--out", required=True, help="prefix: writes PREFIX_train_mix.jsonl and PREFIX_val_mix.jsonl")
    parser.add_argument("--cot", type=int, default=2400)
    parser.add_argument("--tfv", type=int, default=1200)
    parser.add_argument("--mev", type=int, default=600)
    parser.add_argument("--val-records", "--val-n", dest="val_n", type=int, default=300)
    parser.add_argument("--exclude", nargs="*", default=[], help="mix files whose records are left out")
    parser.add_argument("--first-step-share", type=float, default=None,
                        help="share of the cot records drawn from episodes' first steps (0-1)")
    parser.add_argument("--whole-steps", type=int, default=None,
                        help="draw N steps and keep all their cot/tfv/mev records (instead of --cot/--tfv/--mev)")
    parser.add_argument("--tasks", default="cot,tfv,mev",
                        help="comma list of the record tasks kept (with --whole-steps, any of pred,vm,act,cot,tfv,mev)")
    parser.add_argument("--on-path-only", action="store_true",
                        help="leave out the off-path states (records with off_path: true)")
    parser.add_argument("--overlap-agrees-only", action="store_true",
                        help="keep only the moves the word-overlap rule takes (dvvln.train.matching.overlap_agrees)")
    parser.add_argument("--cue-agrees-only", action="store_true",
                        help="keep only the moves the cue agent's rule takes (dvvln.train.matching.cue_agrees)")
    parser.add_argument("--forward-per-turn", type=float, default=None,
                        help="keep at most R forward moves per turn (seeded); stops thinned by the same share")
    parser.add_argument("--steps-of", default=None, metavar="MIX",
                        help="keep only the steps (episode, step, deviation) of the records of MIX")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    tasks = [task for task in args.tasks.split(",") if task]
    if args.whole_steps is None and set(tasks) - {"cot", "tfv", "mev"}:
        parser.error("--tasks beyond cot,tfv,mev needs --whole-steps (the per-task counts are --cot/--tfv/--mev)")
    if args.whole_steps is not None and (args.whole_steps <= 0 or args.first_step_share is not None):
        parser.error("--whole-steps must be positive and does not combine with --first-step-share")
    if args.first_step_share is not None and not 0.0 <= args.first_step_share <= 1.0:
        parser.error("--first-step-share must lie in [0, 1]")
    if args.overlap_agrees_only and args.cue_agrees_only:
        parser.error("--overlap-agrees-only and --cue-agrees-only: choose one rule")
    if args.forward_per_turn is not None and args.forward_per_turn < 0:
        parser.error("--forward-per-turn must be >= 0")
    if args.steps_of is not None and (args.overlap_agrees_only or args.cue_agrees_only or args.forward_per_turn is not None):
        parser.error("--steps-of takes its steps from the mix it names: drop the rules that choose steps")
    agrees = overlap_agrees if args.overlap_agrees_only else cue_agrees if args.cue_agrees_only else None
    excluded = set()
    for path in args.exclude:
        with open(path) as handle:
            excluded.update(record_key(json.loads(line)) for line in handle)
    by_task: dict[str, list[str]] = {task: [] for task in tasks}
    by_step: dict[tuple, list[str]] = {}  # the records of each (episode, step, deviation), for --whole-steps
    # --overlap-agrees-only / --cue-agrees-only: every move and every stop, and the moves left out
    move_steps: set[tuple] = set()
    stop_steps: set[tuple] = set()
    disagree: set[tuple] = set()
    kinds: dict[tuple, str] = {}  # stop, forward or turn, from each step's cot record (--forward-per-turn)
    first_step_cot: list[str] = []  # the cot lines taken at an episode's first step
    later_cot: list[str] = []
    with open(args.train) as handle:
        for number, line in enumerate(handle, start=1):
            record = json.loads(line)
            task = record["task"]
            try:
                key = step_key(record)
            except KeyError as missing:
                raise SystemExit(f"{args.train} record {number}: no field {missing} (labels from `dvvln labels` carry it)")
            if args.on_path_only and record.get("off_path"):
                continue
            if task == "cot" and "gt_letter" in record:
                expert = record["gt_letter"]
                kinds[key] = "stop" if expert == "A" else "forward" if expert == record.get("forward") else "turn"
            if agrees is not None and task == "cot":
                (stop_steps if record.get("gt_letter") == "A" else move_steps).add(key)
                if agrees(record) is False:
                    disagree.add(key)
            if task in by_task and (not excluded or record_key(record) not in excluded):
                by_task[task].append(line)
                by_step.setdefault(key, []).append(line)
                if task == "cot":
                    (first_step_cot if record.get("step") == 0 else later_cot).append(line)
    if disagree:
        # stops are thinned by the share of moves left out (seeded), so the share of stops
        # stays the label file's and the twin without the filter stops as often
        kept_share = 1 - len(disagree) / max(1, len(move_steps))
        ordered = sorted(stop_steps, key=repr)
        thinned = set(random.Random(f"{args.seed}:stops").sample(ordered, len(ordered) - round(kept_share * len(ordered))))
        for key in disagree | thinned:
            by_step.pop(key, None)
        by_task, first_step_cot, later_cot = only_kept(by_step, by_task, first_step_cot, later_cot)
    if args.steps_of is not None:
        wanted = {step_key(record) for record in read_records(args.steps_of)}  # clear errors, xz too
        missing = wanted - set(by_step)
        if missing:
            raise SystemExit(f"{args.steps_of}: {len(missing)} of its {len(wanted)} steps have no record in {args.train}, "
                             f"e.g. {sorted(missing, key=repr)[0]}")
        by_step = {key: lines for key, lines in by_step.items() if key in wanted}
        by_task, first_step_cot, later_cot = only_kept(by_step, by_task, first_step_cot, later_cot)
    if args.forward_per_turn is not None:
        for key in balance_moves(by_step, kinds, args.forward_per_turn, args.seed):
            by_step.pop(key)
        by_task, first_step_cot, later_cot = only_kept(by_step, by_task, first_step_cot, later_cot)
    rng = random.Random(args.seed)
    mix: list[str] = []
    if args.whole_steps is not None:
        steps = sorted(by_step, key=repr)
        for key in rng.sample(steps, min(args.whole_steps, len(steps))):
            mix += by_step[key]
    counts = {} if args.whole_steps is not None else {
        task: count for task, count in (("cot", args.cot), ("tfv", args.tfv), ("mev", args.mev)) if task in by_task}
    for task, count in counts.items():
        pool = by_task[task]
        if task == "cot" and args.first_step_share is not None:
            n_first = min(len(first_step_cot), round(count * args.first_step_share))
            mix += rng.sample(first_step_cot, n_first) + rng.sample(later_cot, min(count - n_first, len(later_cot)))
        else:
            mix += rng.sample(pool, min(count, len(pool)))
    rng.shuffle(mix)
    with open(f"{args.out}_train_mix.jsonl", "w") as handle:
        handle.writelines(mix)
    val = [line for line in open(args.val) if json.loads(line)["task"] in by_task]
    rng.shuffle(val)
    with open(f"{args.out}_val_mix.jsonl", "w") as handle:
        handle.writelines(val[: args.val_n])
    print(f"{len(mix)} training records ({len(excluded)} excluded keys), {min(len(val), args.val_n)} validation records")


if __name__ == "__main__":
    main()
