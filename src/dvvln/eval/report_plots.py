"""The report's numbers with intervals and its plots (matplotlib, PNG bytes as base64).

Intervals of metrics the runner scored come from ``metrics.json`` (its 95% bootstrap
``CI``). The report adds its own for what ``metrics.json`` gives as a point only: the
cost per decision (a ratio of sums over episodes) and SR inside a length bucket. Both are
95% percentile bootstraps over episodes with a fixed seed, so a report of the same run
folder is the same page."""

from __future__ import annotations

import base64
import io
from typing import Optional, Sequence

BOOTSTRAP_SAMPLES = 1000
BOOTSTRAP_SEED = 0

#: what a cost-per-decision cell and plot show: (key in a record's "cost", label, scale)
COST_FIELDS = (("wall_seconds", "wall ms", 1000.0), ("backend_calls", "backend calls", 1.0),
               ("prompt_tokens", "prompt tokens", 1.0), ("generated_tokens", "generated tokens", 1.0),
               ("scored_tokens", "scored tokens", 1.0))
#: the metrics plotted with their metrics.json intervals
PLOTTED = ("SR", "SPL", "nDTW")
BAR = "#4C78A8"


def _rng(seed: int):
    import numpy as np

    return np.random.default_rng(seed)


def ratio_interval(numerators: Sequence[float], denominators: Sequence[float], samples: int = BOOTSTRAP_SAMPLES,
                   seed: int = BOOTSTRAP_SEED) -> Optional[list[float]]:
    """sum(numerators) / sum(denominators) with a 95% bootstrap interval over the pairs
    (episodes resampled with replacement): [value, low, high]; None when the
    denominators sum to zero."""
    import numpy as np

    top = np.asarray(numerators, dtype=float)
    bottom = np.asarray(denominators, dtype=float)
    if not len(bottom) or bottom.sum() <= 0:
        return None
    value = float(top.sum() / bottom.sum())
    draws = _rng(seed).integers(0, len(bottom), size=(samples, len(bottom)))
    sums = bottom[draws].sum(axis=1)
    ratios = np.where(sums > 0, top[draws].sum(axis=1) / np.where(sums > 0, sums, 1.0), value)
    low, high = np.percentile(ratios, [2.5, 97.5])
    return [value, float(low), float(high)]


def mean_interval(values: Sequence[float], samples: int = BOOTSTRAP_SAMPLES,
                  seed: int = BOOTSTRAP_SEED) -> Optional[list[float]]:
    """The mean with a 95% bootstrap interval: [mean, low, high]; None when empty."""
    return ratio_interval(values, [1.0] * len(values), samples, seed)


def cost_intervals(records: Sequence[dict]) -> dict[str, list[float]]:
    """Cost per decision over the records that carry a cost, with intervals, by COST_FIELDS
    key (in the key's own unit: seconds, calls, tokens)."""
    costed = [r for r in records if "cost" in r]
    decisions = [r.get("decisions", len(r.get("steps", []))) for r in costed]
    out = {}
    for key, _, _ in COST_FIELDS:
        interval = ratio_interval([r["cost"].get(key, 0.0) for r in costed], decisions)
        if interval is not None:
            out[key] = interval
    return out


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def png_base64(fig) -> str:
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", metadata={"Software": None})  # no version stamp: same run, same bytes
    return base64.b64encode(buffer.getvalue()).decode()


def interval_bars(names: Sequence[str], intervals: Sequence[Optional[list[float]]], label: str) -> Optional[str]:
    """Horizontal bars (one per run, the first on top) with their intervals as error bars;
    a run without a value is left blank. None when no run has one."""
    if not any(intervals):
        return None
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.2, 1.0 + 0.32 * len(names)), dpi=100)
    positions = list(range(len(names)))[::-1]
    values = [i[0] if i else 0.0 for i in intervals]
    errors = [[i[0] - i[1] if i else 0.0 for i in intervals], [i[2] - i[0] if i else 0.0 for i in intervals]]
    ax.barh(positions, values, xerr=errors, capsize=3, color=BAR, error_kw={"elinewidth": 1})
    ax.set_yticks(positions, [str(n) for n in names], fontsize=8)
    ax.set_xlabel(label, fontsize=9)
    ax.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    data = png_base64(fig)
    plt.close(fig)
    return data


def metric_interval(metrics: dict, key: str) -> Optional[list[float]]:
    """[value, low, high] of a metrics.json metric (low = high = value without its CI)."""
    value = metrics.get(key)
    if not isinstance(value, (int, float)):  # absent, or undefined (null)
        return None
    ci = (metrics.get("CI") or {}).get(key)
    low, high = ci if ci and all(isinstance(x, (int, float)) for x in ci) else (value, value)
    return [value, low, high]


def bucket_plot(names: Sequence[str], labels: Sequence[str], table: dict[str, list[Optional[list[float]]]],
                title: str) -> Optional[str]:
    """SR per bucket (x) for every run (one bar colour each) with bootstrap intervals."""
    if not labels or not any(any(cells) for cells in table.values()):
        return None
    plt = _pyplot()
    width = 0.8 / max(1, len(names))
    fig, ax = plt.subplots(figsize=(max(5.2, 1.2 * len(labels) + 0.25 * len(names)) + 1.6, 3.2), dpi=100)
    colours = plt.get_cmap("tab20")
    for k, name in enumerate(names):
        cells = table[name]
        xs = [b + (k - (len(names) - 1) / 2) * width for b in range(len(labels))]
        values = [c[0] if c else 0.0 for c in cells]
        errors = [[c[0] - c[1] if c else 0.0 for c in cells], [c[2] - c[0] if c else 0.0 for c in cells]]
        ax.bar(xs, values, width=width, yerr=errors, capsize=2, color=colours(k % 20), label=str(name),
               error_kw={"elinewidth": 0.8})
    ax.set_xticks(range(len(labels)), list(labels), fontsize=8)
    ax.set_ylabel("SR (%) with 95% CI", fontsize=9)
    ax.set_title(title, fontsize=10)
    ax.grid(axis="y", alpha=0.3)
    if len(names) > 1:
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    fig.tight_layout()
    data = png_base64(fig)
    plt.close(fig)
    return data
