"""Step accuracy of a tuned model on held-out teacher-forced steps.

The model generates its own CoT greedily and the action letter is read from what it
wrote, by the navigator's own parser (``dvvln.agent.parser.parse_cot``: the letter after
``Action:``, else after ``View match:``), so the metric reads the letter the navigator
would execute; scoring a letter directly after "Output:" would under-report a
CoT-trained model (DESIGN.md 7). Baselines computed from the same records put the
number in context: chance (1 / options) and the instruction-free forward rule
(``dvvln.env.observations.forward_letter``, which the label builder records as each
record's ``forward``) with an oracle stop: it stops where the expert stops, so it is an
optimistic bar.
"""

from __future__ import annotations

from collections import defaultdict
from typing import Mapping, Optional, Sequence

from dvvln.agent.parser import parse_cot
from dvvln.agent.prompts import MEV_ACTION_PREFIX, normalize_entity, prompt_observation_options
from dvvln.env.observations import option_letter
from dvvln.llm.base import LLMBackend

FORWARD_FIELD = "forward"
"""The label record field holding the forward rule's letter at the record's step."""


def record_letters(record: dict) -> list[str]:
    """The option letters of a record's step: ``n_options`` of them (A, B, ...), else
    the ones its prompt lists."""
    if record.get("n_options") is not None:
        return [option_letter(i) for i in range(int(record["n_options"]))]
    letters = [option.split(".", 1)[0].strip() for option in prompt_observation_options(record.get("prompt", ""))]
    if not letters:
        raise ValueError(f"record {record.get('episode_id')} step {record.get('step')}: neither n_options nor "
                         "an observation in its prompt says which letters are options")
    return letters


def read_letter(record: dict, output: str) -> Optional[str]:
    """The letter the navigator would read from ``output`` at the record's step; None
    when the output is unparsable."""
    return parse_cot(output, record_letters(record)).action


def check_forward_field(records: Sequence[dict]) -> None:
    """Refuse records written before the label builder recorded the forward rule."""
    missing = [r for r in records if FORWARD_FIELD not in r]
    if missing:
        first = missing[0]
        raise ValueError(
            f"{len(missing)} of {len(records)} records have no {FORWARD_FIELD!r} field (the forward rule's letter "
            f"at the step; e.g. episode {first.get('episode_id')} step {first.get('step')}): they were written "
            "before the label builder recorded it; rebuild the labels with `dvvln labels`")


def forward_baseline(record: dict) -> str:
    """The baseline's letter at a labelled step: stop where the expert stops (the oracle
    stop), else the forward rule's letter recorded in the record's ``forward`` field."""
    if record["gt_letter"] == "A":
        return "A"
    if FORWARD_FIELD not in record:
        check_forward_field([record])
    return record[FORWARD_FIELD]


def step_accuracy(
    backend: LLMBackend,
    records: Sequence[dict],
    max_new_tokens: int = 40,
    batch_size: int = 32,
    known: Optional[Mapping[str, str]] = None,
) -> dict:
    """Greedy step accuracy over cot/act records (each needs ``prompt`` and ``gt_letter``),
    also on episodes' first steps alone: on R2R the first move decides most episodes and
    is the one the forward rule gets least often right. Where the expert moves, it
    splits the steps by the forward rule: ``expert_move_where_forward_wrong`` is how often
    the model takes the expert's move where the rule would not (what only reading the
    instruction gives), ``missed_move_where_forward_right`` how often it misses the move
    where the rule would take it. Every record needs the
    ``forward`` field the label builder writes (older labels are refused: rebuild them
    with ``dvvln labels``). ``known``: outputs already generated (:func:`greedy_outputs`)."""
    usable = [r for r in records if r.get("task") in ("cot", "act") and r.get("gt_letter")]
    if not usable:
        raise ValueError("no cot/act records with gt_letter to evaluate")
    check_forward_field(usable)
    outputs = greedy_outputs(backend, [r["prompt"] for r in usable], max_new_tokens, batch_size, known)
    correct = parsed = stop_total = stop_correct = 0
    letters = [read_letter(record, text) for record, text in zip(usable, outputs)]
    for record, letter in zip(usable, letters):
        parsed += letter is not None
        correct += letter == record["gt_letter"]
        if record["gt_letter"] == "A":
            stop_total += 1
            stop_correct += letter == "A"
    n = len(usable)
    chance = sum(1.0 / max(1, int(r.get("n_options", 1))) for r in usable) / n
    forward = sum(forward_baseline(r) == r["gt_letter"] for r in usable) / n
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
        "first_step_forward": sum(forward_baseline(r) == r["gt_letter"] for r, _ in first) / len(first) if first else None,
        **move_split(usable, letters),
        "examples": [{"episode_id": r.get("episode_id"), "step": r.get("step"), "gt": r["gt_letter"], "output": t}
                     for r, t in list(zip(usable, outputs))[:5]],
    }


