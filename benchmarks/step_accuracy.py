"""Greedy step accuracy of an adapter on labelled steps (teacher forced: the expert's
history), beside chance and the forward rule (smallest turn) with an oracle stop; with
``--verifiers``, also how well its verifiers do on the labelled TFV and MEV records:
TFV accuracy of p(True) > 0.5 (balanced over the True and False records) and MEV
exact recovery of the masked entity under the expert's action. Selection only needs
the verifiers to rank, so it also reports how often they rank the expert's option
first: TFV, the share of (correct, wrong) candidate pairs of a step where the correct
one has the higher p(True) (ties count half; 0.5 is no signal), beside verifiers that
never read the instruction (True for the forward rule's letter only; with straight-first
lettering, the order B, C, ... with stop last), which the forward prior alone lifts
well above 0.5; MEV, how often the
expert's option gives the masked entity the highest probability among all of the
step's options, beside chance (the mean of 1 / options).

    python benchmarks/step_accuracy.py --labels runs/labels3/r2r_val_seen.jsonl --adapter r2r --limit 300 --verifiers
    # 300 steps drawn across the scan-disjoint split, TFV only
    python benchmarks/step_accuracy.py --labels runs/labels/holdout_sf.jsonl --adapter DIR --sample-steps 300 --verifiers --no-mev
    # only the off-path states of labels built with --off-path (recovery after a wrong move)
    python benchmarks/step_accuracy.py --labels runs/labels/holdout_off.jsonl --adapter DIR --sample-steps 150 --states off
    # where the chain breaks: the model's own Prediction against the label's, and the
    # accuracy when the label's Prediction is written for it
    python benchmarks/step_accuracy.py --labels runs/labels/holdout_sf.jsonl --adapter DIR --sample-steps 100 --given-prediction
"""

from __future__ import annotations

import argparse
import json

from dvvln.agent.parser import parse_entity_answer
from dvvln.agent.prompts import normalize_entity
from dvvln.env.observations import option_index
from dvvln.eval.backends import make_backend
from dvvln.llm.choices import score_choices
from dvvln.train.data import draw_steps, read_records, step_key
from dvvln.train.evaluate import given_prediction, greedy_outputs, mev_option_ranking, step_accuracy, tfv_pair_ranking


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--labels", required=True, help="labels JSONL with cot records (dvvln labels --tasks cot)")
    parser.add_argument("--adapter", default="none")
    parser.add_argument("--model", default=None)
    parser.add_argument("--limit", type=int, default=300, help="first N cot records (and N tfv, N mev)")
    parser.add_argument("--sample-steps", type=int, default=None,
                        help="instead of the first records: N steps drawn with --seed, with all their records")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--states", choices=("all", "on", "off"), default="all",
                        help="keep all steps, only those on the reference path, or only the off-path ones "
                        "(records with off_path: true, from dvvln labels --off-path)")
    parser.add_argument("--given-prediction", action="store_true",
                        help="also: how often the model's Prediction is the label's, and its step accuracy when "
                        "the label's Prediction is written for it (where the chain breaks)")
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--verifiers", action="store_true", help="also score the TFV and MEV records")
    parser.add_argument("--no-mev", action="store_true", help="with --verifiers: TFV only (MEV option ranking "
                        "scores every option of a step, the slowest part)")
    args = parser.parse_args()
    everything = read_records(args.labels, tasks=("cot", "tfv", "mev"))  # the file is read once
    if args.states != "all":
        everything = [r for r in everything if bool(r.get("off_path")) == (args.states == "off")]
    if args.sample_steps is not None:
        # a seeded draw of steps from the whole file, so the steps span its houses; every
        # cot, tfv and mev record of a drawn step is kept (TFV pairs stay whole)
        drawn = draw_steps(everything, args.sample_steps, args.seed)
        chosen = {task: [r for r in everything if r["task"] == task and step_key(r) in drawn]
                  for task in ("cot", "tfv", "mev")}
    else:
        chosen = {task: [r for r in everything if r["task"] == task][:args.limit] for task in ("cot", "tfv", "mev")}
    records = chosen["cot"]
    backend = make_backend("hf", model=args.model, adapter=args.adapter, threads=args.threads)
    # the free-running outputs are generated once and shared with --given-prediction
    prompts = [r["prompt"] for r in records]
    known = dict(zip(prompts, greedy_outputs(backend, prompts)))
    report = step_accuracy(backend, records, known=known)
    report = {k: v for k, v in report.items() if k != "examples"}
    if args.given_prediction:
        report["chain"] = given_prediction(backend, records, known=known)
    if args.verifiers:
        tfv = chosen["tfv"]
        p_true = [p for p, _ in score_choices(backend, [r["prompt"] for r in tfv], [[" True", " False"]] * len(tfv))]
        by_label = {True: [], False: []}
        for record, p in zip(tfv, p_true):
            by_label[bool(record["label"])].append(p)
        report["tfv_records"] = len(tfv)
        report["tfv_balanced_accuracy"] = 0.5 * (sum(p > 0.5 for p in by_label[True]) / max(1, len(by_label[True]))
                                                 + sum(p <= 0.5 for p in by_label[False]) / max(1, len(by_label[False])))
        report["tfv_mean_p_true"] = {str(k): sum(v) / max(1, len(v)) for k, v in by_label.items()}
        report.update(tfv_pair_ranking(tfv, p_true))
        # instruction-free verifiers on the same pairs: True for the forward rule's letter
        # only, and (straight-first lettering) the order B, C, ... with stop last
        # (labels written before records carried candidate_letter and forward have neither)
        lettered = bool(tfv) and all("candidate_letter" in r and "forward" in r for r in tfv)
        if lettered:
            forward_rule = [float(r["candidate_letter"] == r["forward"]) for r in tfv]
            report["tfv_pair_ranking_forward_rule"] = tfv_pair_ranking(tfv, forward_rule)["tfv_pair_ranking"]
        if lettered and all(r.get("option_order") == "straight-first" for r in tfv):
            letter_order = [-99.0 if r["candidate_letter"] == "A" else -float(option_index(r["candidate_letter"])) for r in tfv]
            report["tfv_pair_ranking_letter_order"] = tfv_pair_ranking(tfv, letter_order)["tfv_pair_ranking"]
    if args.verifiers and not args.no_mev:
        # the expert's-action records only (labels built with --mev-mask landmark also hold wrong actions)
        mev = [r for r in chosen["mev"] if r.get("label", True)]
        answers = backend.generate([r["prompt"] for r in mev], max_new_tokens=8, stop=("\n",))
        exact = [normalize_entity(parse_entity_answer(a[0])) == normalize_entity(r["masked_entity"])
                 for r, a in zip(mev, answers)]
        report["mev_records"] = len(mev)
        report["mev_exact_recovery"] = sum(exact) / max(1, len(exact))
        report.update(mev_option_ranking(backend, mev))
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
