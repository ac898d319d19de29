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
of the expert's direction (``dvvln.env.cues``: left, right, back, up, down) is in the
instruction against the other turning options'. On-path cot records only (off-path
states are skipped). One JSON object per labels file.

``--objects`` also asks what NavGPT's object lists (``objects_list``: the objects within
3 m in the 45-degree sector of each move's heading, ``NavGPTObjects``, which the prompts
do not show) would add: each labelled episode is replayed along its reference path
(``train.replay.replay_episode``, episodes of ``--split`` under ``--data``) to find each
option's objects; it reports how often an option has any, the head-noun counts on the
objects, and the overlap rule on the objects alone and on caption and objects together.

    python benchmarks/caption_signal.py --labels runs/caps/sum12.jsonl runs/caps/sum0.jsonl runs/caps/full0.jsonl
    python benchmarks/caption_signal.py --labels runs/caps/sum12.jsonl --objects
"""

from __future__ import annotations

import argparse
import json
import re
from typing import Mapping, Optional

from dvvln.agent.prompts import prompt_instruction
from dvvln.env.captions import NavGPTObjects, NoCaptions
from dvvln.env.cues import instruction_cues, turn_word
from dvvln.env.data_root import connectivity_dir, resolve_data_root
from dvvln.env.datasets import load_episodes
from dvvln.env.graph import GraphStore
from dvvln.env.observations import ObservationBuilder, option_index, option_letter
from dvvln.train.data import read_records
from dvvln.train.replay import replay_episode
from dvvln.train.matching import content_words, head_noun, move_captions, overlap_letter


def option_objects(records: list[dict], root, split: str) -> dict[tuple, dict[str, list[str]]]:
    """(episode, step) -> letter -> the NavGPT objects of each move option, for the
    on-path cot records, from the episodes of ``split`` replayed along their reference
    paths in each record's option order. The options' directions must be the record's."""
    wanted = {(r["episode_id"], r["step"]): r for r in records
              if r.get("task") == "cot" and not r.get("off_path")}
    orders = {episode_id: r["option_order"] for (episode_id, _), r in wanted.items()}
    episodes = {e.episode_id: e for e in load_episodes(root, "r2r", split)}
    graphs, objects = GraphStore(connectivity_dir(root)), NavGPTObjects(root)
    builders: dict[str, ObservationBuilder] = {}
    found: dict[tuple, dict[str, list[str]]] = {}
    for episode_id, order in sorted(orders.items()):
        if episode_id not in episodes:
            raise ValueError(f"episode {episode_id}: not in the {split} split under {root}")
        builder = builders.setdefault(order, ObservationBuilder(NoCaptions(), order=order))
        episode = episodes[episode_id]
        for step, (observation, _, _, _) in enumerate(replay_episode(episode, graphs, builder)):
            record = wanted.get((episode_id, step))
            if record is None:
                continue
            if [o.direction for o in observation.options] != record.get("directions"):
                raise ValueError(f"episode {episode_id} step {step}: the replayed options "
                                 f"{[o.direction for o in observation.options]} are not the record's {record.get('directions')}")
            found[(episode_id, step)] = {o.letter: objects.objects(episode.scan, observation.viewpoint, o.heading)
                                         for o in observation.options if o.letter != "A"}
    return found


def _head_in(head: Optional[str], texts: Mapping[str, str], expert: str) -> tuple[bool, Optional[float]]:
    """Whether the head noun is in the expert option's text, and its mean over the others (None: no others)."""
    others = [letter for letter in texts if letter != expert]
    has = lambda text: head is not None and head in content_words(text)  # noqa: E731
    return has(texts[expert]), (sum(has(texts[o]) for o in others) / len(others) if others else None)


