"""Figures for the analyses: an arm with its ellipse of gyration, and a stiffness-reachability map.

Figures are built with matplotlib's object API (no pyplot, no global backend state) and returned;
the caller saves them (``fig.savefig(path)`` renders PNG through Agg). Nothing here writes files.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
from matplotlib.figure import Figure

from control.mobility import gyration_ellipse
from control.stiffness_analysis import ReachabilityMap


def joint_positions(lengths: Sequence[float], q: Sequence[float]) -> np.ndarray:
    """(N + 1, 2) positions of the base, every joint and the tip of a planar arm [m]."""
    phi = np.cumsum(q)
    steps = np.stack((np.asarray(lengths) * np.cos(phi), np.asarray(lengths) * np.sin(phi)), axis=1)
    return np.vstack((np.zeros(2), np.cumsum(steps, axis=0)))


def _draw_arm(ax, lengths, q) -> np.ndarray:
    pts = joint_positions(lengths, q)
    ax.plot(pts[:, 0], pts[:, 1], "-o", color="0.2", lw=3, ms=5, label="arm")
    return pts


def mobility_figure(lengths: Sequence[float], q: Sequence[float], W: np.ndarray) -> Figure:
    """The arm at q and its ellipse of gyration about the end-point, scaled to be visible.

    Ellipse radii are √(apparent mass) [√kg]; the figure scales them so that the longest is a
    quarter of the reach, and states the scale.
    """
    fig = Figure(figsize=(6, 6))
    ax = fig.add_subplot()
    pts = _draw_arm(ax, lengths, q)
    reach = float(np.sum(lengths))
    try:
        ell = gyration_ellipse(W)
    except ValueError:
        ell = None
    if ell is not None:
        r_max = float(np.max(np.linalg.norm(ell, axis=1)))
        s = 0.25 * reach / r_max
        ax.plot(pts[-1, 0] + s * ell[:, 0], pts[-1, 1] + s * ell[:, 1], color="tab:red",
                label=f"ellipse of gyration ({1 / s:.3g} √kg per m)")
    else:
        ax.text(pts[-1, 0], pts[-1, 1], "  W singular: ellipse unbounded", color="tab:red")
    ax.set_xlim(-1.1 * reach, 1.1 * reach)
    ax.set_ylim(-1.1 * reach, 1.1 * reach)
    ax.set_aspect("equal")
    ax.grid(True, alpha=0.3)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("End-point mobility W = J I⁻¹ J'")
    ax.legend(loc="lower left", fontsize=8)
    return fig


def reachability_figure(rmap: ReachabilityMap, lengths: Sequence[float], q: Sequence[float],
                        title: str) -> Figure:
    """Where Kx is reachable: bi-articular region shaded, mono-articular residual contoured."""
    fig = Figure(figsize=(6.5, 6))
    ax = fig.add_subplot()
    X, Y = np.meshgrid(rmap.xs, rmap.ys)
    region = np.where(rmap.inside, np.where(rmap.biarticular, 2.0, 1.0), np.nan)
    ax.pcolormesh(X, Y, region, cmap="Blues", vmin=0.0, vmax=2.5, shading="nearest")
    if np.any(rmap.inside):
        res = np.where(rmap.inside, rmap.mono_residual, np.nan)
        cs = ax.contour(X, Y, res, levels=[0.02, 0.1, 0.3], colors="tab:orange", linewidths=1)
        ax.clabel(cs, fontsize=7, fmt="%.2f")
    _draw_arm(ax, lengths, q)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title, fontsize=9)
    ax.text(0.01, 0.01, "dark: reachable with bi-articular Kt; light: not reachable;\n"
            "orange: relative residual of mono-articular only (0 on the reachable curve)",
            transform=ax.transAxes, fontsize=7, va="bottom")
    return fig
