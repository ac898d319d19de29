"""Ablations and sensitivity sweeps: several runs on one split with one loaded backend."""

from __future__ import annotations

import copy
import time
from pathlib import Path
from typing import Callable, Optional, Sequence

from dvvln.env.submission import atomic_write_json, atomic_write_text
from dvvln.agent.selectors import make_selector
from dvvln.eval.runner import EvalRunner
from dvvln.eval.setup import EvalData, EvalSettings, make_navigator
from dvvln.llm.base import LLMBackend, TokenUsage

PAPER_ABLATION = ("greedy", "vote", "tfv", "mev", "dual")
EXTRA_MODES = ("dual-ev", "dual-adaptive")
SWEEP_K = (1, 2, 4, 6, 8)
SWEEP_P = (1, 2, 4, 6)
# the sweep's axes (each an EvalSettings field): its run-folder prefix and its plot label
SWEEP_AXES = {"K": ("K", "candidates K"), "P": ("P", "verification samples P"),
              "temperature": ("T", "candidate sampling temperature")}
TABLE_KEYS = ("SR", "SPL", "NE", "OSR", "nDTW", "SDTW")


def run_one(backend: LLMBackend, data: EvalData, settings: EvalSettings, out_dir: Path, extractor=None) -> dict:
    """One resumable run; the backend's usage is measured for this run alone."""
    saved = backend.usage
    backend.usage = TokenUsage()
    try:
        navigator = make_navigator(backend, settings, extractor)
        runner = EvalRunner(data.episodes, data.graphs, data.observer, navigator, out_dir, bbox=data.bbox,
                            batch_episodes=settings.batch_episodes, config=settings.as_dict(),
                            avoid_revisits=settings.avoid_revisits, verifiers=settings.verifiers)
        return runner.run().metrics
    finally:
        saved.add(backend.usage)
        backend.usage = saved


def _row(name: str, metrics: dict, greedy: Optional[dict]) -> dict:
    row = {"mode": name, "episodes": metrics["episodes"], "verifiers": metrics.get("verifiers", "model")}
    for key in TABLE_KEYS:
        row[key] = metrics[key]
        row[f"{key}_CI"] = metrics.get("CI", {}).get(key)
    cost = metrics.get("cost_per_decision")
    row["cost_per_decision"] = cost
    row["on_reference_path"] = metrics.get("on_reference_path")
    if cost and greedy and greedy.get("cost_per_decision"):
        base = greedy["cost_per_decision"]
        row["relative_cost"] = {
            k: round(cost[k] / base[k], 3) if base.get(k) else None
            for k in ("backend_calls", "prompt_tokens", "generated_tokens", "wall_seconds")
        }
    return row


def ablate(backend: LLMBackend, data: EvalData, settings: EvalSettings, out_dir: Path,
           modes: Sequence[str] = PAPER_ABLATION + EXTRA_MODES, extractor=None,
           progress: Optional[Callable[[str, dict], None]] = None) -> list[dict]:
    out_dir = Path(out_dir)
    for mode in modes:  # every mode's name and verifier pairing, before anything runs
        make_selector(mode, tfv=settings.tfv, mev=settings.mev)
    rows, results = [], {}
    for mode in modes:
        run_settings = copy.deepcopy(settings)
        run_settings.selector = mode
        metrics = run_one(backend, data, run_settings, out_dir / mode, extractor)
        results[mode] = metrics
        rows.append(_row(mode, metrics, results.get("greedy")))
        if progress:
            progress(mode, metrics)
    paired = paired_differences(out_dir, list(results), data)
    for row in rows:
        row["paired"] = paired.get(row["mode"], {})
    atomic_write_json(out_dir / "ablation.json", {"settings": settings.as_dict(), "rows": rows})
    atomic_write_text(out_dir / "ablation.md", ablation_markdown(rows, settings.as_dict()))
    return rows


def episode_success(folder: Path, data: EvalData) -> dict[str, float]:
    """Per-episode SR (0 or 1) of the run in ``folder``, over this data's episodes only
    (a results file may hold more episodes than this run's: a larger --limit before)."""
    from dvvln.env.submission import score_predictions
    from dvvln.eval.results_file import RESULTS, read_results

    wanted = {e.episode_id for e in data.episodes}
    records = read_results(Path(folder) / RESULTS)
    trajectories = {k: r["trajectory"] for k, r in records.items() if k in wanted}
    scores, _ = score_predictions(trajectories, data.episodes, data.graphs, data.bbox, partial=True, bootstrap=0)
    return {s.episode_id: s.SR for s in scores}


