"""The verifier study's figure: SR against verifier quality, with the baselines as bands."""

from __future__ import annotations

from pathlib import Path


def _err(rows: list[dict]) -> list[list[float]]:
    low = [r["SR"] - (r["SR_CI"][0] if r.get("SR_CI") else r["SR"]) for r in rows]
    high = [(r["SR_CI"][1] if r.get("SR_CI") else r["SR"]) - r["SR"] for r in rows]
    return [low, high]


def plot_study(result: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = result["rows"]
    vote = next((r for r in rows if r["name"] == "vote"), None)
    base_t = vote["temperature"] if vote else None
    base = [r for r in rows if r["candidates"] == "per-action" and r["temperature"] in (base_t, 0.0)]
    temps = sorted({r["temperature"] for r in rows if r["selector"] == "vote"})
    panels = 3 if len(temps) > 1 else 2
    fig, axes = plt.subplots(1, panels, figsize=(4.6 * panels, 3.8), dpi=120, squeeze=False)
    ax = axes[0][0]
    for name, color in (("greedy", "tab:gray"), ("vote", "tab:orange")):
        r = next((x for x in base if x["name"] == name), None)
        if r is None:
            continue
        ax.axhline(r["SR"], color=color, lw=1.2, label=f"{name} {r['SR']:.1f}")
        if r.get("SR_CI"):
            ax.axhspan(r["SR_CI"][0], r["SR_CI"][1], color=color, alpha=0.12)
    for selector, marker, offset in (("tfv", "s", -0.006), ("mev", "^", 0.006), ("dual", "o", 0.0)):
        points = sorted((r for r in base if r["selector"] == selector and r["verifier"] == "oracle"),
                        key=lambda r: r["quality"])
        if points:
            ax.errorbar([100 * r["quality"] + 100 * offset for r in points], [r["SR"] for r in points],
                        yerr=_err(points), marker=marker, capsize=2, lw=1.2, label=f"{selector} (controlled)")
    model = [r for r in base if r["verifier"] == "model"]
    for r in model:
        t = r["teacher"]
        x = t.get("balanced_accuracy")
        if x is None:
            continue
        ax.errorbar([x], [r["SR"]], yerr=_err([r]), marker="*", ms=11, color="black", capsize=2, ls="none",
                    label=f"model {r['selector']} (balanced acc. TFV {t.get('tfv_balanced_accuracy') or 0:.0f}%, "
                          f"MEV {t.get('mev_balanced_accuracy') or 0:.0f}%)")
    ax.set_xlabel("verifier accuracy q (%; model: balanced accuracy)")
    ax.set_ylabel("SR (%)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6.5, loc="lower right")
    ax.set_title(f"SR against verifier quality (T = {base_t:g})" if base_t is not None else "SR against verifier quality",
                 fontsize=9)
    # the paired margin over vote: the tight measure, since all rows share the episodes
    axp = axes[0][1]
    axp.axhline(0.0, color="tab:orange", lw=1.2, label="vote")
    for selector, marker, offset in (("tfv", "s", -0.8), ("mev", "^", 0.8), ("dual", "o", 0.0)):
        points = sorted((r for r in base if r["selector"] == selector and r["verifier"] == "oracle"
                         and r["paired"].get("SR_minus_vote")), key=lambda r: r["quality"])
        if points:
            d = [r["paired"]["SR_minus_vote"] for r in points]
            axp.errorbar([100 * r["quality"] + offset for r in points], [x[0] for x in d],
                         yerr=[[x[0] - x[1] for x in d], [x[2] - x[0] for x in d]], marker=marker, capsize=2, lw=1.2,
                         label=f"{selector} (controlled)")
    for r in model:
        d, x = r["paired"].get("SR_minus_vote"), r["teacher"].get("balanced_accuracy")
        if d and x is not None:
            axp.errorbar([x], [d[0]], yerr=[[d[0] - d[1]], [d[2] - d[0]]], marker="*", ms=11, color="black", capsize=2,
                         ls="none", label=f"model {r['selector']}")
    axp.set_xlabel("verifier accuracy q (%; model: balanced accuracy)")
    axp.set_ylabel("SR - vote (points, paired 95% CI)")
    axp.grid(alpha=0.3)
    axp.legend(fontsize=6.5, loc="upper left")
    axp.set_title("margin over vote on the same episodes", fontsize=9)
    if panels == 3:
        ax2 = axes[0][2]
        at = {}
        for r in rows:
            if r["candidates"] != "per-action" or r["selector"] == "greedy":
                continue
            label = "vote" if r["selector"] == "vote" else (
                f"dual q={r['quality']:g}" if r["verifier"] == "oracle" and r["selector"] == "dual" else None)
            if label:
                at.setdefault(label, []).append(r)
        for label, points in sorted(at.items()):
            points = [p for p in sorted(points, key=lambda p: p["temperature"]) if p["temperature"] in temps]
            if len(points) > 1:
                ax2.errorbar([p["temperature"] for p in points], [p["SR"] for p in points], yerr=_err(points),
                             marker="o", capsize=2, lw=1.2, label=label)
        recall = sorted((r for r in rows if r["name"].endswith("dual-oracle1") and r["candidates"] == "per-action"),
                        key=lambda r: r["temperature"])
        if recall:
            twin = ax2.twinx()
            twin.plot([r["temperature"] for r in recall], [r["ceiling"]["candidate_recall"] or 0 for r in recall],
                      ls="--", color="tab:gray", label="candidate recall (q=1)")
            twin.set_ylabel("candidate recall at verified steps (%)", fontsize=8)
            twin.legend(fontsize=7, loc="lower right")
        ax2.set_xlabel("candidate temperature")
        ax2.set_ylabel("SR (%)")
        ax2.grid(alpha=0.3)
        ax2.legend(fontsize=7, loc="upper left")
        ax2.set_title("diversity against candidate quality", fontsize=9)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(path)
    return path
