"""Matplotlib figures in the layout of the paper's Fig. 5 (a)-(k); imported only when plotting."""

from __future__ import annotations

import io
from pathlib import Path
from typing import TYPE_CHECKING

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

if TYPE_CHECKING:
    from visform.results import SimulationResult


def _colors(n: int) -> list:
    cmap = plt.get_cmap("tab10")
    return [cmap(i % 10) for i in range(n)]


def _robot_patch(ax, pose, color, size=0.12):
    x, y, th = pose
    pts = np.array([[1.0, 0.0], [-0.6, 0.5], [-0.6, -0.5]]) * size
    c, s = np.cos(th), np.sin(th)
    pts = pts @ np.array([[c, s], [-s, c]]) + [x, y]
    ax.add_patch(plt.Polygon(pts, closed=True, facecolor=color, edgecolor="k", lw=0.6, alpha=0.9, zorder=3))


def trajectories(res: "SimulationResult", snapshot_every_s: float = 2.0):
    """Fig. 5(a): paths in the plane, robots drawn every ``snapshot_every_s``, pairs linked."""
    fm = res.formation
    fig, ax = plt.subplots(figsize=(8, 5))
    cols = _colors(len(fm.names))
    for i, name in enumerate(fm.names):
        ax.plot(res.poses[:, i, 0], res.poses[:, i, 1], color=cols[i], lw=1.2, label=name)
    snaps = np.arange(0.0, res.t[-1] + 1e-9, snapshot_every_s)
    for ts in snaps:
        k = int(np.argmin(np.abs(res.t - ts)))
        for f, l in zip(fm.followers, fm.leaders_of_followers):
            a, b = res.poses[k, l], res.poses[k, f]
            ax.plot([a[0], b[0]], [a[1], b[1]], ":", color="0.4", lw=0.8)
        for i in range(len(fm.names)):
            _robot_patch(ax, res.poses[k, i], cols[i])
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"Trajectories, snapshots every {snapshot_every_s:g} s")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    return fig


def formation_error(res: "SimulationResult"):
    """Fig. 5(b): ``||r_ij - r_ij^d||`` per pair."""
    fig, ax = plt.subplots(figsize=(6, 3.5))
    err = res.formation_error()
    for j, pair in enumerate(res.formation.pair_names):
        ax.plot(res.t, err[:, j], label=pair)
    ax.set_xlabel("t (s)")
    ax.set_ylabel(r"$\|r_{ij} - r_{ij}^d\|$ (m)")
    ax.set_title("Formation error")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return fig


def lambda_hat(res: "SimulationResult"):
    """Fig. 5(c): the estimate of ``lambda = 1/h`` per pair, with the true value dashed."""
    fig, ax = plt.subplots(figsize=(6, 3.5))
    cols = _colors(len(res.formation.pair_names))
    for j, pair in enumerate(res.formation.pair_names):
        ax.plot(res.t, res.lam_hat[:, j], color=cols[j], label=rf"$\hat\lambda$ {pair}")
        ax.axhline(1.0 / res.formation.height[j], color=cols[j], ls="--", lw=0.8)
    ax.set_xlabel("t (s)")
    ax.set_ylabel(r"$\hat\lambda$ (1/m)")
    ax.set_title(r"Estimate of $\lambda = 1/h$ (dashed: true)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return fig


def image_errors(res: "SimulationResult"):
    """Fig. 5(d)-(k): e_p and e_q of every follower (blue) inside its funnel bounds (red)."""
    names = res.formation.follower_names
    nf = len(names)
    fig, axes = plt.subplots(2, nf, figsize=(3.2 * nf, 5), sharex=True, squeeze=False)
    for j, name in enumerate(names):
        for k, c in enumerate("pq"):
            ax = axes[k, j]
            ax.plot(res.t, res.e[:, j, k], color="tab:blue", lw=1.2)
            ax.plot(res.t, res.upper[:, j, k], color="tab:red", lw=1.0)
            ax.plot(res.t, res.lower[:, j, k], color="tab:red", lw=1.0)
            ax.set_title(f"$e^{c}_{{{name}}}$", fontsize=10)
            ax.grid(alpha=0.3)
            if k == 1:
                ax.set_xlabel("t (s)")
    fig.suptitle("Normalized image errors (blue) and funnel bounds (red)")
    fig.tight_layout()
    return fig


FIGURES = {
    "fig_trajectories": trajectories,
    "fig_formation_error": formation_error,
    "fig_lambda_hat": lambda_hat,
    "fig_image_errors": image_errors,
}


def save_all(res: "SimulationResult", out_dir: Path) -> dict[str, Path]:
    """Render every figure to ``out_dir/NAME.png`` (atomically); returns the paths by name."""
    from visform.results import atomic_write

    paths = {}
    for name, make in FIGURES.items():
        fig = make(res)
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=120, bbox_inches="tight")
        plt.close(fig)
        paths[name] = Path(out_dir) / f"{name}.png"
        atomic_write(paths[name], buf.getvalue())
    return paths
