"""A static HTML report: metrics with intervals, plots, cost per decision, and a
per-episode trace viewer (candidates, TFV/MEV patterns, scores, the choice)."""

from __future__ import annotations

import base64
import html
import io
import json
from pathlib import Path
from typing import Optional

from dvvln.env.submission import atomic_write_text
from dvvln.eval.runner import METRICS, RESULTS, read_results

KEYS = ("SR", "SPL", "NE", "OSR", "nDTW", "SDTW", "CLS", "TL")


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


def _png(fig) -> str:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    return base64.b64encode(buffer.getvalue()).decode()


def _bar_plot(metrics: dict[str, dict]) -> Optional[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(metrics)
    if not names:
        return None
    fig, ax = plt.subplots(figsize=(max(4.0, 0.8 * len(names) + 2), 3.0), dpi=110)
    values = [metrics[n]["SR"] for n in names]
    errors = [[v - metrics[n].get("CI", {}).get("SR", [v, v])[0] for n, v in zip(names, values)],
              [metrics[n].get("CI", {}).get("SR", [v, v])[1] - v for n, v in zip(names, values)]]
    ax.bar(names, values, yerr=errors, capsize=4, color="#4C78A8")
    ax.set_ylabel("SR (%) with 95% CI")
    ax.tick_params(axis="x", rotation=30, labelsize=8)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    data = _png(fig)
    plt.close(fig)
    return data


def _metrics_table(metrics: dict[str, dict]) -> str:
    head = "".join(f"<th>{k}</th>" for k in KEYS)
    rows = []
    for name, m in metrics.items():
        cells = []
        for key in KEYS:
            ci = m.get("CI", {}).get(key)
            cell = f"{m[key]:.2f}" + (f"<br><small>[{ci[0]:.1f}, {ci[1]:.1f}]</small>" if ci else "")
            cells.append(f"<td>{cell}</td>")
        cost = m.get("cost_per_decision", {})
        cost_cell = (f"{cost.get('backend_calls', 0):.2f} calls, {cost.get('prompt_tokens', 0):.0f}+"
                     f"{cost.get('generated_tokens', 0):.0f}+{cost.get('scored_tokens', 0):.0f} tok, "
                     f"{cost.get('wall_seconds', 0) * 1000:.0f} ms") if cost else "-"
        flags = m.get("decision_flags", {})
        rows.append(f"<tr><th>{html.escape(name)}</th><td>{m['episodes']}</td>{''.join(cells)}"
                    f"<td>{m.get('decisions', '-')}</td><td>{flags.get('verified', 0)} / {flags.get('skipped_verification', 0)}"
                    f" / {flags.get('fallback', 0)}</td><td>{cost_cell}</td></tr>")
    return (f"<table><tr><th>run</th><th>episodes</th>{head}<th>decisions</th>"
            f"<th>verified / agreed / fallback</th><th>cost per decision</th></tr>{''.join(rows)}</table>")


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


VIEWER_JS = """
const DATA = JSON.parse(document.getElementById('trace-data').textContent);
const runSel = document.getElementById('run'), epSel = document.getElementById('episode'), view = document.getElementById('trace');
function esc(s){return String(s).replace(/[&<>]/g,c=>({'&':'&amp;','<':'&lt;','>':'&gt;'}[c]));}
function fillEpisodes(){ epSel.innerHTML=''; (DATA[runSel.value]||[]).forEach((e,i)=>{const o=document.createElement('option');o.value=i;o.textContent=e.episode_id+' ('+e.ended_by+')';epSel.appendChild(o);}); show(); }
function show(){ const e=(DATA[runSel.value]||[])[epSel.value]; if(!e){view.innerHTML='';return;}
  let h='<p><b>Instruction:</b> '+esc(e.instruction)+'</p><p><b>Path:</b> '+e.trajectory.map(p=>esc(p[0].slice(0,6))).join(' &rarr; ')+'</p>';
  e.steps.forEach(s=>{ h+='<div class="step"><h4>Step '+(s.step+1)+' &mdash; chose '+esc(s.choice)+(s.verified?' (verified)':s.skipped?' (all samples agreed)':s.fallback?' (fallback)':'')+'</h4>';
    h+='<ul>'+s.options.map(o=>'<li'+(o.startsWith(s.choice+'.')?' class="chosen"':'')+'>'+esc(o)+'</li>').join('')+'</ul>';
    if(s.candidates.length){ h+='<table><tr><th>cand.</th><th>votes</th><th>TFV</th><th>MEV</th><th>S</th><th>chain of thought</th></tr>';
      s.candidates.forEach(c=>{h+='<tr'+(c.letter===s.choice?' class="chosen"':'')+'><td>'+esc(c.letter)+'</td><td>'+c.votes+'</td><td><code>'+esc(c.tfv)+'</code></td><td><code>'+esc(c.mev)+'</code></td><td>'+c.score+'</td><td>'+esc(c.cot)+'</td></tr>';});
      h+='</table>'; }
    h+='<details><summary>raw samples</summary><pre>'+esc(s.samples.join('\\n'))+'</pre></details></div>'; });
  view.innerHTML=h; }
Object.keys(DATA).forEach(k=>{const o=document.createElement('option');o.value=k;o.textContent=k;runSel.appendChild(o);});
runSel.onchange=fillEpisodes; epSel.onchange=show; fillEpisodes();
"""

STYLE = """body{font-family:system-ui,sans-serif;margin:2em;max-width:1200px;color:#222}
table{border-collapse:collapse;margin:1em 0;font-size:13px}td,th{border:1px solid #ccc;padding:4px 8px;text-align:right}
th{background:#f3f3f3}.step{border-left:3px solid #4C78A8;padding-left:1em;margin:1em 0}.chosen{background:#e3f2e1;font-weight:600}
.step td,.step th{text-align:left}code{font-size:12px}li{font-size:13px}"""


def build_report(folder: Path, out: Optional[Path] = None, max_episodes: int = 200, title: str = "DV-VLN report") -> Path:
    folder = Path(folder)
    runs = discover_runs(folder)
    metrics = {name: json.loads((path / METRICS).read_text()) for name, path in runs.items()}
    # a run decided by controlled verifiers says so wherever it is named
    labels = {name: name if metrics[name].get("verifiers", "model") == "model" else f"{name} [{metrics[name]['verifiers']}]"
              for name in runs}
    runs = {labels[name]: path for name, path in runs.items()}
    metrics = {labels[name]: m for name, m in metrics.items()}
    traces = {}
    for name, path in runs.items():
        records = list(read_results(path / RESULTS).values())[:max_episodes]
        traces[name] = [{k: r[k] for k in ("episode_id", "instruction", "trajectory", "ended_by", "steps")} for r in records]
    images = []
    bar = _bar_plot(metrics)
    if bar:
        images.append(bar)
    for plot in sorted(folder.glob("sweep_*.png")):
        images.append(base64.b64encode(plot.read_bytes()).decode())
    first = next(iter(metrics.values()))
    config = first.get("config", {})
    body = [
        f"<h1>{html.escape(title)}</h1>",
        f"<p>Source: <code>{html.escape(str(folder))}</code>. Backend: <code>{html.escape(str(first.get('backend')))}</code>. "
        f"Dataset {html.escape(str(config.get('dataset')))} / {html.escape(str(config.get('split')))}; "
        f"K={config.get('K')} P={config.get('P')} R={config.get('R')} seed={config.get('seed')}"
        + ("; options back to visited viewpoints left out (<code>--avoid-revisits</code>), not the paper's agent"
           if config.get("avoid_revisits") else "")
        + (f"; MEV salience <code>{html.escape(str(config['mev_salience']))}</code>"
           if config.get("mev_salience", "window") != "window" else "")
        + ("; the first candidate is the temperature-0 decode" if config.get("greedy_candidate") else "") + ".</p>",
        "<h2>Metrics (95% bootstrap intervals)</h2>", _metrics_table(metrics), _on_path_table(metrics),
        "<h2>Plots</h2>", "".join(f'<img src="data:image/png;base64,{img}">' for img in images),
        "<h2>Trace viewer</h2><p>Run <select id='run'></select> Episode <select id='episode'></select></p><div id='trace'></div>",
        # JSON inside a script tag: neutralise any closing tag in the data
        "<script type='application/json' id='trace-data'>" + json.dumps(traces).replace("</", "<\\/") + "</script>",
        f"<script>{VIEWER_JS}</script>",
    ]
    page = f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title><style>{STYLE}</style></head><body>{''.join(body)}</body></html>"
    out = Path(out) if out is not None else folder / "report.html"
    atomic_write_text(out, page)
    return out
