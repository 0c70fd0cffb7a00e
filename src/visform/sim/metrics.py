"""What is measured on a run, one output sample at a time: one accumulator for every engine.

:func:`accumulate_k` takes one follower's true relative pose and command at an output sample;
the simulators call it as they go (the sweep engine keeps no time series) and
:meth:`visform.results.SimulationResult.metrics` calls it on stored arrays, in the same order on
the same numbers, so a sweep row and ``visform run`` of it give the same metrics, bit for bit.

Definitions (README, 'Metrics'): ``max_funnel_ratio`` is the largest ``e_k / upper_k`` (``e_k >= 0``)
or ``e_k / lower_k`` over samples and coordinates, on the law's funnel (below 1: inside);
``max_paper_funnel_ratio`` the same on the paper's (16)-(19); ``steady_state_error_px`` the mean pixel
error over the last 10 % of the run; ``settling_time_s`` the first sample time after which the pixel
error stays at or below ``2 rho_inf_px``; ``lost_at_s`` the first sample time from which the ball
never comes back into view (None: in view at the end). A follower whose ball is lost for good has
no steady state: its steady-state error, settling time and final formation error are None.

Frame counts (sampled runs; the law ``certified`` alone has the last four): ``uncertified_frames``, every frame
from the first command on without a certificate; ``unmeasured_frames``, those before the first valid measurement
(included in ``uncertified_frames``); ``inconsistent_frames``; ``certified_from_s``, the frame time ``k T`` from
which every later frame was certified (None when the last frame was not).

Chatter (sampled runs, every frame's command against the one before it, from rest at the first;
:func:`visform.sim.engine.count_change_k`): ``rate_limited_fraction``, the fraction of frames whose command changed by
a rate limit (``|dv| >= a_max T (1 - 1e-9)`` or ``|domega| >= alpha_max T (1 - 1e-9)``; None where neither limit is
declared); ``rms_dv_per_frame`` and ``rms_domega_per_frame``, the RMS change of v (m/s) and omega (rad/s) per frame.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from visform import funnel
from visform.camera import feature_k, visible_k
from visform.control.loop import law_funnel_d, paper_funnel_d
from visform.control.ppc import decay_k
from visform.control.records import law_names
from visform.geometry import Array
from visform.jit import kernel

CERTIFYING = law_names(certifies=True)  # the laws whose frames carry a certificate (control.records.LAW_INFO)

ACC = np.dtype([
    ("fov_violated", "?"), ("max_ratio", "f8"), ("max_paper_ratio", "f8"), ("steady_sum", "f8"),
    ("n_tail", "i8"), ("max_err", "f8"), ("last_above", "i8"), ("lam_final", "f8"), ("ferr_final", "f8"),
    ("clamped_samples", "i8"), ("peak_v", "f8"), ("peak_w", "f8"), ("last_seen", "i8"), ("samples", "i8"),
], align=True)


@kernel
def nanmax_k(a: float, b: float) -> float:
    """The larger of two numbers, NaN if either is NaN (a NaN metric stays visible)."""
    if math.isnan(a) or math.isnan(b):
        return math.nan
    return a if a >= b else b


@kernel
def reset_k(acc) -> None:
    acc["fov_violated"] = False
    acc["max_ratio"] = acc["max_paper_ratio"] = acc["max_err"] = -math.inf
    acc["steady_sum"] = 0.0
    acc["n_tail"] = 0
    acc["last_above"] = -1
    acc["lam_final"] = acc["ferr_final"] = math.nan
    acc["clamped_samples"] = 0
    acc["peak_v"] = acc["peak_w"] = 0.0
    acc["last_seen"] = -1
    acc["samples"] = 0


class Sample(NamedTuple):
    """One follower at one output sample, as :func:`accumulate_k` measures it."""

    x_lf: float  # the true relative position of its leader
    y_lf: float
    v: float  # the held command
    omega: float
    clamped: bool  # the law's error was outside its funnel at the last frame
    lam_hat: float  # the law's estimate of 1/h
    tail: bool  # a sample of the steady state (the last 10 %)
    last: bool  # the run's last sample


class Series(NamedTuple):
    """A run's stored output samples, for :func:`accumulate_series_k`."""

    t: Array  # (T,)
    rel: Array  # (T, F, 2+) the true relative poses
    v: Array  # (T, F) the followers' held commands
    omega: Array
    clamped: Array  # (T, F) bool
    lam_hat: Array  # (T, F)
    tail: Array  # (T,) bool: the steady state's samples (tail_mask)


