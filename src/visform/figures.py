"""Matplotlib figures of a run, for a control engineer to read at their natural size; imported only when plotting.

Image errors are in pixels, one panel per follower in a grid that wraps, each inside the law's
funnel and the paper's (16)-(19), the first sample outside the law's funnel marked. Legends
sit outside the data. :func:`save_all` writes every figure that the result has the data for.
"""

from __future__ import annotations

import io
import math
from pathlib import Path
from typing import Any, Protocol

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Polygon, Rectangle  # noqa: E402

from visform.files import atomic_write  # noqa: E402
from visform.formation import Formation  # noqa: E402
from visform.funnel import funnel_ratio as _funnel_ratio  # noqa: E402
from visform.geometry import Array  # noqa: E402


class Run(Protocol):
    """What a figure reads of a run (:class:`visform.results.SimulationResult` is one): its arrays at the output
    times, shapes as there (T samples, N robots, F followers); the sampled run's ``z``, ``valid``, ``cmd_raw``
    (None in a continuous one) and the paper's funnel where the law uses another (else None)."""

    formation: Formation
    t: Array  # (T,)
    poses: Array  # (T, N, 3)
    s: Array  # (T, F, 2)
    e: Array  # (T, F, 2)
    lower: Array  # (T, F, 2)
    upper: Array
    lam_hat: Array  # (T, F)
    v: Array  # (T, N)
    omega: Array
    paper_lower: Array | None
    paper_upper: Array | None
    z: Array | None
    valid: Array | None
    cmd_raw: Array | None

    def formation_error(self) -> Array: ...

NCOLS = 4  # panels per row of a per-follower grid
VIOLATION = "#d62728"


def _colors(n: int) -> list:
    cmap = plt.get_cmap("tab10")
    return [cmap(i % 10) for i in range(n)]


def _grid(n: int, cell_w: float = 3.6, cell_h: float = 3.2, rows_per_cell: int = 1):
    """A figure of ``n`` cells in rows of at most :data:`NCOLS`; returns (fig, list of per-cell axes lists)."""
    ncols = min(NCOLS, n)
    nrows = -(-n // ncols)
    fig = plt.figure(figsize=(cell_w * ncols, cell_h * nrows + 0.9), layout="constrained")
    subs = np.atleast_1d(fig.subfigures(nrows, ncols, squeeze=False).ravel())
    cells = []
    for k, sf in enumerate(subs):
        if k >= n:
            sf.set_visible(False)
            continue
        axes = sf.subplots(rows_per_cell, 1, sharex=True, squeeze=False)[:, 0]
        cells.append((sf, list(axes)))
    return fig, cells


def _robot_patch(ax, pose, color, size=0.12):
    x, y, th = pose
    pts = np.array([[1.0, 0.0], [-0.6, 0.5], [-0.6, -0.5]]) * size
    c, s = np.cos(th), np.sin(th)
    pts = pts @ np.array([[c, s], [-s, c]]) + [x, y]
    ax.add_patch(Polygon(pts, closed=True, facecolor=color, edgecolor="k", lw=0.6, alpha=0.9, zorder=3))


def legend_right(fig_or_ax, handles=None, labels=None, **kw):
    """A legend outside the data, to the right (figure legends need a constrained layout)."""
    if handles is None:
        axes = fig_or_ax.axes if hasattr(fig_or_ax, "get_layout_engine") else [fig_or_ax]
        handles, labels = axes[0].get_legend_handles_labels()
    if hasattr(fig_or_ax, "get_layout_engine"):
        return fig_or_ax.legend(handles, labels, loc="outside right upper", fontsize=8, **kw)
    return fig_or_ax.legend(handles, labels, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0,
                            fontsize=8, **kw)


def snapshot_period(duration: float) -> float:
    """Seconds between robot snapshots: 2 s as in Fig. 5(a) up to 10 s runs, then about eight snapshots."""
    if duration <= 10.0:
        return 2.0
    return float(max(1, round(duration / 8.0)))


def trajectories(res: Run, snapshot_every_s: float | None = None):
    """Fig. 5(a): paths in the plane, robots drawn every ``snapshot_every_s``, pairs linked."""
    fm = res.formation
    every = snapshot_every_s or snapshot_period(float(res.t[-1] - res.t[0]))
    fig, ax = plt.subplots(figsize=(9, 5.5), layout="constrained")
    cols = _colors(len(fm.names))
    for i, name in enumerate(fm.names):
        ax.plot(res.poses[:, i, 0], res.poses[:, i, 1], color=cols[i], lw=1.2, label=name)
    for ts in np.arange(0.0, res.t[-1] + 1e-9, every):
        k = int(np.argmin(np.abs(res.t - ts)))
        for f, l in zip(fm.followers, fm.leaders_of_followers):
            a, b = res.poses[k, l], res.poses[k, f]
            ax.plot([a[0], b[0]], [a[1], b[1]], ":", color="0.4", lw=0.8)
        for i in range(len(fm.names)):
            _robot_patch(ax, res.poses[k, i], cols[i])
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"Trajectories, snapshots every {every:g} s (dotted: leader-follower pairs)")
    ax.grid(alpha=0.3)
    legend_right(fig)
    return fig


