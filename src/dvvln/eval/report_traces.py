"""The report's trace viewer: every episode's outcome and steps as static HTML (the
options with whole captions where the data gives them, the expert's option marked, the
step where the agent left the reference path marked), shown one at a time by a small
inline script. Every text goes through ``html.escape``."""

from __future__ import annotations

import html
import math
from typing import Optional, Sequence

from dvvln.eval.report_episodes import RunData, departure, expert_letters, whole_options


def _esc(value) -> str:
    return html.escape(str(value), quote=True)


def _number(value, unit: str = "", digits: int = 2) -> str:
    return "-" if value is None or not math.isfinite(value) else f"{value:.{digits}f}{unit}"


def outcome_word(outcome: dict) -> str:
    if outcome.get("success") is None:
        return "unknown"
    return "success" if outcome["success"] else "failure"


def departure_text(left: Optional[dict], reference: bool) -> str:
    if left is None:
        return "stayed on the reference path" if reference else "always chose a teacher's option"
    expert = f" (the {left['by']}'s option: {left['expert']})" if left.get("expert") else ""
    verb = "left the reference path" if left["by"] == "reference path" else "left the teacher's options"
    return f"{verb} at step {left['step'] + 1}{expert}"


def _short(viewpoint: str) -> str:
    return f"<span title='{_esc(viewpoint)}'>{_esc(viewpoint[:8])}</span>"


def _flags(step: dict) -> str:
    if step.get("verified"):
        return " (verified)"
    if step.get("skipped"):
        return " (all samples agreed)"
    return " (fallback)" if step.get("fallback") else ""


def render_step(step: dict, k: int, scan: str, data: Optional[RunData], path: Optional[Sequence[str]],
                left: Optional[dict]) -> str:
    experts = expert_letters(step, path)
    choice = step.get("choice")
    left_here = left is not None and left["step"] == k
    marker = " <span class='badge left'>left the reference path here</span>" if left_here and left["by"] != "teacher" else (
        " <span class='badge left'>left the teacher's options here</span>" if left_here else "")
    where = ""
    if path is not None:
        where = (f" &mdash; on the reference path (position {list(path).index(step['viewpoint'])})"
                 if step["viewpoint"] in path else " &mdash; off the reference path")
    head = (f"<h4>Step {k + 1} at {_short(step['viewpoint'])}{where} &mdash; chose {_esc(choice)}{_esc(_flags(step))}, "
            f"expert: {_esc('/'.join(experts) or '-')}{marker}</h4>")
    items = []
    for text in whole_options(step, scan, data):
        letter = text.partition(". ")[0]
        classes = [name for name, on in (("chosen", letter == choice), ("expert", letter in experts)) if on]
        badges = "".join(f"<span class='badge {name}'>{name}</span> " for name in ("expert", "chosen") if name in classes)
        items.append(f"<li class='{' '.join(classes)}'>{badges}{_esc(text)}</li>")
    body = [f"<div class='step{' left' if left_here else ''}'>", head, f"<ul>{''.join(items)}</ul>"]
    candidates = step.get("candidates") or []
    if candidates:
        rows = "".join(
            f"<tr class='{'chosen' if c['letter'] == choice else ''}'><td>{_esc(c['letter'])}"
            f"{' (expert)' if c['letter'] in experts else ''}</td><td>{_esc(c['votes'])}</td><td><code>{_esc(c['tfv'])}</code></td>"
            f"<td><code>{_esc(c['mev'])}</code></td><td>{_esc(c['score'])}</td><td>{_esc(c['cot'])}</td></tr>"
            for c in candidates)
        body.append('<table class="candidates"><tr><th>cand.</th><th>votes</th><th>TFV</th><th>MEV</th><th>S</th>'
                    f"<th>chain of thought</th></tr>{rows}</table>")
    samples = step.get("samples") or []
    if samples:
        body.append(f"<details><summary>raw samples ({len(samples)})</summary><pre>{_esc(chr(10).join(samples))}</pre></details>")
    body.append("</div>")
    return "".join(body)


def episode_view(record: dict, outcome: dict, data: Optional[RunData]) -> dict:
    """What the viewer shows of one episode, before it is rendered."""
    episode = data.episodes.get(record["episode_id"]) if data is not None else None
    path = episode.reference_path if episode is not None else None
    return {"record": record, "outcome": outcome, "path": path,
            "left": departure(record.get("steps") or [], path)}