@kernel(inline=True)
def accumulate_k(acc, prm, h: float, d0: float, d1: float, smp, fx: float, fy: float, fov) -> None:
    """One output sample of one follower (a :class:`Sample`: true relative position, the held command, ...);
    ``d0, d1`` the funnel's decay factors at the sample's time (:func:`visform.control.ppc.decay_k`)."""
    x_lf, y_lf = smp.x_lf, smp.y_lf
    k = acc["samples"]
    acc["samples"] = k + 1
    p, q = feature_k(x_lf, y_lf, h)
    if visible_k(x_lf, p, q, fov[0, 0], fov[0, 1], fov[1, 0], fov[1, 1]):
        acc["last_seen"] = k
    else:
        acc["fov_violated"] = True
    e0 = p - prm["s_star"][0]
    e1 = q - prm["s_star"][1]
    lo0, lo1, hi0, hi1 = law_funnel_d(prm, d0, d1)
    acc["max_ratio"] = nanmax_k(acc["max_ratio"], nanmax_k(funnel.ratio_k(e0, lo0, hi0), funnel.ratio_k(e1, lo1, hi1)))
    plo0, plo1, phi0, phi1 = paper_funnel_d(prm, d0, d1)
    acc["max_paper_ratio"] = nanmax_k(acc["max_paper_ratio"],
                                      nanmax_k(funnel.ratio_k(e0, plo0, phi0), funnel.ratio_k(e1, plo1, phi1)))
    err = math.sqrt((e0 * fx) * (e0 * fx) + (e1 * fy) * (e1 * fy))
    acc["max_err"] = nanmax_k(acc["max_err"], err)
    if smp.tail:
        acc["steady_sum"] += err
        acc["n_tail"] += 1
    if not err <= 2.0 * max(prm["rho_inf"][0] * fx, prm["rho_inf"][1] * fy):
        acc["last_above"] = k
    if smp.clamped:
        acc["clamped_samples"] += 1
    acc["peak_v"] = nanmax_k(acc["peak_v"], abs(smp.v))
    acc["peak_w"] = nanmax_k(acc["peak_w"], abs(smp.omega))
    if smp.last:
        acc["lam_final"] = smp.lam_hat
        xd = h / prm["s_star"][1]  # camera.desired_position
        dx = x_lf - xd
        dy = y_lf + prm["s_star"][0] * xd
        acc["ferr_final"] = math.sqrt(dx * dx + dy * dy)


@kernel
def accumulate_series_k(acc, prm, h, series, fx: float, fy: float, fov) -> None:
    """:func:`accumulate_k` over a run's stored samples (a :class:`Series`), every follower."""
    sr = series
    n = sr.t.shape[0]
    for j in range(prm.shape[0]):
        reset_k(acc[j])
        for i in range(n):
            d0, d1 = decay_k(prm[j], sr.t[i])
            smp = Sample(sr.rel[i, j, 0], sr.rel[i, j, 1], sr.v[i, j], sr.omega[i, j], sr.clamped[i, j],
                         sr.lam_hat[i, j], sr.tail[i], i == n - 1)
            accumulate_k(acc[j], prm[j], h[j], d0, d1, smp, fx, fy, fov)