def formation_error(res: Run):
    """Fig. 5(b): ``||r_ij - r_ij^d||`` per pair."""
    fig, ax = plt.subplots(figsize=(9, 3.8), layout="constrained")
    err = res.formation_error()
    for j, pair in enumerate(res.formation.pair_names):
        ax.plot(res.t, err[:, j], label=pair, color=_colors(len(res.formation.pair_names))[j])
    ax.set_xlabel("t (s)")
    ax.set_ylabel(r"$\|r_{ij} - r_{ij}^d\|$ (m)")
    ax.set_title("Formation error")
    ax.grid(alpha=0.3)
    legend_right(fig)
    return fig


def lambda_hat(res: Run):
    """Fig. 5(c): the estimate of ``lambda = 1/h`` per follower, the true value and the projection bounds."""
    fm = res.formation
    p = fm.params
    fig, cells = _grid(len(fm.follower_names), cell_h=2.6)
    for j, (_, (ax,)) in enumerate(cells):
        sign = float(np.asarray(p.h_sign)[j])
        lo, hi = sorted((sign * float(np.asarray(p.lam_lo)[j]), sign * float(np.asarray(p.lam_hi)[j])))
        ax.axhspan(lo, hi, color="0.92", zorder=0)
        ax.axhline(lo, color="0.5", lw=0.8, ls="-.")
        ax.axhline(hi, color="0.5", lw=0.8, ls="-.")
        ax.plot(res.t, res.lam_hat[:, j], color="tab:blue", lw=1.3)
        ax.axhline(1.0 / fm.height[j], color="k", ls="--", lw=1.0)
        ax.set_title(f"{fm.pair_names[j]}: h = {fm.height[j]:g} m", fontsize=9)
        ax.set_xlabel("t (s)", fontsize=8)
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=8)
        pad = 0.05 * (hi - lo)
        ax.set_ylim(lo - pad, hi + pad)
    handles = [Line2D([], [], color="tab:blue", lw=1.3), Line2D([], [], color="k", ls="--"),
               Line2D([], [], color="0.5", ls="-.")]
    fig.legend(handles, [r"estimate $\hat\lambda$", r"true $1/h$", r"bounds sgn(h) [1/h_max, 1/h_min]"],
               loc="outside lower center", ncols=3, fontsize=9)
    fig.suptitle(r"Estimate of $\lambda = 1/h$ (1/m)")
    return fig


def violations(res: Run) -> tuple:
    """Funnel ratio of the law's funnel per coordinate (T, F, 2) and each follower's first sample at or above 1
    (index, or -1 when it never leaves)."""
    ratio = _funnel_ratio(res.e, res.lower, res.upper)
    out = ratio.max(axis=-1) >= 1.0
    first = np.where(out.any(axis=0), out.argmax(axis=0), -1)
    return ratio, first


