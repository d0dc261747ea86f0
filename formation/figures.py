"""Matplotlib figures: the trajectory plot of one episode in the style of the paper's Figure 7."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Circle, Polygon  # noqa: E402

from formation.env.geometry import formation_order  # noqa: E402

AGENT_COLORS = ("#d62728", "#1f77b4", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#17becf")


def trajectory_figure(rec: dict[str, Any], cfg: Any, path: Path, title: str = "", keyframes: int = 5) -> Path:
    """Agent paths, formation keyframes (polygons labelled with time), obstacle tracks and goal slots."""
    ap, op, static = rec["agent_pos"], rec["obstacle_pos"], rec["obstacle_static"]
    T, N = ap.shape[:2]
    fig, ax = plt.subplots(figsize=(7, 7), dpi=110)
    b = cfg.bound
    ax.add_patch(plt.Rectangle((-b, -b), 2 * b, 2 * b, fill=False, ls="--", lw=0.8, color="0.5"))
    for m in range(op.shape[1]):
        if static[m]:
            ax.add_patch(Circle(op[0, m], cfg.obstacle_radius, color="0.35", alpha=0.9))
        else:
            ax.plot(op[:, m, 0], op[:, m, 1], color="0.6", lw=0.8, ls=":")
            ax.add_patch(Circle(op[0, m], cfg.obstacle_radius, fill=False, color="0.6", lw=0.8))
            ax.add_patch(Circle(op[-1, m], cfg.obstacle_radius, color="0.6", alpha=0.5))
    for i in range(N):
        c = AGENT_COLORS[i % len(AGENT_COLORS)]
        ax.plot(ap[:, i, 0], ap[:, i, 1], color=c, lw=1.5, label=f"agent {i}")
        ax.add_patch(Circle(rec["goals"][i], cfg.goal_tolerance if hasattr(cfg, "goal_tolerance") else 0.25,
                            fill=False, color=c, lw=1.2))
        ax.plot(*rec["goals"][i], marker="x", color=c)
    dt = cfg.dt
    order = formation_order(rec.get("offsets", rec["goals"]))  # goal slots: the same shape about the goal
    for t in np.linspace(0, T - 1, keyframes).round().astype(int):
        ax.add_patch(Polygon(ap[t, order], closed=True, fill=False, color="k", lw=0.8, alpha=0.7))
        for i in range(N):
            ax.add_patch(Circle(ap[t, i], cfg.agent_radius, color=AGENT_COLORS[i % len(AGENT_COLORS)], alpha=0.25))
        ax.annotate(f"{t * dt:.1f} s", ap[t].mean(0), fontsize=7, ha="center", va="center")
    ax.set_xlim(-cfg.field_half, cfg.field_half)
    ax.set_ylim(-cfg.field_half, cfg.field_half)
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title, fontsize=9)
    ax.legend(loc="upper right", fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
