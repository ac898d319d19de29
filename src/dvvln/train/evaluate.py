"""Step accuracy of a tuned model on held-out teacher-forced steps.

The model generates its own CoT greedily and the action letter is read from what it
wrote; scoring a letter directly after "Output:" would under-report a CoT-trained
model (DESIGN.md 7). Baselines computed from the same records put the number in
context: chance (1 / options) and the rule "go forward (else the first move), stopping
at the last step" (it knows when to stop, so it is an optimistic bar).
"""

from __future__ import annotations

import re
from collections import defaultdict
from typing import Optional, Sequence

from dvvln.agent.prompts import MEV_ACTION_PREFIX, prompt_observation_options
from dvvln.llm.base import LLMBackend

_ACTION = re.compile(r"Action:\s*([A-Z]{1,2})\b")


def parse_action(text: str) -> Optional[str]:
    """The letter after the first ``Action:``; None when the output has no action."""
    match = _ACTION.search(text)
    return match.group(1) if match else None


def forward_rule(record: dict) -> str:
    """Baseline letter: stop at the last step, else the first "go forward" option, else B."""
    if record["gt_letter"] == "A":
        return "A"
    directions = record.get("directions") or []
    for index, direction in enumerate(directions):
        if direction == "go forward":
            return _letter(index)
    return "B" if len(directions) != 1 else "A"


def _letter(index: int) -> str:
    from dvvln.env.observations import option_letter

    return option_letter(index)


def step_accuracy(
    backend: LLMBackend,
    records: Sequence[dict],
    max_new_tokens: int = 40,
    batch_size: int = 32,
) -> dict:
    """Greedy step accuracy over cot/act records (each needs ``prompt`` and ``gt_letter``),
    also on episodes' first steps alone: on R2R the first move decides most episodes and
    is the one the go-forward rule gets least often right."""
    usable = [r for r in records if r.get("task") in ("cot", "act") and r.get("gt_letter")]
    if not usable:
        raise ValueError("no cot/act records with gt_letter to evaluate")
    outputs: list[str] = []
    for start in range(0, len(usable), batch_size):
        chunk = usable[start : start + batch_size]
        texts = backend.generate([r["prompt"] for r in chunk], n=1, temperature=0.0,
                                 max_new_tokens=max_new_tokens, stop=("\n",))
        outputs.extend(t[0] if t else "" for t in texts)
    correct = parsed = stop_total = stop_correct = 0
    letters = [parse_action(text) for text in outputs]
    for record, letter in zip(usable, letters):
        parsed += letter is not None
        correct += letter == record["gt_letter"]
        if record["gt_letter"] == "A":
            stop_total += 1
            stop_correct += letter == "A"
    n = len(usable)
    chance = sum(1.0 / max(1, int(r.get("n_options", 1))) for r in usable) / n
    forward = sum(forward_rule(r) == r["gt_letter"] for r in usable) / n
    first = [(r, letter) for r, letter in zip(usable, letters) if r.get("step") == 0]
    return {
        "steps": n,
        "accuracy": correct / n,
        "parsed": parsed / n,
        "stop_recall": stop_correct / stop_total if stop_total else None,
        "chance": chance,
        "forward_with_oracle_stop": forward,
        "first_steps": len(first),
        "first_step_accuracy": sum(letter == r["gt_letter"] for r, letter in first) / len(first) if first else None,
        "first_step_forward": sum(forward_rule(r) == r["gt_letter"] for r, _ in first) / len(first) if first else None,
        "examples": [{"episode_id": r.get("episode_id"), "step": r.get("step"), "gt": r["gt_letter"], "output": t}
                     for r, t in list(zip(usable, outputs))[:5]],
    }


def tfv_pair_ranking(records: Sequence[dict], p_true: Sequence[float]) -> dict:
    """How well p(True) ranks candidates, which is all a selector uses: the share of
    (correct, wrong) TFV record pairs of one step where the correct candidate has the
    higher p(True), ties counting half (0.5: no signal)."""
    steps: dict = defaultdict(lambda: {True: [], False: []})
    for record, p in zip(records, p_true):
        steps[(record["episode_id"], record["step"])][bool(record["label"])].append(p)
    wins = ties = pairs = 0
    for step in steps.values():
        for right in step[True]:
            for wrong in step[False]:
                pairs += 1
                wins += right > wrong
                ties += right == wrong
    return {"tfv_pairs": pairs, "tfv_pair_ranking": (wins + 0.5 * ties) / max(1, pairs),
            "tfv_pair_ties": ties / max(1, pairs)}


def mev_option_ranking(backend: LLMBackend, records: Sequence[dict]) -> dict:
    """How often the expert's option makes the masked entity most likely: each MEV
    record's prompt is scored once per option of its step (its action line swapped),
    beside chance (the mean of 1 / options). A record whose prompt does not list
    ``n_options`` options is skipped and counted. A tie for the top is a miss."""
    prompts: list[str] = []
    entities: list[str] = []
    steps: list[tuple[str, list[tuple[str, int]]]] = []
    skipped = 0
    action_line = "\n" + MEV_ACTION_PREFIX
    for record in records:
        prompt = record["prompt"]
        options = prompt_observation_options(prompt)
        if action_line not in prompt or not options or len(options) != record.get("n_options", len(options)):
            skipped += 1
            continue
        head, action = prompt.rsplit(action_line, 1)
        rest = action.split("\n", 1)[1] if "\n" in action else ""
        rows = []
        for option in options:
            rows.append((option.split(".", 1)[0], len(prompts)))
            prompts.append(f"{head}{action_line}{option}\n{rest}")
            entities.append(" " + record["masked_entity"])
        steps.append((record["gt_letter"], rows))
    logps = backend.score(prompts, entities) if prompts else []
    top = 0
    for expert, rows in steps:
        scores = {letter: logps[index] for letter, index in rows}
        best = max(scores.values())
        top += [letter for letter, value in scores.items() if value == best] == [expert]
    return {"mev_ranked_steps": len(steps), "mev_skipped": skipped,
            "mev_expert_option_top1": top / max(1, len(steps)),
            "mev_top1_chance": sum(1 / len(rows) for _, rows in steps) / max(1, len(steps))}