def _symlog_ticks(ax, lin: float) -> None:
    """Ticks of a symmetric-log axis at 0 and at the decades outside its linear part ``(-lin, lin)`` (matplotlib's
    own put +-1 inside it too, where their labels overlapped)."""
    from matplotlib.ticker import FixedLocator

    lo, hi = ax.get_ylim()
    top = max(abs(lo), abs(hi), lin)
    decades = [10.0 ** k for k in range(math.ceil(math.log10(lin)), math.floor(math.log10(top)) + 1)]
    ax.yaxis.set_major_locator(FixedLocator(sorted([-d for d in decades] + [0.0] + decades)))


def image_errors(res: Run):
    """Fig. 5(d)-(k) in pixels: ``f e_p`` and ``f e_q`` of each follower inside the law's funnel and the paper's.

    Symmetric-log vertical axis, linear within two steady-state half-widths, so that both the
    start and a violation of a 5 px funnel read at once. Samples outside the law's funnel are
    shaded; the first is marked with its time and ratio.
    """
    fm = res.formation
    f = np.asarray(fm.camera.focal, float)
    e, lo, hi = res.e * f, res.lower * f, res.upper * f
    pl, pu = res.paper_lower, res.paper_upper  # both or neither
    paper = pl is not None and pu is not None and not (np.allclose(pl, res.lower) and np.allclose(pu, res.upper))
    if paper:
        plo, phi = res.paper_lower * f, res.paper_upper * f
    ratio, first = violations(res)
    lin = 2.0 * float(np.max(np.asarray(fm.params.rho_inf) * f))
    fig, cells = _grid(len(fm.follower_names), cell_w=3.7, cell_h=3.9, rows_per_cell=2)
    for j, (sf, axes) in enumerate(cells):
        name = fm.follower_names[j]
        for k, (ax, c) in enumerate(zip(axes, "pq")):
            ax.plot(res.t, hi[:, j, k], color="tab:red", lw=1.0)
            ax.plot(res.t, lo[:, j, k], color="tab:red", lw=1.0)
            if paper:
                ax.plot(res.t, phi[:, j, k], color="tab:purple", lw=0.9, ls="--")
                ax.plot(res.t, plo[:, j, k], color="tab:purple", lw=0.9, ls="--")
            ax.plot(res.t, e[:, j, k], color="tab:blue", lw=1.1)
            bad = ratio[:, j, k] >= 1.0
            if bad.any():
                ax.fill_between(res.t, 0, 1, where=bad, color=VIOLATION, alpha=0.18, lw=0,
                                transform=ax.get_xaxis_transform())
            ax.set_yscale("symlog", linthresh=lin)
            _symlog_ticks(ax, lin)
            ax.set_ylabel(f"{'m' if c == 'p' else 'n'} error (px)", fontsize=8)
            ax.grid(alpha=0.3)
            ax.tick_params(labelsize=7)
        i = int(first[j])
        title = f"{name} (leader {fm.names[fm.leaders_of_followers[j]]})"
        if i >= 0:
            k = int(np.argmax(ratio[i, j]))
            for ax in axes:
                ax.axvline(res.t[i], color=VIOLATION, lw=1.0, ls=":")
            axes[k].plot(res.t[i], e[i, j, k], "o", ms=7, mfc="none", mec=VIOLATION, mew=1.8)
            sf.suptitle(f"{title}\nleaves its funnel at t = {res.t[i]:.2f} s (max ratio {ratio[:, j].max():.3f})",
                        fontsize=9, color=VIOLATION, fontweight="bold")
        else:
            sf.suptitle(f"{title}\ninside its funnel (max ratio {ratio[:, j].max():.3f})", fontsize=9)
        axes[-1].set_xlabel("t (s)", fontsize=8)
    handles = [Line2D([], [], color="tab:blue"), Line2D([], [], color="tab:red")]
    labels = ["image error (true)", "law's funnel"]
    if paper:
        handles.append(Line2D([], [], color="tab:purple", ls="--"))
        labels.append("paper's funnel (16)-(19)")
    handles += [Rectangle((0, 0), 1, 1, color=VIOLATION, alpha=0.18),
                Line2D([], [], marker="o", ls=":", color=VIOLATION, mfc="none")]
    labels += ["outside the law's funnel", "first violation"]
    fig.legend(handles, labels, loc="outside lower center", ncols=len(labels), fontsize=9)
    fig.suptitle(f"Image errors in pixels, per follower (top: m = f_x e_p, bottom: n = f_y e_q; "
                 f"symmetric log axis, linear within ±{lin:g} px)")
    return fig