def greedy_outputs(backend: LLMBackend, prompts: Sequence[str], max_new_tokens: int = 40, batch_size: int = 32,
                   known: Optional[Mapping[str, str]] = None) -> list[str]:
    """The greedy continuation of each prompt, up to its first newline. Prompts in
    ``known`` (prompt -> output, e.g. ``dict(zip(prompts, greedy_outputs(...)))`` of an
    earlier call with the same settings) are not generated again."""
    known = known or {}
    todo = list(dict.fromkeys(p for p in prompts if p not in known))
    made: dict[str, str] = {}
    for start in range(0, len(todo), batch_size):
        batch = todo[start : start + batch_size]
        texts = backend.generate(batch, n=1, temperature=0.0, max_new_tokens=max_new_tokens, stop=("\n",))
        made.update((prompt, t[0] if t else "") for prompt, t in zip(batch, texts))
    return [known[p] if p in known else made[p] for p in prompts]


def move_split(records: Sequence[dict], letters: Sequence[Optional[str]]) -> dict:
    """Where the expert moves, split by the forward rule: the share of the moves the rule
    misses that the model takes (what only reading the instruction gives), and the share
    of those the rule takes that the model misses."""
    moves = [(r, letter) for r, letter in zip(records, letters) if r["gt_letter"] != "A"]
    forward_wrong = [(r, letter) for r, letter in moves if r[FORWARD_FIELD] != r["gt_letter"]]
    forward_right = [(r, letter) for r, letter in moves if r[FORWARD_FIELD] == r["gt_letter"]]
    return {
        "moves_forward_wrong": len(forward_wrong),
        "expert_move_where_forward_wrong": (sum(letter == r["gt_letter"] for r, letter in forward_wrong)
                                            / len(forward_wrong) if forward_wrong else None),
        "moves_forward_right": len(forward_right),
        "missed_move_where_forward_right": (sum(letter != r["gt_letter"] for r, letter in forward_right)
                                            / len(forward_right) if forward_right else None),
    }


def given_prediction(backend: LLMBackend, records: Sequence[dict], max_new_tokens: int = 40,
                     batch_size: int = 32, known: Optional[Mapping[str, str]] = None) -> dict:
    """Where the chain breaks, on cot records: how often the model's own Prediction is
    the label's (compared by ``normalize_entity``), its step accuracy where it is and
    where it is not, and its step accuracy when the label's ``Prediction: X.`` is
    written for it and it goes on from ``View match:`` (what the rest of the chain does
    with the right landmark), split by the forward rule as in ``step_accuracy``. A
    record whose target has no Prediction is skipped and counted. ``known``: the free
    outputs already generated (:func:`greedy_outputs`)."""
    usable, truths = [], []
    for record in records:
        truth = parse_cot(record.get("target", ""), record_letters(record)).prediction if record.get("task") == "cot" else None
        if truth and record.get("gt_letter"):
            usable.append(record)
            truths.append(truth)
    if not usable:
        raise ValueError("no cot records with a Prediction in their target and a gt_letter")
    check_forward_field(usable)
    own = [parse_cot(text, record_letters(r)) for r, text in
           zip(usable, greedy_outputs(backend, [r["prompt"] for r in usable], max_new_tokens, batch_size, known))]
    written = [f" Prediction: {truth}. View match:" for truth in truths]
    forced = greedy_outputs(backend, [r["prompt"] + w for r, w in zip(usable, written)], max_new_tokens, batch_size)
    letters = [read_letter(r, w + text) for r, w, text in zip(usable, written, forced)]
    same = [p.prediction is not None and normalize_entity(p.prediction) == normalize_entity(t)
            for p, t in zip(own, truths)]

    def accuracy(rows: list[int], chosen: Sequence[Optional[str]]) -> Optional[float]:
        return sum(chosen[i] == usable[i]["gt_letter"] for i in rows) / len(rows) if rows else None

    own_letters = [p.action for p in own]
    right = [i for i, s in enumerate(same) if s]
    wrong = [i for i, s in enumerate(same) if not s]
    return {
        "steps": len(usable),
        "skipped": sum(r.get("task") == "cot" for r in records) - len(usable),
        "own_prediction_is_the_label": len(right) / len(usable),
        "accuracy_where_own_prediction_right": accuracy(right, own_letters),
        "accuracy_where_own_prediction_wrong": accuracy(wrong, own_letters),
        "accuracy_given_prediction": accuracy(list(range(len(usable))), letters),
        "given_prediction": move_split(usable, letters),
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
