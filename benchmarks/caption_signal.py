"""How much a step's prompt text says about the expert's move, with no model: given the
label's own landmark (the Prediction of its CoT target), the word-overlap rule takes the
option whose caption best holds the landmark (``dvvln.train.matching.overlap_letter``:
content words, head noun double; ties, no overlap among them, go to the forward rule's
letter, else to the first letter). Its accuracy over the steps where the expert moves,
beside the forward rule's, is a ceiling of sorts for the View match a model learns from
these captions.
Split as in ``step_accuracy.py``: the moves the forward rule misses (the expert turns)
and those it takes. Also, at those steps: how often the landmark's head noun is in the
expert option's caption against the mean other move option, and how often the turn word
of the expert's direction (left, right, back or around, up, down) is in the instruction
against the other turning options'. On-path cot records only (off-path states are
skipped). One JSON object per labels file.

    python benchmarks/caption_signal.py --labels runs/caps/sum12.jsonl runs/caps/sum0.jsonl runs/caps/full0.jsonl
"""

from __future__ import annotations

import argparse
import json
import re
from typing import Optional

from dvvln.env.observations import option_index, option_letter
from dvvln.train.data import read_records
from dvvln.train.matching import content_words, head_noun, move_captions, overlap_letter

TURN_WORDS = {"left": r"\bleft\b", "right": r"\bright\b", "back": r"\b(back|around|behind)\b",
              "up": r"\b(up|upstairs)\b", "down": r"\b(down|downstairs)\b"}
_INSTRUCTION = re.compile(r"Instruction: (.*?) Observation:", re.S)


def turn_word(direction: str) -> Optional[str]:
    """The turn word of an option's direction phrase ("turn left" -> left; "go forward": None)."""
    return next((word for word in TURN_WORDS if word in direction), None)


def signal(records: list[dict]) -> dict:
    counts = {kind: {"steps": 0, "overlap_right": 0, "forward_right": 0, "head_in_expert": 0, "head_in_other": 0.0,
                     "turn_word_expert": 0, "turn_word_other": 0.0, "with_other_turns": 0} for kind in ("turn", "forward")}
    for record in records:
        if record.get("task") != "cot" or record.get("off_path") or record.get("gt_letter") in (None, "A"):
            continue
        expert, forward = record["gt_letter"], record["forward"]
        captions = move_captions(record["prompt"])
        if expert not in captions:
            raise ValueError(f"episode {record.get('episode_id')} step {record.get('step')}: the expert's letter "
                             f"{expert} is not among the prompt's options {sorted(captions)}")
        row = counts["turn" if expert != forward else "forward"]
        row["steps"] += 1
        row["overlap_right"] += overlap_letter(record["landmark"], captions, forward) == expert
        row["forward_right"] += forward == expert
        head = head_noun(record["landmark"])
        others = [letter for letter in captions if letter != expert]
        row["head_in_expert"] += head is not None and head in content_words(captions[expert])
        if others:
            row["head_in_other"] += sum(head is not None and head in content_words(captions[o]) for o in others) / len(others)
        found = _INSTRUCTION.search(record["prompt"])
        instruction = found.group(1).lower() if found else ""
        directions = record.get("directions") or []
        word = turn_word(directions[option_index(expert)]) if len(directions) > option_index(expert) else None
        row["turn_word_expert"] += word is not None and re.search(TURN_WORDS[word], instruction) is not None
        other_words = [turn_word(d) for i, d in enumerate(directions) if i and option_letter(i) not in (expert, forward)]
        other_words = [w for w in other_words if w]
        if other_words:
            row["with_other_turns"] += 1
            row["turn_word_other"] += sum(re.search(TURN_WORDS[w], instruction) is not None
                                          for w in other_words) / len(other_words)
    moves = sum(row["steps"] for row in counts.values())
    if not moves:
        raise ValueError("no on-path cot records where the expert moves")
    share = lambda value, n: round(value / n, 4) if n else None  # noqa: E731
    report = {"moves": moves,
              "forward_rule_move_accuracy": share(sum(r["forward_right"] for r in counts.values()), moves),
              "overlap_rule_move_accuracy": share(sum(r["overlap_right"] for r in counts.values()), moves)}
    for kind, row in counts.items():
        n = row["steps"]
        report[kind] = {"steps": n, "overlap_rule_right": share(row["overlap_right"], n),
                        "head_noun_in_expert_caption": share(row["head_in_expert"], n),
                        "head_noun_in_other_caption": share(row["head_in_other"], n),
                        "expert_turn_word_in_instruction": share(row["turn_word_expert"], n),
                        "other_turn_word_in_instruction": share(row["turn_word_other"], row["with_other_turns"])}
    return report


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--labels", nargs="+", required=True, help="labels JSONL files with cot records")
    args = parser.parse_args()
    for path in args.labels:
        print(json.dumps({"labels": path, **signal(read_records(path, tasks=("cot",)))}))


if __name__ == "__main__":
    main()
