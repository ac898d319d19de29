"""A static HTML report of one run folder or of every run below one (an ablation, a
sweep, a study): metrics with intervals in the paper's mode order, plots of SR, SPL,
nDTW and cost per decision with intervals, SR by path and instruction length, and a
trace viewer of every episode (outcome, the expert's option at each step, where the
agent left the reference path, whole captions). The page is self-contained (inline CSS
and script, plots as PNG data URIs) and the same for the same run folder.

The numbers and plots are in :mod:`dvvln.eval.report_plots`, the per-episode analysis
in :mod:`dvvln.eval.report_episodes`, the viewer in :mod:`dvvln.eval.report_traces`."""

from __future__ import annotations

import base64
import html
import json
from pathlib import Path
from typing import Optional, Sequence

from dvvln.env.submission import atomic_write_text
from dvvln.eval.experiments import EXTRA_MODES, PAPER_ABLATION
from dvvln.eval.report_episodes import (
    load_run_data, path_length, scored_outcomes, sr_by_bucket, teacher_outcome,
)
from dvvln.eval.report_plots import (
    COST_FIELDS, PLOTTED, bucket_plot, cost_intervals, interval_bars, metric_interval,
)
from dvvln.eval.report_traces import episode_view, viewer
from dvvln.eval.results_file import METRICS, RESULTS, SUBMISSION, read_results

KEYS = ("SR", "SPL", "NE", "OSR", "nDTW", "SDTW", "CLS", "TL")
#: the paper's ablation rows, then the added selectors; any other mode comes after them
MODE_ORDER = PAPER_ABLATION + EXTRA_MODES
STYLE = """body{font-family:system-ui,sans-serif;margin:2em;max-width:1250px;color:#222}
table{border-collapse:collapse;margin:1em 0;font-size:13px}td,th{border:1px solid #ccc;padding:4px 8px;text-align:right}
th{background:#f3f3f3}.plots{display:flex;flex-wrap:wrap;gap:1em}figure{margin:0}figcaption{font-size:12px;color:#555}
.step{border-left:3px solid #4C78A8;padding-left:1em;margin:1em 0}.step.left{border-left-color:#d62728}
.step td,.step th{text-align:left}li.chosen{background:#e3f2e1;font-weight:600}li.expert{outline:1px dashed #2a7}
tr.chosen{background:#e3f2e1}.badge{font-size:11px;padding:0 4px;border-radius:3px;color:#fff;background:#777}
.badge.expert{background:#2a7}.badge.chosen{background:#4C78A8}.badge.left{background:#d62728}
.outcome.success{color:#187a2f}.outcome.failure{color:#b3261e}.outcome.unknown{color:#777}
code{font-size:12px}li{font-size:13px;margin:2px 0}small{color:#555}"""


def discover_runs(folder: Path) -> dict[str, Path]:
    """A run folder itself, or every run folder below it (ablation / sweep layouts)."""
    folder = Path(folder)
    if (folder / METRICS).is_file():
        return {folder.name: folder}
    runs = {}
    for child in sorted(folder.iterdir()):
        if child.is_dir() and (child / METRICS).is_file():
            runs[child.name] = child
        elif child.is_dir():  # a study's sub-layouts (T0.5/vote, per-sample/dual-model)
            for grandchild in sorted(child.iterdir()):
                if grandchild.is_dir() and (grandchild / METRICS).is_file():
                    runs[f"{child.name}/{grandchild.name}"] = grandchild
    if not runs:
        raise FileNotFoundError(f"no run (a folder with {METRICS}) in {folder}")
    return runs


def mode_rank(name: str) -> int:
    """The position of a run's mode in MODE_ORDER: the mode is the name's last part
    (``T0.5/vote``: vote), matched whole or as a prefix before ``-`` (``dual-oracle0.8``:
    dual; the longest match wins, so ``dual-ev`` stays dual-ev); others rank last."""
    mode = name.rsplit("/", 1)[-1]
    matches = [i for i, known in enumerate(MODE_ORDER) if mode == known or mode.startswith(known + "-")]
    return max(matches, key=lambda i: len(MODE_ORDER[i])) if matches else len(MODE_ORDER)


