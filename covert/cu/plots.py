"""The run picture: true, tracked and predicted trajectories over the area, ground nodes coloured by
their allocated power (the mean over the run of each plan's first-step limit). Matplotlib, Agg."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.colors import LogNorm
from matplotlib.lines import Line2D


def plot_run(acc, path, title: str = "covert central unit", area_m: float = 500.0) -> Path:
    """Write the PNG for a `covert.cu.summary.SummaryAccumulator` that kept paths. Returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(8, 7.5), dpi=110)
    colours = plt.get_cmap("tab10")
    uavs = sorted(set(acc.truth_path) | set(acc.track_path))
    styles: dict[str, Line2D] = {}  # legend: one entry per line style (in black), then one colour per UAV
    for i, u in enumerate(uavs):
        c = colours(i % 10)
        if u in acc.truth_path:
            p = np.asarray(acc.truth_path[u])
            ax.plot(p[:, 0], p[:, 1], "-", color=c, lw=1.0, alpha=0.45)
            styles.setdefault("true", Line2D([], [], ls="-", color="k", lw=1.0, alpha=0.45))
        if u in acc.track_path:
            p = np.asarray(acc.track_path[u])
            ax.plot(p[:, 0], p[:, 1], ":", color=c, lw=1.4)
            ax.annotate(f"UAV {u}", p[-1], fontsize=8, color=c)
            styles.setdefault("tracked", Line2D([], [], ls=":", color="k", lw=1.4))
    for fc in acc.forecasts_kept:
        fp = np.asarray(fc["p_enu_m"], float).reshape(len(fc["uav"]), -1, 3)
        for j, u in enumerate(fc["uav"]):
            fc_colour = colours(uavs.index(u) % 10) if u in uavs else "k"
            ax.plot(fp[j, :, 0], fp[j, :, 1], "--", color=fc_colour, lw=1.6)
            ax.plot(fp[j, 0, 0], fp[j, 0, 1], "o", color=fc_colour, ms=3)
            styles.setdefault(f"predicted ({fc['predictor']}, {fp.shape[1] * float(fc.get('dt_s', 0.1)):g} s)",
                              Line2D([], [], ls="--", color="k", lw=1.6))
    shown = uavs[:12]  # a legend of every UAV of a large swarm would cover the picture
    per_uav = [Line2D([], [], ls="-", color=colours(i % 10), lw=3) for i in range(len(shown))]
    if acc.nodes:
        ids = sorted(acc.nodes)
        pos = np.array([acc.nodes[i] for i in ids], float)
        if acc.power_n:
            w = np.array([acc.power_sum_w.get(i, 0.0) / acc.power_n for i in ids])
            w = np.maximum(w, 1e-9)
            sc = ax.scatter(pos[:, 0], pos[:, 1], c=w, cmap="viridis", marker="s", s=45, edgecolors="k",
                            norm=LogNorm(vmin=w.min(), vmax=max(w.max(), w.min() * 1.01)), zorder=5)
            fig.colorbar(sc, ax=ax, shrink=0.8, label="allocated power, mean first-step limit (W)")
        else:
            ax.scatter(pos[:, 0], pos[:, 1], c="grey", marker="s", s=45, edgecolors="k", zorder=5)
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title(title, fontsize=10)
    ax.axhline(0, color="0.85", lw=0.5)
    ax.axvline(0, color="0.85", lw=0.5)
    ax.plot([0, area_m, area_m, 0, 0], [0, 0, area_m, area_m, 0], color="0.6", lw=0.8)
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(list(styles.values()) + per_uav, list(styles) + [f"UAV {u}" for u in shown], loc="upper right",
              fontsize=8, ncol=2 if len(shown) > 6 else 1)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return path
