"""`dvvln study verifiers`: how verifier quality turns into navigation success.

On one split and one navigator (model and adapter), on the same episodes and seed:

- ``greedy`` and ``vote`` (no verifier);
- for every quality q, ``tfv``, ``mev`` and ``dual`` with controlled verifiers
  (agent.oracle: each judgement right with probability q against the teacher action);
- the model's own verified selectors (default ``dual``), whose verifier accuracy is
  measured in the same terms (eval.ceiling), so the model's point sits on the curve;
- optionally the candidate temperature (``vote``, and ``dual`` at the qualities of
  ``temperature_qualities``) and the per-sample candidate rule (the model's ``dual`` and
  ``dual`` at q = 0.8).

Every row reports the candidate ceiling: ``candidate_recall``, how often a teacher
action was among the candidates where they disagreed, and ``SR``, that of a perfect
chooser over the same navigator (controlled ``dual`` at q = 1, same temperature).

Candidate sampling is the only model cost of a controlled row. All rows share one
request memo (llm.memo, ``OUT/requests.jsonl``): a state that several rows reach is
sampled once. Each row is an ordinary resumable run in its own folder.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Optional, Sequence

from dvvln.env.submission import atomic_write_json, atomic_write_text
from dvvln.eval.experiments import episode_success, paired_interval, run_one
from dvvln.eval.setup import EvalData, EvalSettings
from dvvln.llm.base import LLMBackend
from dvvln.llm.memo import MemoBackend

DEFAULT_QUALITIES = (0.5, 0.6, 0.7, 0.8, 0.9, 1.0)
STUDY_SELECTORS = ("tfv", "mev", "dual")
TEMPERATURE_QUALITIES = (1.0, 0.8)
PER_SAMPLE_QUALITY = 0.8
MEMO_FILE = "requests.jsonl"
TARGET_MARGIN = 5.0
"""SR points by which dual should beat vote: the study names the first q that reaches it."""


@dataclass
class StudyRun:
    folder: str
    selector: str
    quality: Optional[float]
    verifier: Optional[str]  # "oracle", "model", or None (greedy, vote)
    settings: EvalSettings


def _q(value: float) -> str:
    return f"{value:g}"


def plan_study(settings: EvalSettings, qualities: Sequence[float] = DEFAULT_QUALITIES,
               selectors: Sequence[str] = STUDY_SELECTORS, model_selectors: Sequence[str] = ("dual",),
               temperatures: Sequence[float] = (), temperature_qualities: Sequence[float] = TEMPERATURE_QUALITIES,
               per_sample: bool = False) -> list[StudyRun]:
    """The study's runs in the order they run: the cheap rows first, the model's last."""
    def derive(selector: str, quality: Optional[float] = None, temperature: Optional[float] = None,
               candidates: str = "per-action") -> EvalSettings:
        run = copy.deepcopy(settings)
        run.selector = selector
        spec = "model" if quality is None else f"oracle:{_q(quality)}"
        run.tfv, run.mev = spec, spec
        run.candidates = candidates
        if temperature is not None:
            run.temperature = temperature
        run.__post_init__()
        return run

    runs = [StudyRun("greedy", "greedy", None, None, derive("greedy")),
            StudyRun("vote", "vote", None, None, derive("vote"))]
    levels = sorted(set(qualities) | {1.0}, reverse=True)  # q = 1 is every row's ceiling
    # dual's curve and the model's point first (the study's answers), then tfv's and mev's
    order = ["dual"] + [s for s in selectors if s != "dual"]
    for selector in order:
        for quality in levels:
            if (quality in qualities and selector in selectors) or (selector == "dual" and quality == 1.0):
                runs.append(StudyRun(f"{selector}-oracle{_q(quality)}", selector, quality, "oracle",
                                     derive(selector, quality)))
        if selector == "dual":
            for name in model_selectors:
                runs.append(StudyRun(f"{name}-model", name, None, "model", derive(name)))
    for temperature in temperatures:
        if temperature == settings.temperature:
            continue
        prefix = f"T{_q(temperature)}/"
        runs.append(StudyRun(prefix + "vote", "vote", None, None, derive("vote", temperature=temperature)))
        for quality in sorted(set(temperature_qualities) | {1.0}, reverse=True):
            runs.append(StudyRun(f"{prefix}dual-oracle{_q(quality)}", "dual", quality, "oracle",
                                 derive("dual", quality, temperature)))
    if per_sample:
        runs.append(StudyRun("per-sample/dual-oracle" + _q(PER_SAMPLE_QUALITY), "dual", PER_SAMPLE_QUALITY, "oracle",
                             derive("dual", PER_SAMPLE_QUALITY, candidates="per-sample")))
        runs.append(StudyRun("per-sample/dual-model", "dual", None, "model", derive("dual", candidates="per-sample")))
    return runs


def study_verifiers(backend: LLMBackend, data: EvalData, settings: EvalSettings, out_dir: Path,
                    memo: bool = True, progress: Optional[Callable[[StudyRun, dict], None]] = None,
                    **plan) -> dict:
    out_dir = Path(out_dir)
    runs = plan_study(settings, **plan)
    llm = MemoBackend(backend, out_dir / MEMO_FILE) if memo else backend
    metrics: dict[str, dict] = {}
    result: dict = {}
    for number, run in enumerate(runs, start=1):
        metrics[run.folder] = run_one(llm, data, run.settings, out_dir / run.folder)
        if progress:
            progress(run, metrics[run.folder])
        # the table so far after every row: an interrupted study still shows what it measured
        result = write_study(runs[:number], metrics, data, settings, out_dir, llm, complete=number == len(runs))
    return result


def write_study(runs: Sequence[StudyRun], metrics: dict[str, dict], data: EvalData, settings: EvalSettings,
                out_dir: Path, llm, complete: bool = True) -> dict:
    from dvvln.eval.study_plot import plot_study

    rows = study_rows(runs, metrics, data, out_dir)
    result = {"settings": settings.as_dict(), "complete": complete, "rows": rows, "answers": answers(rows),
              "memo": llm.counts() if isinstance(llm, MemoBackend) else None}
    atomic_write_json(out_dir / "study.json", result)
    atomic_write_text(out_dir / "study.md", study_markdown(result))
    plot_study(result, out_dir / "study.png")
    return result


def study_rows(runs: Sequence[StudyRun], metrics: dict[str, dict], data: EvalData, out_dir: Path) -> list[dict]:
    success = {run.folder: episode_success(out_dir / run.folder, data) for run in runs}
    by_key = {(r.selector, r.quality, r.settings.temperature, r.settings.candidates): r.folder for r in runs}
    vote_at = {r.settings.temperature: r.folder for r in runs if r.selector == "vote"}
    rows = []
    for run in runs:
        m = metrics[run.folder]
        teacher = m.get("teacher") or {}
        ceiling_folder = by_key.get(("dual", 1.0, run.settings.temperature, "per-action"))
        row = {
            "name": run.folder, "selector": run.selector, "quality": run.quality, "verifier": run.verifier,
            "temperature": run.settings.temperature if run.selector != "greedy" else 0.0,
            "candidates": run.settings.candidates, "episodes": m["episodes"],
            "SR": m["SR"], "SR_CI": m.get("CI", {}).get("SR"), "SPL": m["SPL"], "SPL_CI": m.get("CI", {}).get("SPL"),
            "ceiling": {"SR": metrics[ceiling_folder]["SR"] if ceiling_folder and run.selector != "greedy" else None,
                        "candidate_recall": teacher.get("candidate_recall")},
            "teacher": teacher,
            "decision_flags": m.get("decision_flags"),
            "cost_per_decision": m.get("cost_per_decision"),
            "paired": {},
        }
        for base_name, base in (("greedy", "greedy"), ("vote", vote_at.get(run.settings.temperature))):
            if base and base != run.folder and run.selector != "greedy":
                interval = paired_interval(success[run.folder], success[base])
                if interval is not None:
                    row["paired"][f"SR_minus_{base_name}"] = interval
        rows.append(row)
    return rows


def answers(rows: Sequence[dict], margin: float = TARGET_MARGIN) -> dict:
    """The study's three answers, from its base-temperature, per-action rows."""
    base = [r for r in rows if r["candidates"] == "per-action" and r["temperature"] == _base_temperature(rows)]
    dual = sorted((r for r in base if r["selector"] == "dual" and r["verifier"] == "oracle"), key=lambda r: r["quality"])
    first = next((r for r in dual if (r["paired"].get("SR_minus_vote") or [float("-inf")])[0] >= margin), None)
    ceiling = next((r for r in dual if r["quality"] == 1.0), None)
    model = next((r for r in base if r["verifier"] == "model" and r["selector"] == "dual"), None)
    return {
        "dual_beats_vote_by_margin": None if first is None else {
            "margin": margin, "quality": first["quality"], "SR_minus_vote": first["paired"]["SR_minus_vote"]},
        "ceiling": None if ceiling is None else {
            "SR": ceiling["SR"], "SR_CI": ceiling["SR_CI"], "candidate_recall": ceiling["ceiling"]["candidate_recall"]},
        "model": None if model is None else {
            "SR": model["SR"], "tfv_accuracy": model["teacher"].get("tfv_accuracy"),
            "mev_accuracy": model["teacher"].get("mev_accuracy"),
            "tfv_balanced_accuracy": model["teacher"].get("tfv_balanced_accuracy"),
            "mev_balanced_accuracy": model["teacher"].get("mev_balanced_accuracy"),
            "balanced_accuracy": model["teacher"].get("balanced_accuracy"),
            "SR_minus_vote": model["paired"].get("SR_minus_vote")},
    }