def paper_order(names: Sequence[str]) -> list[str]:
    """Runs grouped as found (the top-level runs first, then each sub-layout such as
    ``T0.5/`` in its first-seen order), each group in MODE_ORDER, ties kept as found."""
    groups: list[str] = []
    for name in names:
        group = name.rsplit("/", 1)[0] if "/" in name else ""
        if group not in groups:
            groups.append(group)
    groups.sort(key=lambda g: g != "")  # stable: only moves the top level first
    position = {name: i for i, name in enumerate(names)}
    return sorted(names, key=lambda n: (groups.index(n.rsplit("/", 1)[0] if "/" in n else ""), mode_rank(n), position[n]))


def _interval_text(interval: Optional[list[float]], scale: float = 1.0, digits: int = 2) -> str:
    if not interval:
        return "-"
    value, low, high = (x * scale for x in interval)
    return f"{value:.{digits}f} <small>[{low:.{digits}f}, {high:.{digits}f}]</small>"


def _metrics_table(metrics: dict[str, dict], costs: dict[str, dict]) -> str:
    head = "".join(f"<th>{k}</th>" for k in KEYS) + "".join(
        f"<th>{label}<br><small>per decision</small></th>" for _, label, _ in COST_FIELDS[:4])
    rows = []
    for name, m in metrics.items():
        cells = []
        for key in KEYS:
            if not isinstance(m.get(key), (int, float)):  # absent, or undefined (null)
                cells.append("<td>-</td>")
                continue
            ci = (m.get("CI") or {}).get(key)
            ci = ci if ci and all(isinstance(x, (int, float)) for x in ci) else None
            cells.append(f"<td>{m[key]:.2f}" + (f"<br><small>[{ci[0]:.1f}, {ci[1]:.1f}]</small>" if ci else "") + "</td>")
        cost, recorded = costs.get(name) or {}, m.get("cost_per_decision") or {}
        for key, _, scale in COST_FIELDS[:4]:
            interval = cost.get(key) or ([recorded[key]] * 3 if key in recorded else None)
            cells.append(f"<td>{_interval_text(interval, scale, 1 if scale > 1 else 2)}</td>")
        flags = m.get("decision_flags", {})
        counts = " / ".join(str(flags.get(key, 0)) for key in ("verified", "skipped_verification", "fallback"))
        rows.append(f"<tr><th>{html.escape(name)}</th><td>{html.escape(str(m.get('episodes', '-')))}</td>{''.join(cells)}"
                    f"<td>{html.escape(str(m.get('decisions', '-')))}</td><td>{html.escape(counts)}</td></tr>")
    return (f"<table id='metrics'><tr><th>run</th><th>episodes</th>{head}<th>decisions</th>"
            f"<th>verified / agreed / fallback</th></tr>{''.join(rows)}</table>")


#: the run totals shown beside the per-decision costs: (key in metrics.json's cost_total, label)
TOTAL_FIELDS = (("prompt_tokens", "prompt tokens"), ("generated_tokens", "completion tokens"),
                ("requests", "requests"), ("cache_hits", "cache hits"))


def _cost_table(metrics: dict[str, dict]) -> str:
    """Tokens and requests per episode and for the run (metrics.json's cost_total and
    cost_per_episode), and USD where the run had prices; empty for runs without them."""
    rows = []
    for name, m in metrics.items():
        total, per = m.get("cost_total"), m.get("cost_per_episode") or {}
        if not total:
            continue
        usd = m.get("cost_usd") or {}
        cells = "".join(f"<td>{per.get(key, 0):.1f} / {total.get(key, 0):.0f}</td>" for key, _ in TOTAL_FIELDS)
        price = f"${usd['per_episode']:.4f} / ${usd['total']:.4f}" if usd else "-"
        rows.append(f"<tr><th>{html.escape(name)}</th><td>{total.get('episodes', '-')}</td>{cells}<td>{price}</td></tr>")
    if not rows:
        return ""
    head = "".join(f"<th>{label}<br><small>per episode / run</small></th>" for _, label in TOTAL_FIELDS)
    return (f"<table id='cost'><tr><th>run</th><th>episodes</th>{head}<th>USD<br><small>per episode / run</small>"
            f"</th></tr>{''.join(rows)}</table>")