def paired_interval(success: dict[str, float], base: dict[str, float], samples: int = 1000,
                    seed: int = 0, rng=None) -> Optional[list[float]]:
    """SR(success) - SR(base) in points over their common episodes, with a 95% paired
    bootstrap interval (episodes resampled together): [mean, low, high]; None without
    common episodes."""
    import numpy as np

    common = sorted(set(success) & set(base))
    if not common:
        return None
    diff = np.array([success[e] - base[e] for e in common], dtype=np.float64) * 100.0
    rng = np.random.default_rng(seed) if rng is None else rng
    means = diff[rng.integers(0, len(diff), size=(samples, len(diff)))].mean(axis=1)
    low, high = np.quantile(means, [0.025, 0.975])
    return [round(float(diff.mean()), 2), round(float(low), 2), round(float(high), 2)]


def paired_differences(out_dir: Path, modes: Sequence[str], data: EvalData, baselines: Sequence[str] = ("greedy", "vote"),
                       samples: int = 1000, seed: int = 0) -> dict[str, dict]:
    """Per mode, its SR minus each baseline's on the same episodes, in points, with a
    95% paired bootstrap interval: the honest margin, since two runs on one split share
    most of their variance."""
    import numpy as np

    success = {mode: episode_success(Path(out_dir) / mode, data) for mode in modes}
    out: dict[str, dict] = {}
    rng = np.random.default_rng(seed)  # one stream over all pairs, in order
    for mode in modes:
        for base in baselines:
            if base == mode or base not in success or (mode in baselines and baselines.index(mode) < baselines.index(base)):
                continue  # itself, absent, or the mirror of a margin already listed (greedy - vote = -(vote - greedy))
            interval = paired_interval(success[mode], success[base], samples, rng=rng)
            if interval is not None:
                out.setdefault(mode, {})[f"SR_minus_{base}"] = interval
    return out


def _fmt_ci(value, ci) -> str:
    if ci is None:
        return f"{value:.1f}"
    return f"{value:.1f} [{ci[0]:.1f}, {ci[1]:.1f}]"


def ablation_markdown(rows: Sequence[dict], settings: Optional[dict] = None) -> str:
    header = ""
    if (settings or {}).get("avoid_revisits"):
        header = ("Options back to viewpoints an episode had visited were left out (`--avoid-revisits`): "
                  "not the paper's agent.\n\n")
    if (settings or {}).get("mev_salience", "window") != "window":
        header += f"MEV masked the `{settings['mev_salience']}` entities (`--mev-salience`).\n\n"
    if (settings or {}).get("greedy_candidate"):
        header += "The first candidate of each step was the temperature-0 decode (`--greedy-candidate`).\n\n"
    columns = ["mode", "episodes", *TABLE_KEYS, "calls/dec", "tokens/dec", "s/dec", "wall vs greedy"]
    header += "| " + " | ".join(columns) + " |\n" + "|---" * len(columns) + "|\n"
    lines = []
    for r in rows:
        cost = r.get("cost_per_decision") or {}
        rel = (r.get("relative_cost") or {}).get("wall_seconds")
        tokens = (cost.get("prompt_tokens", 0) + cost.get("generated_tokens", 0) + cost.get("scored_tokens", 0)) if cost else 0
        label = r["mode"] if r.get("verifiers", "model") == "model" else f"{r['mode']} [{r['verifiers']}]"
        lines.append(
            f"| {label} | {r['episodes']} | " + " | ".join(_fmt_ci(r[k], r.get(f'{k}_CI')) for k in TABLE_KEYS)
            + f" | {cost.get('backend_calls', 0):.2f} | {tokens:.0f} | {cost.get('wall_seconds', 0):.3f} | "
            + (f"{rel:.2f}x" if rel else ("1.00x" if r["mode"] == "greedy" else "-")) + " |"
        )
    margins = []
    for r in rows:
        for key, (value, low, high) in sorted((r.get("paired") or {}).items()):
            margins.append(f"- {r['mode']} {key.replace('SR_minus_', 'SR - ')}: {value:+.1f} [{low:+.1f}, {high:+.1f}] "
                           "points (paired bootstrap over the same episodes)")
    on_path = []
    for r in rows:
        o = r.get("on_reference_path") or {}
        if not o.get("decisions"):
            continue
        line = f"- {r['mode']}: the expert's action in {o['chose_expert']:.1f}% of {o['decisions']} decisions on the reference path"
        if o.get("verified"):
            line += (f"; of {o['verified']} verified ones {o['verified_chose_expert']:.1f}% against "
                     f"{o['verified_top_voted_expert']:.1f}% for the most-voted candidate "
                     f"({o['verified_overrode_vote']} overrode the vote)")
        forward = o.get("forward_rule") or {}
        if forward.get("decisions"):
            line += (f"; where the expert moves ({forward['decisions']}), {forward['agent_chose_expert']:.1f}% against "
                     f"{forward['forward_chose_expert']:.1f}% for the instruction-free forward rule at the same states")
        if o.get("by_path_position"):
            line += "; by position on the path: " + ", ".join(
                f"{key}: {b['chose_expert']:.0f}% of {b['decisions']}" for key, b in o["by_path_position"].items())
        on_path.append(line)
    return (header + "\n".join(lines) + "\n" + ("\n" + "\n".join(margins) + "\n" if margins else "")
            + ("\n" + "\n".join(on_path) + "\n" if on_path else ""))