def _base_temperature(rows: Sequence[dict]) -> Optional[float]:
    vote = next((r for r in rows if r["name"] == "vote"), None)
    return vote["temperature"] if vote else None


def _ci(value, ci) -> str:
    return f"{value:.1f}" if not ci else f"{value:.1f} [{ci[0]:.1f}, {ci[1]:.1f}]"


def _pct(value) -> str:
    return "-" if value is None else f"{value:.1f}"


def study_markdown(result: dict) -> str:
    rows = result["rows"]
    lines = ["Controlled verifiers (oracle) answer right with probability q against the teacher action; "
             "model rows use the LLM's own verifiers. Verifier accuracy is balanced (the mean of the rates on teacher "
             "and on other candidates), comparable with q. SR and SPL with 95% bootstrap intervals; SR - vote is paired "
             "over the same episodes against vote at the same temperature.", "",
             "| row | verifier | q | T | candidates | episodes | SR | SPL | SR - vote | verified | candidate recall "
             "| chose teacher (verified) | vote's pick teacher | TFV bal. acc | MEV bal. acc | ceiling SR | cand./verified |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        t = r["teacher"]
        vote = r["paired"].get("SR_minus_vote")
        lines.append(
            f"| {r['name']} | {r['verifier'] or '-'} | {'-' if r['quality'] is None else _q(r['quality'])} | "
            f"{_q(r['temperature'])} | {r['candidates']} | {r['episodes']} | {_ci(r['SR'], r['SR_CI'])} | "
            f"{r['SPL']:.1f} | {'-' if not vote else f'{vote[0]:+.1f} [{vote[1]:+.1f}, {vote[2]:+.1f}]'} | "
            f"{t.get('verified', 0)} | {_pct(t.get('candidate_recall'))} | {_pct(t.get('verified_chose_teacher'))} | "
            f"{_pct(t.get('verified_top_voted_teacher'))} | {_pct(t.get('tfv_balanced_accuracy'))} | "
            f"{_pct(t.get('mev_balanced_accuracy'))} | "
            f"{_pct(r['ceiling']['SR'])} | {'-' if t.get('candidates_per_verified') is None else t['candidates_per_verified']} |")
    a = result["answers"]
    lines.append("")
    first = a.get("dual_beats_vote_by_margin")
    if first:
        d = first["SR_minus_vote"]
        lines.append(f"- Dual beats vote by {first['margin']:g} SR points first at q = {_q(first['quality'])}: "
                     f"{d[0]:+.1f} [{d[1]:+.1f}, {d[2]:+.1f}].")
    else:
        lines.append(f"- At no measured q does dual beat vote by {TARGET_MARGIN:g} SR points.")
    if a.get("ceiling"):
        c = a["ceiling"]
        lines.append(f"- Ceiling: a perfect chooser (q = 1) reaches SR {_ci(c['SR'], c['SR_CI'])}; a teacher action was "
                     f"among the candidates at {_pct(c['candidate_recall'])}% of the verified decisions.")
    if a.get("model"):
        m = a["model"]
        lines.append(f"- The model's verifiers: balanced accuracy TFV {_pct(m['tfv_balanced_accuracy'])}%, MEV "
                     f"{_pct(m['mev_balanced_accuracy'])}%, pooled {_pct(m['balanced_accuracy'])}% (plain: TFV "
                     f"{_pct(m['tfv_accuracy'])}%, MEV {_pct(m['mev_accuracy'])}%); its dual reaches SR {m['SR']:.1f}.")
    if not result.get("complete", True):
        lines.append("- The study is still running (or was interrupted): rerun the same command to finish it.")
    if result.get("memo"):
        lines.append(f"- Request memo this process: {result['memo']['memo_hits']} hits, "
                     f"{result['memo']['memo_misses']} misses.")
    return "\n".join(lines) + "\n"