def funnel_ratio(res: Run):
    """Every follower's funnel ratio (the larger of p and q, against the law's funnel) on one plot; 1 is the edge."""
    fm = res.formation
    ratio, first = violations(res)
    r = ratio.max(axis=-1)
    fig, ax = plt.subplots(figsize=(10, 4.2), layout="constrained")
    cols = _colors(len(fm.follower_names))
    for j, name in enumerate(fm.follower_names):
        ax.plot(res.t, r[:, j], color=cols[j], lw=1.1, label=f"{name} (max {r[:, j].max():.2f})")
        if first[j] >= 0:
            ax.plot(res.t[first[j]], r[first[j], j], "o", ms=7, mfc="none", mec=cols[j], mew=1.8)
    ax.axhline(1.0, color="k", lw=1.4)
    ax.annotate("funnel edge", (res.t[-1], 1.0), xytext=(-4, 3), textcoords="offset points", ha="right",
                fontsize=8)
    if np.nanmax(r) > 5.0:
        ax.set_yscale("log")
    else:
        ax.set_ylim(0, max(1.2, 1.05 * float(np.nanmax(r))))
    ax.set_xlabel("t (s)")
    ax.set_ylabel("funnel ratio")
    ax.set_title("Funnel ratio e / bound of every follower (circles: first sample outside)")
    ax.grid(alpha=0.3)
    legend_right(fig)
    return fig


def _limit(limits: Any, key: str) -> float | None:
    if limits is None:
        return None
    v = limits.get(key) if isinstance(limits, dict) else getattr(limits, key, None)
    return None if v is None else float(v)


def commands(res: Run, limits: Any = None):
    """Every robot's ``v`` and ``omega`` against the actuator limits (``limits``: an object or a dict with
    ``v_max``, ``omega_max``, e.g. ``scenario.spec.limits``); the law's command before saturation dotted
    where the result has it (``cmd_raw``)."""
    fm = res.formation
    fig, axes = plt.subplots(2, 1, figsize=(10, 5.6), sharex=True, layout="constrained")
    cols = _colors(len(fm.names))
    raw = getattr(res, "cmd_raw", None)
    fidx = {int(i): j for j, i in enumerate(fm.followers)}
    for ax, sig, key, unit, k in ((axes[0], res.v, "v_max", "m/s", 0), (axes[1], res.omega, "omega_max", "rad/s", 1)):
        for i, name in enumerate(fm.names):
            driven = i not in fidx
            ax.plot(res.t, sig[:, i], color=cols[i], lw=1.0 if not driven else 1.6, ls="--" if driven else "-",
                    label=f"{name}{' (driven)' if driven else ''}")
            if raw is not None and not driven:
                ax.plot(res.t, np.asarray(raw)[:, fidx[i], k], color=cols[i], lw=0.7, ls=":")
        lim = _limit(limits, key)
        if lim is not None:
            for s in (-1, 1):
                ax.axhline(s * lim, color="k", lw=1.3, ls=(0, (5, 2)))
            ax.annotate(f"limit ±{lim:g} {unit}", (res.t[0], lim), xytext=(2, 3), textcoords="offset points",
                        fontsize=8)
        ax.set_ylabel(f"{'v' if k == 0 else 'omega'} ({unit})")
        ax.grid(alpha=0.3)
    axes[1].set_xlabel("t (s)")
    extra = "; dotted: before saturation" if raw is not None else ""
    axes[0].set_title(("Commands against their limits" if limits is not None else "Commands (no limits given)")
                      + extra)
    legend_right(fig)
    return fig