def _on_path_table(metrics: dict[str, dict]) -> str:
    """The run's own decisions wherever it stood on the reference path: does verification
    pick the expert's action more often than the vote it overrides?"""
    def pct(value) -> str:
        return "-" if value is None else f"{value:.1f}%"

    def by_position(buckets: dict) -> str:
        return ", ".join(f"{key}: {pct(b['chose_expert'])} of {b['decisions']}" for key, b in buckets.items()) or "-"

    rows = []
    for name, m in metrics.items():
        o = m.get("on_reference_path")
        if not o or not o.get("decisions"):
            continue
        forward = o.get("forward_rule") or {}
        rows.append(f"<tr><th>{html.escape(name)}</th><td>{o['decisions']}</td><td>{pct(o['chose_expert'])}</td>"
                    f"<td>{o['verified']}</td><td>{pct(o['verified_chose_expert'])}</td>"
                    f"<td>{pct(o['verified_top_voted_expert'])}</td><td>{o['verified_overrode_vote']}</td>"
                    f"<td>{pct(forward.get('agent_chose_expert'))} vs {pct(forward.get('forward_chose_expert'))}</td>"
                    f"<td>{html.escape(by_position(o.get('by_path_position') or {}))}</td></tr>")
    if not rows:
        return ""
    return ("<h2>Decisions on the reference path</h2><table><tr><th>run</th><th>decisions</th><th>expert's action</th>"
            "<th>verified</th><th>verified: chosen is expert's</th><th>verified: most-voted is expert's</th>"
            "<th>overrode the vote</th><th>expert's move: agent vs forward rule</th>"
            f"<th>expert's action by position on the path</th></tr>{''.join(rows)}</table>")


def _figure(data: Optional[str], caption: str) -> str:
    if data is None:
        return ""
    return (f"<figure><img alt='{html.escape(caption, quote=True)}' src='data:image/png;base64,{data}'>"
            f"<figcaption>{html.escape(caption)}</figcaption></figure>")


def _bucket_section(title: str, unit: str, lengths: dict[str, float], outcomes: dict[str, dict]) -> str:
    labels, table, counts = sr_by_bucket(lengths, outcomes, unit)
    if not any(any(c) for c in counts.values()):
        return ""
    head = "".join(f"<th>{html.escape(label)}</th>" for label in labels)
    rows = "".join(
        f"<tr><th>{html.escape(name)}</th>" + "".join(
            f"<td>{_interval_text(cell, 1.0, 1)}<br><small>n={n}</small></td>" for cell, n in zip(table[name], counts[name]))
        + "</tr>" for name in table)
    plot = _figure(bucket_plot(list(table), labels, table, f"SR by {title}"), f"SR by {title} (95% bootstrap CI)")
    return (f"<h3>SR by {html.escape(title)}</h3><table class='buckets'><tr><th>run</th>{head}</tr>{rows}</table>"
            f"<div class='plots'>{plot}</div>")


def _run_records(path: Path) -> list[dict]:
    """The run's own episodes from results.jsonl (those its submission lists, when it has
    one: the file may hold more from an earlier, larger --limit)."""
    records = list(read_results(path / RESULTS).values())
    submission = path / SUBMISSION
    if submission.is_file():
        try:
            wanted = {entry["instr_id"] for entry in json.loads(submission.read_text())}
            records = [r for r in records if r["episode_id"] in wanted]
        except (ValueError, KeyError, TypeError):
            pass
    return records


def _header(folder: Path, title: str, first: dict) -> str:
    config = first.get("config", {})
    return (f"<h1>{html.escape(title)}</h1>"
            f"<p>Source: <code>{html.escape(str(folder))}</code>. Backend: <code>{html.escape(str(first.get('backend')))}</code>. "
            f"Dataset {html.escape(str(config.get('dataset')))} / {html.escape(str(config.get('split')))}; "
            f"K={config.get('K')} P={config.get('P')} R={config.get('R')} seed={config.get('seed')}"
            + ("; options back to visited viewpoints left out (<code>--avoid-revisits</code>), not the paper's agent"
               if config.get("avoid_revisits") else "")
            + (f"; MEV salience <code>{html.escape(str(config['mev_salience']))}</code>"
               if config.get("mev_salience", "window") != "window" else "")
            + ("; the first candidate is the temperature-0 decode" if config.get("greedy_candidate") else "") + ".</p>")


