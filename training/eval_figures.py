"""`propvent evaluate`'s figures: Figures 10/11 (per-state accuracy per algorithm) and the tuning convergence."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .eval_tables import ALGORITHMS, SEA_NAMES

def _plt():
    """matplotlib (training/figures.py plt), or exit with the one line naming the extra to install."""
    from . import figures
    try:
        return figures.plt()
    except RuntimeError as e:
        raise SystemExit(f"propvent: {e}") from None


def fig_category(refits: dict, cat: str, path: Path, fig_no: int):
    plt = _plt()
    seas = [s for s in SEA_NAMES if any(s in r["verification"] for r in refits.values())]
    fig, axes = plt.subplots(1, len(seas), figsize=(6.5 * len(seas), 4.4), squeeze=False)
    groups = ["state 1", "state 2", "state 3", "state 4", "total"]
    algs = list(refits)
    w = 0.8 / max(1, len(algs))
    handles = None
    for ax, sea in zip(axes[0], seas):
        stats = {a: refits[a]["verification"].get(sea, {}).get(cat) for a in algs}
        present = [a for a in algs if stats[a]]
        ax.set_xticks(np.arange(len(groups)), groups)
        ax.set_ylim(0, 1.08)
        ax.set_xlim(-0.5, len(groups) - 0.5)
        ax.set_ylabel("identification accuracy (recall)")
        ax.grid(axis="y", alpha=0.3)
        if not present:
            ax.set_title(f"{sea} seas", fontsize=9)
            ax.text(0.5, 0.5, f"no verification condition of category {cat}\nin {sea} seas", ha="center",
                    va="center", transform=ax.transAxes, fontsize=10, color="0.4")
            continue
        for j, alg in enumerate(algs):
            s = stats[alg]
            if not s:
                continue
            vals = [s["per_state_recall"][str(k)] for k in (1, 2, 3, 4)] + [s["accuracy"]]
            x = np.arange(len(groups)) + (j - (len(algs) - 1) / 2) * w
            ax.bar(x, [np.nan if v is None else v for v in vals], w, label=refits[alg]["label"])
        s0 = stats[present[0]]
        for k in (1, 2, 3, 4):
            if s0["per_state_recall"][str(k)] is None:
                ax.text(k - 1, 0.03, "state absent", ha="center", fontsize=8, color="0.4", rotation=90)
        ax.set_title(f"{sea} seas, category {cat}, verification condition(s) {s0['conditions']}", fontsize=9)
        handles = ax.get_legend_handles_labels()
    if handles:
        fig.legend(*handles, loc="lower center", ncol=min(6, len(algs)), fontsize=8, frameon=False)
    fig.suptitle(f"Fig. {fig_no} analogue: per-state accuracy on verification data, category {cat} "
                 f"(a missing bar of a present state is 0)", fontsize=10)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def fig_convergence(comp: dict, path: Path):
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for o, c in comp["curves"].items():
        x = np.arange(1, len(c["mean"]) + 1)
        line, = ax.plot(x, c["mean"], label=f"{ALGORITHMS[o]} (mean of {len(comp['per_optimizer'][o]['seeds'])} seeds)")
        ax.fill_between(x, c["min"], c["max"], color=line.get_color(), alpha=0.12)
    d = comp["per_optimizer"].get("xgboost-default")
    if d:
        ax.axhline(d["best_validation"]["mean"], color="k", ls="--", lw=1, label="XGBoost defaults")
    from matplotlib.ticker import MaxNLocator
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("fits (objective evaluations)")
    ax.set_ylabel(f"best-so-far validation fitness ({comp.get('fitness') or 'error'})")
    ax.set_title(f"Tuning convergence, budget {comp.get('budget')} fits per run (band: min-max over seeds)",
                 fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