def measured(res: Run):
    """The measured pixel the controller used against the true one, per follower (needs ``res.z``):
    top the pixel coordinates, bottom measured - true (noise, quantization, latency); lost frames shaded."""
    z = getattr(res, "z", None)
    if z is None:
        raise ValueError("this result has no measured feature (z): a sampled run records it")
    fm = res.formation
    cam = fm.camera
    f = np.asarray(cam.focal, float)
    c = np.array([cam.cx, cam.cy], float)
    z = np.asarray(z, float)
    valid = getattr(res, "valid", None)
    valid = np.asarray(np.isfinite(z).all(-1) if valid is None else valid, bool)
    true_px, meas_px = res.s * f + c, z * f + c
    fig, cells = _grid(len(fm.follower_names), cell_w=3.7, cell_h=3.9, rows_per_cell=2)
    for j, (sf, (a1, a2)) in enumerate(cells):
        lost = ~valid[:, j]
        for k, col in enumerate(("tab:blue", "tab:orange")):  # m, n
            a1.plot(res.t, true_px[:, j, k], color=col, lw=1.0)
            a1.plot(res.t, meas_px[:, j, k], ".", color=col, ms=1.5, alpha=0.6)
            a2.plot(res.t, meas_px[:, j, k] - true_px[:, j, k], ".", color=col, ms=1.5)
        for ax in (a1, a2):
            if lost.any():
                ax.fill_between(res.t, 0, 1, where=lost, color="0.5", alpha=0.3, lw=0,
                                transform=ax.get_xaxis_transform())
            ax.grid(alpha=0.3)
            ax.tick_params(labelsize=7)
        d = np.abs(meas_px[:, j] - true_px[:, j])
        d = d[np.isfinite(d)]
        if d.size:  # the start's transient aside: the noise and the latency's lag are what this panel is for
            lim = max(2.0, 1.5 * float(np.percentile(d, 99)))
            a2.set_ylim(-lim, lim)
        a1.set_ylabel("pixel", fontsize=8)
        a2.set_ylabel("measured - true (px)", fontsize=8)
        a2.set_xlabel("t (s)", fontsize=8)
        sf.suptitle(f"{fm.follower_names[j]}: {int(lost.sum())} lost samples", fontsize=9)
    handles = [Line2D([], [], color="tab:blue"), Line2D([], [], color="tab:orange"),
               Line2D([], [], marker=".", ls="", color="k"), Rectangle((0, 0), 1, 1, color="0.5", alpha=0.3)]
    fig.legend(handles, ["m (true)", "n (true)", "measured", "lost"], loc="outside lower center", ncols=4, fontsize=9)
    fig.suptitle("Measured pixel (as the controller used it) against the true one")
    return fig


FIGURES = {
    "fig_trajectories": trajectories,
    "fig_formation_error": formation_error,
    "fig_lambda_hat": lambda_hat,
    "fig_image_errors": image_errors,
    "fig_funnel_ratio": funnel_ratio,
    "fig_commands": commands,
    "fig_measured": measured,
}


def available(res: Run) -> list[str]:
    """The figures this result has the data for (``fig_measured`` needs ``res.z``)."""
    return [n for n in FIGURES if n != "fig_measured" or getattr(res, "z", None) is not None]


def render(fig, dpi: int = 100) -> bytes:
    """A figure as PNG bytes (the figure is closed)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    plt.close(fig)
    return buf.getvalue()


def save_all(res: Run, out_dir: Path, limits: Any = None) -> dict[str, Path]:
    """Render every available figure to ``out_dir/NAME.png`` (atomically); returns the paths by name.

    ``limits`` (``v_max``, ``omega_max``: an object such as ``scenario.spec.limits``, or a dict) are drawn
    on the commands; without them, ``res.limits`` where the result carries it.
    """
    limits = limits if limits is not None else getattr(res, "limits", None)
    paths = {}
    for name in available(res):
        make = FIGURES[name]
        fig = make(res, limits) if name == "fig_commands" else make(res)
        paths[name] = Path(out_dir) / f"{name}.png"
        atomic_write(paths[name], render(fig))
    return paths