def build_report(folder: Path, out: Optional[Path] = None, max_episodes: int = 200, title: str = "DV-VLN report") -> Path:
    folder = Path(folder)
    found = discover_runs(folder)
    order = paper_order(list(found))
    metrics = {name: json.loads((found[name] / METRICS).read_text()) for name in order}
    # a run decided by controlled verifiers says so wherever it is named
    labels = {name: name if metrics[name].get("verifiers", "model") == "model" else f"{name} [{metrics[name]['verifiers']}]"
              for name in order}
    runs = {labels[name]: found[name] for name in order}
    metrics = {labels[name]: metrics[name] for name in order}
    names = list(runs)
    cache: dict = {}
    records, data, notes, outcomes, costs = {}, {}, {}, {}, {}
    for name, path in runs.items():
        records[name] = _run_records(path)
        data[name], notes[name] = load_run_data(path, metrics[name], cache)
        scored = scored_outcomes(records[name], data[name]) if data[name] is not None else {}
        outcomes[name] = {r["episode_id"]: scored.get(r["episode_id"]) or teacher_outcome(r) for r in records[name]}
        costs[name] = cost_intervals(records[name])

    plots = [_figure(interval_bars(names, [metric_interval(metrics[n], key) for n in names], f"{key} (%)"),
                     f"{key} (%) with its 95% bootstrap CI (metrics.json)") for key in PLOTTED]
    for key, label, scale in COST_FIELDS[:2]:
        scaled = [[x * scale for x in costs[n][key]] if key in costs[n] else None for n in names]
        plots.append(_figure(interval_bars(names, scaled, f"{label} per decision"),
                             f"{label} per decision, 95% bootstrap CI over episodes (seed 0)"))
    for plot in sorted(folder.glob("sweep_*.png")) + sorted(folder.glob("study.png")):
        plots.append(_figure(base64.b64encode(plot.read_bytes()).decode(), plot.name))

    words = {r["episode_id"]: float(len(r.get("instruction", "").split())) for rs in records.values() for r in rs}
    lengths: dict[str, float] = {}
    for name in names:
        if data[name] is not None:
            for r in records[name]:
                episode = data[name].episodes.get(r["episode_id"])
                length = path_length(episode, data[name].graphs) if episode is not None else None
                if length is not None:
                    lengths.setdefault(r["episode_id"], length)
    buckets = _bucket_section("reference path length", "m", lengths, outcomes) if lengths else ""
    buckets += _bucket_section("instruction length", "words", words, outcomes)

    views = {name: [episode_view(r, outcomes[name][r["episode_id"]], data[name]) for r in records[name][:max_episodes]]
             for name in names}
    trace_html = viewer(names, views, data)  # renders the whole captions: count them after
    sources = sorted(set(notes.values()))
    whole = sum(d.counts["whole_captions"] for d in {id(d): d for d in data.values() if d is not None}.values())
    caption_words = {(m.get("config") or {}).get("caption_words") for m in metrics.values()} - {None}
    caption_note = (f"{whole} option captions are shown whole, read from the run's data."
                    if whole else "Captions are shown as the run recorded them"
                    + (f" (shortened to {', '.join(str(c) for c in sorted(caption_words))} words in the prompts)"
                       if caption_words else "") + ".")
    success_note = ("Outcomes are scored against the reference path where the data is read; otherwise an episode that "
                    "stopped is judged by the teacher's letters at its stop and one that did not is unknown.")
    body = [
        _header(folder, title, metrics[names[0]]),
        "<h2>Metrics (95% bootstrap intervals)</h2>",
        "<p><small>Cost per decision: mean over the run's episodes' recorded costs, 95% bootstrap interval over "
        "episodes (seed 0).</small></p>",
        _metrics_table(metrics, costs), _cost_table(metrics), _on_path_table(metrics),
        "<h2>Plots</h2>", f"<div class='plots'>{''.join(plots)}</div>",
        "<h2>SR by length</h2>", f"<p><small>{html.escape(success_note)} Buckets split every run's judged episodes "
        "into groups of similar size; intervals are 95% bootstraps over the bucket's episodes (seed 0).</small></p>",
        buckets,
        "<h2 id='trace-viewer'>Trace viewer</h2>",
        "<p><small>" + html.escape(" ".join(f"{s}." for s in sources)) + f" {html.escape(caption_note)} "
        "The expert's option is the teacher's (the trace's letters, the shortest way to the goal).</small></p>",
        trace_html,
    ]
    page = (f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
            f"<style>{STYLE}</style></head><body>{''.join(body)}</body></html>")
    out = Path(out) if out is not None else folder / "report.html"
    atomic_write_text(out, page)
    return out