def tail_mask(t: np.ndarray) -> np.ndarray:
    """The output samples of the last 10 % of the run (the steady state)."""
    return t >= t[-1] - 0.1 * (t[-1] - t[0]) - 1e-12


def follower_rows(acc: np.ndarray, t: np.ndarray, names: list[str], leaders: list[str], laws: list[str],
                  lam_true: np.ndarray, counters: dict | None) -> dict[str, dict]:
    """metrics.json's ``followers`` from the accumulators (F,) of a run with output times ``t``."""
    c = counters or {}
    frames = c.get("frames", 0)
    out = {}
    for j, name in enumerate(names):
        a = acc[j]
        n = int(a["samples"])
        seen = int(a["last_seen"])
        lost = seen < n - 1  # out of view at the end: lost for good from the sample after the last in view
        last_above = int(a["last_above"])
        settle = None
        if not lost:
            if last_above < 0:
                settle = float(t[0])
            elif last_above < n - 1:
                settle = float(t[last_above + 1])
        row = {
            "leader": leaders[j],
            "fov_violated": bool(a["fov_violated"]),
            "law": laws[j],
            "max_funnel_ratio": _finite(a["max_ratio"]),
            "max_paper_funnel_ratio": _finite(a["max_paper_ratio"]),
            "steady_state_error_px": None if lost else _finite(a["steady_sum"] / max(int(a["n_tail"]), 1)),
            "settling_time_s": settle,
            "max_error_px": _finite(a["max_err"]),
            "lambda_hat_final": _finite(a["lam_final"]),
            "lambda_true": float(lam_true[j]),
            "formation_error_final_m": None if lost else _finite(a["ferr_final"]),
            "lost_at_s": float(t[seen + 1]) if lost else None,
            "funnel_clamped_samples": int(a["clamped_samples"]),
            "funnel_clamped_frames": int(c["clamped"][j]) if frames else 0,
            "lost_frames": int(c["lost"][j]) if frames else 0,
            "uncertified_frames": int(c["uncertified"][j]) if frames else 0,
            "inconsistent_frames": int(c["inconsistent"][j]) if frames else 0,
            # the certified law: frames before its first valid measurement (counted in uncertified_frames too), and
            # the time from which every later frame was certified (None: the last frame was not, or another law)
            "unmeasured_frames": int(c["unmeasured"][j]) if frames else 0,
            "certified_from_s": _finite(c["certified_from_s"][j]) if frames and laws[j] in CERTIFYING else None,
            "saturated_fraction": float(c["saturated"][j] / frames) if frames else 0.0,
            "peak_abs_v": _finite(a["peak_v"]),
            "peak_abs_omega": _finite(a["peak_w"]),
            **_chatter(c, j, frames),
        }
        for key in ("wrong_target", "ambiguous", "occluded"):  # rendered and MuJoCo sources: the detector's truth
            if key in c:
                row[f"{key}_frames"] = int(c[key][j])
        out[name] = row
    return out


def _chatter(c: dict, j: int, frames: int) -> dict:
    """Follower ``j``'s chatter from a sampled run's frame counts: the fraction of frames whose command changed by a
    rate limit (None where it declares none), the RMS change of v and of omega from one frame to the next (None in
    a run without frames: continuous)."""
    if not frames or "rate_limited" not in c:
        return {"rate_limited_fraction": None, "rms_dv_per_frame": None, "rms_domega_per_frame": None}
    return {"rate_limited_fraction": float(c["rate_limited"][j] / frames) if c["rate_limits"][j] else None,
            "rms_dv_per_frame": _finite(math.sqrt(c["dv_sq"][j] / frames)),
            "rms_domega_per_frame": _finite(math.sqrt(c["domega_sq"][j] / frames))}


def _finite(x: float) -> float | None:
    """A metric as a JSON number; None where it is not finite (JSON has no NaN or infinity)."""
    x = float(x)
    return x if math.isfinite(x) else None
