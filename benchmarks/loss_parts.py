"""Where an adapter's loss lies on labelled steps (teacher forced): the mean loss per
target token and its share of the summed loss, by part. A CoT target splits into its
landmark (after ``Prediction:``), its two deciding letters (after ``View match:`` and
``Action:``) and the fixed words with the EOS; a TFV or MEV target into its answer and
the EOS. The parts are found by the parser's own patterns (agent.parser).

    python benchmarks/loss_parts.py --labels runs/labels/holdout_sf.jsonl --adapter DIR --sample-steps 100
"""

from __future__ import annotations

import argparse
import json

import torch
import torch.nn.functional as F

from dvvln.llm.loading import load_causal_lm
from dvvln.train.data import cot_token_parts, draw_steps, read_records, step_key
from dvvln.train.loss import autocast_context


def token_parts(record: dict, offsets) -> list[str]:
    """The part of each target token (the EOS, appended after ``offsets``, included)."""
    if record["task"] != "cot":
        return [f"{record['task']} answer"] * len(offsets) + ["fixed words, EOS"]
    parts = cot_token_parts(record["target"], offsets)
    return [part if part != "fixed words" else "fixed words, EOS" for part in parts] + ["fixed words, EOS"]


@torch.no_grad()
def loss_parts(model, tokenizer, records: list[dict], autocast: str) -> dict:
    totals: dict[str, list[float]] = {}
    for record in records:
        prompt = tokenizer(record["prompt"])["input_ids"]
        encoded = tokenizer(record["target"], add_special_tokens=False, return_offsets_mapping=True)
        target = encoded["input_ids"] + [tokenizer.eos_token_id]
        with autocast_context(autocast):
            logits = model(input_ids=torch.tensor([prompt + target])).logits[0, len(prompt) - 1:-1].float()
        losses = F.cross_entropy(logits, torch.tensor(target), reduction="none").tolist()
        for part, loss in zip(token_parts(record, encoded["offset_mapping"]), losses):
            total = totals.setdefault(part, [0.0, 0])
            total[0] += loss
            total[1] += 1
    summed, tokens = sum(t[0] for t in totals.values()), sum(t[1] for t in totals.values())
    return {"records": len(records), "tokens": tokens, "mean_loss": summed / max(1, tokens),
            "parts": {part: {"tokens": n, "mean_loss": s / n, "share_of_loss": s / summed if summed else 0.0}
                      for part, (s, n) in sorted(totals.items())}}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--labels", required=True, help="labels JSONL (dvvln labels)")
    parser.add_argument("--adapter", default=None)
    parser.add_argument("--model", default=None)
    parser.add_argument("--tasks", default="cot,tfv", help="record tasks to score")
    parser.add_argument("--sample-steps", type=int, default=100, help="N steps drawn with --seed, all their records")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--autocast", choices=("bf16", "none"), default="bf16")
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    records = read_records(args.labels, tasks=args.tasks.split(","))
    drawn = draw_steps(records, args.sample_steps, args.seed)
    records = [r for r in records if step_key(r) in drawn]
    model, tokenizer = load_causal_lm(args.model, adapter=args.adapter, dtype="fp32")
    model.eval()
    print(json.dumps(loss_parts(model, tokenizer, records, args.autocast), indent=1))


if __name__ == "__main__":
    main()