def sweep(backend: LLMBackend, data: EvalData, settings: EvalSettings, out_dir: Path,
          ks: Sequence[int] = SWEEP_K, ps: Sequence[int] = SWEEP_P, selector: str = "dual", extractor=None,
          progress: Optional[Callable[[str, dict], None]] = None, temperatures: Sequence[float] = ()) -> dict:
    """K in ks at the operating P, then P in ps at the operating K (paper, sensitivity), then,
    when asked, the candidate temperature at the operating K and P: the paper states no
    temperature, so ours (agent.selectors.CANDIDATE_TEMPERATURE) is a choice to check
    against one's own model and verifiers. An empty axis is skipped."""
    out_dir = Path(out_dir)
    result = {"selector": selector, "settings": settings.as_dict(), "K": [], "P": [], "temperature": []}
    for axis, values in (("K", ks), ("P", ps), ("temperature", temperatures)):
        prefix, _ = SWEEP_AXES[axis]
        for value in values:
            run_settings = copy.deepcopy(settings)
            run_settings.selector = selector
            setattr(run_settings, axis, value)
            begin = time.perf_counter()
            metrics = run_one(backend, data, run_settings, out_dir / f"{prefix}{value}", extractor)
            point = {axis: value, "SR": metrics["SR"], "SPL": metrics["SPL"], "SR_CI": metrics.get("CI", {}).get("SR"),
                     "seconds": round(time.perf_counter() - begin, 2), "cost_per_decision": metrics.get("cost_per_decision"),
                     "skipped_verification": metrics.get("decision_flags", {}).get("skipped_verification"),
                     "decisions": metrics.get("decisions")}
            result[axis].append(point)
            if progress:
                progress(f"{prefix}={value}", metrics)
    atomic_write_json(out_dir / "sweep.json", result)
    plot_sweep(result, out_dir)
    return result


def plot_sweep(result: dict, out_dir: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    for axis, (_, label) in SWEEP_AXES.items():
        points = result.get(axis) or []
        if not points:
            continue
        fig, ax = plt.subplots(figsize=(4.2, 3.0), dpi=120)
        xs = [p[axis] for p in points]
        for key, marker in (("SR", "o"), ("SPL", "s")):
            ax.plot(xs, [p[key] for p in points], marker=marker, label=key)
        lows = [p["SR_CI"][0] if p.get("SR_CI") else p["SR"] for p in points]
        highs = [p["SR_CI"][1] if p.get("SR_CI") else p["SR"] for p in points]
        ax.fill_between(xs, lows, highs, alpha=0.15, label="SR 95% CI")
        ax.set_xlabel(label)
        ax.set_ylabel("%")
        ax.set_xticks(xs)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        ax.set_title(f"{result.get('selector', 'dual')}: sensitivity to {axis}", fontsize=9)
        fig.tight_layout()
        path = Path(out_dir) / f"sweep_{axis}.png"
        fig.savefig(path)
        plt.close(fig)
        paths.append(path)
    return paths