def signal(records: list[dict], objects: Optional[Mapping[tuple, Mapping[str, list[str]]]] = None) -> dict:
    """The counts above; with ``objects`` (:func:`option_objects`) also those on the objects."""
    names = ["steps", "overlap_right", "forward_right", "head_in_expert", "head_in_other", "turn_word_expert",
             "turn_word_other", "with_other_turns", "objects_any", "objects_head_in_expert", "objects_head_in_other",
             "objects_overlap_right", "both_overlap_right"]
    counts = {kind: dict.fromkeys(names, 0) for kind in ("turn", "forward")}
    for record in records:
        if record.get("task") != "cot" or record.get("off_path") or record.get("gt_letter") in (None, "A"):
            continue
        expert, forward = record["gt_letter"], record["forward"]
        where = f"episode {record.get('episode_id')} step {record.get('step')}"
        captions = move_captions(record["prompt"])
        if expert not in captions:
            raise ValueError(f"{where}: the expert's letter {expert} is not among the prompt's options {sorted(captions)}")
        row = counts["turn" if expert != forward else "forward"]
        row["steps"] += 1
        row["overlap_right"] += overlap_letter(record["landmark"], captions, forward) == expert
        row["forward_right"] += forward == expert
        head = head_noun(record["landmark"])
        in_expert, in_other = _head_in(head, captions, expert)
        row["head_in_expert"] += in_expert
        row["head_in_other"] += in_other or 0.0
        if objects is not None:
            listed = objects.get((record["episode_id"], record["step"]))
            if listed is None or set(listed) != set(captions):
                raise ValueError(f"{where}: no objects for the options {sorted(captions)}")
            named = {letter: ", ".join(re.sub(r"_\d+$", "", name) for name in names) for letter, names in listed.items()}
            row["objects_any"] += bool(listed[expert])
            in_expert, in_other = _head_in(head, named, expert)
            row["objects_head_in_expert"] += in_expert
            row["objects_head_in_other"] += in_other or 0.0
            row["objects_overlap_right"] += overlap_letter(record["landmark"], named, forward) == expert
            both = {letter: f"{captions[letter]}, {named[letter]}" for letter in captions}
            row["both_overlap_right"] += overlap_letter(record["landmark"], both, forward) == expert
        cues = set(instruction_cues(prompt_instruction(record["prompt"])))
        directions = record.get("directions") or []
        word = turn_word(directions[option_index(expert)]) if len(directions) > option_index(expert) else None
        row["turn_word_expert"] += word is not None and word in cues
        other_words = [turn_word(d) for i, d in enumerate(directions) if i and option_letter(i) not in (expert, forward)]
        other_words = [w for w in other_words if w]
        if other_words:
            row["with_other_turns"] += 1
            row["turn_word_other"] += sum(w in cues for w in other_words) / len(other_words)
    moves = sum(row["steps"] for row in counts.values())
    if not moves:
        raise ValueError("no on-path cot records where the expert moves")
    share = lambda value, n: round(value / n, 4) if n else None  # noqa: E731
    total = lambda name: sum(r[name] for r in counts.values())  # noqa: E731
    report = {"moves": moves, "forward_rule_move_accuracy": share(total("forward_right"), moves),
              "overlap_rule_move_accuracy": share(total("overlap_right"), moves)}
    if objects is not None:
        report["objects_overlap_rule_move_accuracy"] = share(total("objects_overlap_right"), moves)
        report["caption_and_objects_overlap_rule_move_accuracy"] = share(total("both_overlap_right"), moves)
    for kind, row in counts.items():
        n = row["steps"]
        report[kind] = {"steps": n, "overlap_rule_right": share(row["overlap_right"], n),
                        "head_noun_in_expert_caption": share(row["head_in_expert"], n),
                        "head_noun_in_other_caption": share(row["head_in_other"], n),
                        "expert_turn_word_in_instruction": share(row["turn_word_expert"], n),
                        "other_turn_word_in_instruction": share(row["turn_word_other"], row["with_other_turns"])}
        if objects is not None:
            report[kind].update({"expert_option_has_objects": share(row["objects_any"], n),
                                 "head_noun_in_expert_objects": share(row["objects_head_in_expert"], n),
                                 "head_noun_in_other_objects": share(row["objects_head_in_other"], n),
                                 "objects_overlap_rule_right": share(row["objects_overlap_right"], n),
                                 "caption_and_objects_overlap_rule_right": share(row["both_overlap_right"], n)})
    return report


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--labels", nargs="+", required=True, help="labels JSONL files with cot records")
    parser.add_argument("--objects", action="store_true", help="also the NavGPT object lists of each option")
    parser.add_argument("--data", default=None, help="data root (default: $DVVLN_DATA or ../shared/data)")
    parser.add_argument("--split", default="train", help="the R2R split the labelled episodes come from")
    args = parser.parse_args()
    for path in args.labels:
        records = read_records(path, tasks=("cot",))
        objects = option_objects(records, resolve_data_root(args.data), args.split) if args.objects else None
        print(json.dumps({"labels": path, **signal(records, objects)}))


if __name__ == "__main__":
    main()
