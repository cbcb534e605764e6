"""Report figures (PNG, matplotlib; `pip install -e '.[reports]'`): the pictures people would rather
look at than tables. Each function takes plain data (dicts/arrays from the reports' JSON) and a
path, so a figure can be redrawn from a report file without re-running anything."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..core.constants import STATE_COLORS, STATE_SHORT


def plt():
    """matplotlib with the file backend, or a one-line error naming the extra to install."""
    try:
        import matplotlib
    except ImportError:
        raise RuntimeError("report figures need matplotlib: pip install -e '.[reports]'") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as pyplot
    return pyplot


def _save(p, fig, path: Path, dpi: int) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    p.close(fig)
    return path


def confusion_heatmap(conf, path: Path, title: str, normalise: bool = True) -> Path:
    """Confusion matrix (rows true state 1..4, columns predicted), as row shares with the counts."""
    p = plt()
    c = np.asarray(conf, float)
    share = c / np.maximum(c.sum(axis=1, keepdims=True), 1) if normalise else c
    fig, ax = p.subplots(figsize=(5.2, 4.4))
    im = ax.imshow(share, cmap="Blues", vmin=0, vmax=1 if normalise else None)
    labels = [f"{k} {STATE_SHORT[k]}" for k in (1, 2, 3, 4)]
    ax.set_xticks(range(4), labels, rotation=30, ha="right", fontsize=8)
    ax.set_yticks(range(4), labels, fontsize=8)
    ax.set_xlabel("predicted state")
    ax.set_ylabel("true state")
    for i in range(4):
        for j in range(4):
            ax.text(j, i, f"{share[i, j]:.2f}\n({int(c[i, j])})", ha="center", va="center", fontsize=7,
                    color="white" if share[i, j] > 0.6 else "black")
    fig.colorbar(im, ax=ax, fraction=0.046, label="share of the true state's rows" if normalise else "rows")
    ax.set_title(title, fontsize=9)
    return _save(p, fig, path, 110)


def control_eval_comparison(summary: dict, path: Path, subset: str = "all") -> Path:
    """Per sea: ineffective switches, missed full ventilations and power fluctuation per strategy."""
    p = plt()
    seas = list(summary)
    panels = [("ineffective", "ineffective switches"), ("missed", "full ventilations missed"),
              ("power_sd_pct", "power sd, % of rated")]
    fig, axes = p.subplots(len(seas), len(panels), figsize=(11, 3.0 * len(seas)), squeeze=False)
    for r, sea in enumerate(seas):
        agg = summary[sea][subset]
        names = list(agg)
        for c, (key, label) in enumerate(panels):
            ax = axes[r][c]
            vals = [agg[s].get(key) or 0 for s in names]
            bars = ax.bar(names, vals, color=["#888" if s in ("never", "oracle") else "#3b7dd8" for s in names])
            for b, v in zip(bars, vals):
                ax.text(b.get_x() + b.get_width() / 2, b.get_height(), f"{v:.3g}", ha="center", va="bottom", fontsize=7)
            ax.set_title(f"{sea} seas: {label}", fontsize=9)
            ax.tick_params(axis="x", labelsize=8, rotation=20)
            ax.grid(axis="y", alpha=0.3)
    fig.suptitle("Closed loop: switching strategies (grey: references never / oracle)", fontsize=10)
    return _save(p, fig, path, 110)


def episode_timeseries(s: dict, path: Path, title: str, rate: float, window: tuple[float, float] | None = None) -> Path:
    """One stretch of a closed-loop run: h/R, beta_T, RMS current, speed, true and predicted state,
    class probabilities, the commanded mode and the controller blend. `s` holds per-sample arrays
    (h_over_R, beta_T, i_rms, shaft_rpm, state, pred_state, p (N, 4) optional, mode, lam)."""
    p = plt()
    n = len(s["mode"])
    t = np.arange(n) / rate
    sl = slice(None) if window is None else slice(int(window[0] * rate), int(window[1] * rate))
    t = t[sl]
    fig, axes = p.subplots(6, 1, figsize=(10, 10), sharex=True)
    ax = axes[0]
    ax.plot(t, s["h_over_R"][sl], lw=1, label="h/R")
    ax.axhline(0, color="k", lw=0.5)
    ax.set_ylabel("h/R")
    ax2 = ax.twinx()
    ax2.plot(t, s["beta_T"][sl], lw=1, color="#c0392b", label="beta_T")
    ax2.set_ylabel("beta_T", color="#c0392b")
    axes[1].plot(t, s["i_rms"][sl], lw=0.8)
    axes[1].set_ylabel("RMS current A")
    axes[2].plot(t, s["shaft_rpm"][sl], lw=0.8)
    axes[2].set_ylabel("speed rpm")
    ax = axes[3]
    ax.step(t, s["state"][sl], where="post", lw=1.2, color="k", label="true state")
    if "pred_state" in s:
        ax.step(t, s["pred_state"][sl], where="post", lw=0.8, color="#e08a1e", label="predicted")
    ax.set_yticks([1, 2, 3, 4], [f"{k} {STATE_SHORT[k]}" for k in (1, 2, 3, 4)], fontsize=7)
    ax.legend(fontsize=7, loc="upper right")
    ax = axes[4]
    if "p" in s:
        pr = np.asarray(s["p"])[sl]
        ax.stackplot(t, pr.T, colors=[STATE_COLORS[k] for k in (1, 2, 3, 4)],
                     labels=[STATE_SHORT[k] for k in (1, 2, 3, 4)])
        ax.legend(fontsize=6, loc="upper right", ncol=4)
    ax.set_ylabel("p(state)")
    ax = axes[5]
    ax.step(t, s["mode"][sl], where="post", lw=1.2, label="commanded adverse")
    ax.plot(t, s["lam"][sl], lw=1, label="controller blend")
    ax.set_ylabel("mode")
    ax.set_xlabel("time s")
    ax.legend(fontsize=7, loc="upper right")
    for a in axes:
        a.grid(alpha=0.3)
    fig.suptitle(title, fontsize=10)
    return _save(p, fig, path, 100)


def latency_cdf(curves: dict, path: Path, title: str) -> Path:
    """Latency CDFs: {label: (edges_us, counts)} histograms, log x axis."""
    p = plt()
    fig, ax = p.subplots(figsize=(7, 4.2))
    for label, (edges, counts) in curves.items():
        c = np.asarray(counts, float)
        if c.sum() == 0:
            continue
        ax.step(np.asarray(edges, float), np.cumsum(c) / c.sum(), where="post", label=label)
    ax.set_xscale("log")
    ax.set_xlabel("latency from the sample's scheduled time, us")
    ax.set_ylabel("share of samples")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7)
    ax.set_title(title, fontsize=10)
    return _save(p, fig, path, 110)