def render_episode(view: dict, run_index: int, episode_index: int, data: Optional[RunData]) -> str:
    record, outcome, path, left = view["record"], view["outcome"], view["path"], view["left"]
    word = outcome_word(outcome)
    judged = " (judged by the teacher at the stop)" if outcome.get("source") == "teacher" else ""
    facts = [f"<b class='outcome {word}'>{word}</b>{_esc(judged)}"]
    if "NE" in outcome:
        facts.append(f"NE {_number(outcome['NE'], ' m')}, SPL {_number(outcome['SPL'])}, nDTW {_number(outcome['nDTW'])}, "
                     f"TL {_number(outcome['TL'], ' m')}")
    facts.append(f"ended by {_esc(record.get('ended_by'))}")
    facts.append(f"{_esc(record.get('decisions', len(record.get('steps') or [])))} decisions")
    facts.append(_esc(departure_text(left, path is not None)))
    trajectory = [point[0] for point in record.get("trajectory") or []]
    parts = [f"<section class='trace' data-run='{run_index}' data-episode='{episode_index}'"
             f"{'' if episode_index == 0 and run_index == 0 else ' hidden'}>",
             f"<h3>Episode {_esc(record['episode_id'])}</h3>",
             f"<p class='facts'>{'; '.join(facts)}.</p>",
             f"<p><b>Instruction:</b> {_esc(record.get('instruction', ''))}</p>",
             f"<p><b>Path taken:</b> {' &rarr; '.join(_short(v) for v in trajectory)}</p>"]
    if path is not None:
        parts.append(f"<p><b>Reference path:</b> {' &rarr; '.join(_short(v) for v in path)}</p>")
    scan = record.get("scan", "")
    parts += [render_step(step, k, scan, data, path, left) for k, step in enumerate(record.get("steps") or [])]
    parts.append("</section>")
    return "".join(parts)


def outcome_table(views: Sequence[dict], run_index: int) -> str:
    rows = []
    for i, view in enumerate(views):
        record, outcome = view["record"], view["outcome"]
        left = view["left"]
        rows.append(f"<tr data-episode='{i}'><td><a href='#trace-viewer' class='pick'>{_esc(record['episode_id'])}</a></td>"
                    f"<td class='outcome {outcome_word(outcome)}'>{outcome_word(outcome)}</td>"
                    f"<td>{_number(outcome.get('NE'))}</td><td>{_esc(record.get('ended_by'))}</td>"
                    f"<td>{_esc(record.get('decisions', len(record.get('steps') or [])))}</td>"
                    f"<td>{'-' if left is None else left['step'] + 1}</td></tr>")
    return (f"<table class='outcomes' data-run='{run_index}'{'' if run_index == 0 else ' hidden'}>"
            "<tr><th>episode</th><th>outcome</th><th>NE (m)</th><th>ended by</th><th>decisions</th>"
            f"<th>left the path at step</th></tr>{''.join(rows)}</table>")


VIEWER_JS = """
(function(){
const runSel=document.getElementById('run'), epSel=document.getElementById('episode');
const traces=[...document.querySelectorAll('section.trace')], tables=[...document.querySelectorAll('table.outcomes')];
function fill(){ epSel.innerHTML=''; traces.filter(t=>t.dataset.run===runSel.value).forEach(t=>{
  const o=document.createElement('option'); o.value=t.dataset.episode; o.textContent=t.dataset.label; epSel.appendChild(o);});
  tables.forEach(t=>{t.hidden=t.dataset.run!==runSel.value;}); show(); }
function show(){ traces.forEach(t=>{t.hidden=!(t.dataset.run===runSel.value&&t.dataset.episode===epSel.value);}); }
runSel.onchange=fill; epSel.onchange=show;
tables.forEach(t=>t.querySelectorAll('a.pick').forEach(a=>{a.onclick=()=>{epSel.value=a.closest('tr').dataset.episode; show();};}));
fill();
})();
"""


def viewer(names: Sequence[str], views: dict[str, list[dict]], data: dict[str, Optional[RunData]]) -> str:
    """The viewer's HTML: run and episode selectors, each run's outcome table, every
    episode's trace (the first shown), and its script."""
    selector = "".join(f"<option value='{i}'>{_esc(name)}</option>" for i, name in enumerate(names))
    tables, traces = [], []
    for i, name in enumerate(names):
        tables.append(outcome_table(views[name], i))
        for j, view in enumerate(views[name]):
            label = f"{view['record']['episode_id']} ({outcome_word(view['outcome'])}, ended by {view['record'].get('ended_by')})"
            section = render_episode(view, i, j, data[name])
            traces.append(section.replace("<section class='trace'", f"<section class='trace' data-label='{_esc(label)}'", 1))
    return (f"<p>Run <select id='run'>{selector}</select> Episode <select id='episode'></select></p>"
            f"<div id='traces'>{''.join(traces)}</div>"
            f"<details open><summary>Episodes of the selected run</summary>{''.join(tables)}</details>"
            f"<script>{VIEWER_JS}</script>")
