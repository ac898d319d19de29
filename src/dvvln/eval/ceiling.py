"""What a run's traces say against the teacher action (env.teacher): the candidate
ceiling and the verifiers' accuracy.

Every step trace written by the runner carries ``teacher``, the teacher's letters at
that state. From those, for any run:

- ``chose_teacher``: the share of all decisions that executed a teacher action;
- at the verified decisions (the K samples disagreed):
  ``candidate_recall``, how often a teacher action was among the candidates (what a
  perfect chooser could reach at those steps), ``chose_teacher`` and
  ``top_voted_teacher`` (what ``vote`` would have executed at the same states);
- ``tfv_accuracy`` / ``mev_accuracy``: the share of sampled judgements that were right
  against the teacher (TFV: True for a teacher candidate, False otherwise; MEV: the
  entity recovered for a teacher candidate, not recovered otherwise). An unparsable
  TFV answer (``?``) counts as wrong. Expected-value patterns (``p=...``) are not
  judgements and are not counted. Most candidates at a verified step are not the
  teacher's, so a verifier that always says False scores high plain accuracy; the
  ``_on_teacher`` / ``_on_others`` rates and their mean, the ``balanced`` accuracy,
  are what compare with q, since a controlled verifier is right with probability q on
  both kinds of candidate. ``balanced_accuracy`` pools TFV's and MEV's judgements.

This puts the model's verifiers on the same axis as the controlled ones (agent.oracle),
whose measured accuracy is q up to sampling noise.
"""

from __future__ import annotations

from collections import Counter
from typing import Iterable, Optional

from dvvln.agent.selectors import most_voted


def _judgement_marks(pattern: str) -> str:
    """The T/F/? marks of a trace pattern (``TTF?`` or ``TF|FT``); none for ``p=`` ones."""
    if not pattern or "p=" in pattern:
        return ""
    return pattern.replace("|", "")


def teacher_summary(records: Iterable[dict]) -> dict:
    counts = Counter()
    for record in records:
        for step in record.get("steps", []):
            teacher = step.get("teacher")
            if teacher is None:
                continue  # written before traces carried the teacher
            teacher = set(teacher)
            counts["decisions"] += 1
            counts["chose_teacher"] += step["choice"] in teacher
            candidates = step.get("candidates") or []
            if not (step.get("verified") and candidates):
                continue
            counts["verified"] += 1
            counts["verified_candidates"] += len(candidates)
            counts["recall"] += any(c["letter"] in teacher for c in candidates)
            counts["verified_chose_teacher"] += step["choice"] in teacher
            top = candidates[most_voted([c["votes"] for c in candidates])]["letter"]
            counts["top_voted_teacher"] += top in teacher
            for candidate in candidates:
                truth = candidate["letter"] in teacher
                side = "teacher" if truth else "other"
                for check in ("tfv", "mev"):
                    marks = _judgement_marks(candidate.get(check, ""))
                    right = sum((mark == "T") == truth and mark != "?" for mark in marks)
                    counts.update({f"{check}_judgements": len(marks), f"{check}_right": right,
                                   f"{check}_{side}_judgements": len(marks), f"{check}_{side}_right": right})

    def rate(part: str, whole: str) -> Optional[float]:
        return round(100.0 * counts[part] / counts[whole], 2) if counts[whole] else None

    def balanced(check: str) -> Optional[float]:
        sides = [rate(f"{check}_{side}_right", f"{check}_{side}_judgements") for side in ("teacher", "other")]
        return None if None in sides else round(sum(sides) / 2, 2)

    def pooled_balanced() -> Optional[float]:
        sides = []
        for side in ("teacher", "other"):
            whole = counts[f"tfv_{side}_judgements"] + counts[f"mev_{side}_judgements"]
            if not whole:
                return None
            sides.append(100.0 * (counts[f"tfv_{side}_right"] + counts[f"mev_{side}_right"]) / whole)
        return round(sum(sides) / 2, 2)

    return {
        "decisions": counts["decisions"],
        "chose_teacher": rate("chose_teacher", "decisions"),
        "verified": counts["verified"],
        "candidate_recall": rate("recall", "verified"),
        # candidates verified per verified decision: what per-sample costs over per-action
        "candidates_per_verified": round(counts["verified_candidates"] / counts["verified"], 3) if counts["verified"] else None,
        "verified_chose_teacher": rate("verified_chose_teacher", "verified"),
        "verified_top_voted_teacher": rate("top_voted_teacher", "verified"),
        "tfv_judgements": counts["tfv_judgements"],
        "tfv_accuracy": rate("tfv_right", "tfv_judgements"),
        "mev_judgements": counts["mev_judgements"],
        "mev_accuracy": rate("mev_right", "mev_judgements"),
        "tfv_accuracy_on_teacher": rate("tfv_teacher_right", "tfv_teacher_judgements"),
        "tfv_accuracy_on_others": rate("tfv_other_right", "tfv_other_judgements"),
        "tfv_balanced_accuracy": balanced("tfv"),
        "mev_accuracy_on_teacher": rate("mev_teacher_right", "mev_teacher_judgements"),
        "mev_accuracy_on_others": rate("mev_other_right", "mev_other_judgements"),
        "mev_balanced_accuracy": balanced("mev"),
        "balanced_accuracy": pooled_balanced(),
    }
