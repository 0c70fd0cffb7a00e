"""The offline certificate (``visform certify``): does the certified law keep every frame certified for the
bounds a scenario declares? Derived in docs/certified.md, section 4.

For one follower, from its :data:`~visform.control.records.PARAMS` record and its true start feature:

1. the frames before the first measurement arrives (``latency`` of them, zero command): the true feature,
   carried by (C2) with the leader's drift alone, keeps the start condition of (C3);
2. the first measured frame: the box of the first measurement (``s(0) +- 2 n`` holds every box the detector
   can give) carried through those frames is certified;
3. later frames until the funnel has reached its floor (at most MAX_CHECKED_FRAMES of them, evenly spaced),
   and one on the floor: for a grid of box positions
   covering the region where the start condition holds (the box as wide as a measurement carried through the
   latency with full-speed commands) and for the extreme last commands (the rate limits), a certified command
   exists (:func:`visform.control.certified.certify_k`, the law's own kernel).

Step 3 is a grid, not a proof over the continuum: the 10,000-run sweep of docs/certified.md tests it.
The analysis then names the declared bounds whose relaxation alone would make it hold, and the largest frame
period and latency at which it would.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from visform.control.certified import (
    TRUST,
    certify_k,
    frame_reach_k,
    lag_splits_k,
    propagate_box_k,
    rates_k,
    start_ok_k,
    velocity_bounds_k,
)
from visform.control.loop import initial_state
from visform.control.ppc import decay_k
from visform.control.sampled import sampled_funnel_d
from visform.jit import kernel

GRID = 7  # box positions per coordinate
FLOOR_TOL = 0.01  # the funnel is "on its floor" once within 1 % of rho_inf
MAX_CHECKED_FRAMES = 5000  # frames of step 3 checked (evenly spaced, the last on the floor always)
# why a check failed (the first failing frame's)
OK, BEFORE_FIRST, FIRST_FRAME, NARROW, NO_COMMAND = range(5)
REASONS = {
    OK: "",
    BEFORE_FIRST: "before the first measurement arrives (latency), the leader's drift alone leaves the funnel",
    FIRST_FRAME: "the first measurement's box, carried through the latency, leaves no certified command",
    NARROW: "the funnel is narrower than the uncertainty (measurement box carried through the latency, plus one "
            "frame's worst case)",
    NO_COMMAND: "no command within the limits keeps the worst case of the next frame inside the funnel",
}


@kernel
def _set_box(st, c0: float, c1: float, w0: float, w1: float) -> None:
    st["box"][0, 0], st["box"][0, 1] = c0 - w0, c0 + w0
    st["box"][1, 0], st["box"][1, 1] = c1 - w1, c1 + w1


@kernel
def _frame_start_ok(prm, st, t: float, v: float, w: float, held: bool) -> bool:
    """The start condition of (C3) for the box in ``st`` at ``t``, the last command and velocity ``(v, omega)``:
    with ``held``, that command is held over the frame (before the first measurement); else the frame's command
    is any in the limits' box, as :func:`visform.control.certified.certify_k` takes it."""
    T = prm["frame_period"]
    if held:
        vm, wm, dv, dw = abs(v), abs(w), 0.0, 0.0
    else:  # the smallest trust region certify_k tries: the region where some command may be certified
        ok, _, _, _, _, vm, wm, dv, dw = velocity_bounds_k(prm, v, w, v, w, TRUST[len(TRUST) - 1])
        if not ok:
            ok, _, _, _, _, vm, wm, dv, dw = velocity_bounds_k(prm, v, w, v, w, 1.0)
    ok, _, _, _, _, R0, R1 = frame_reach_k(prm, st["box"], v, w, vm, wm, dv, dw, lag_splits_k(prm))
    if not ok:
        return False
    d0, d1 = decay_k(prm, t + T)
    lo0, lo1, hi0, hi1 = sampled_funnel_d(prm, d0, d1)
    return start_ok_k(prm, st["box"], R0, R1, lo0, lo1, hi0, hi1)


@kernel
def _certified_at(prm, st, t: float, v_prev: float, w_prev: float) -> bool:
    st["ua"][0], st["ua"][1] = v_prev, w_prev
    st["cmd"][0], st["cmd"][1] = v_prev, w_prev
    _, _, flags = certify_k(prm, st, t, v_prev, w_prev)
    return flags == 0


OUTSIDE, FEASIBLE, INFEASIBLE = range(3)


@kernel
def _point_k(prm, st, t: float, c0: float, c1: float, w0: float, w1: float, vp: float, wp: float) -> int:
    """A box centred at ``(c0, c1)``, half-widths ``(w0, w1)``, at ``t`` after the command ``(vp, wp)``: OUTSIDE the
    region where the start condition holds, else FEASIBLE or INFEASIBLE (a certified command exists or not)."""
    _set_box(st, c0, c1, w0, w1)
    if not _frame_start_ok(prm, st, t, vp, wp, False):
        return OUTSIDE
    return FEASIBLE if _certified_at(prm, st, t, vp, wp) else INFEASIBLE


@kernel
def check_k(prm, st, s0: float, s1: float, n_check: int) -> tuple[int, int]:
    """The checks of the module docstring for frames ``0 .. n_check - 1``: ``(first failing frame, reason)``,
    ``(-1, OK)`` when all hold. ``st`` is a state record used as scratch."""
    T = prm["frame_period"]
    L = st["hist"].shape[0] - 1
    n0, n1 = prm["noise_bound"][0], prm["noise_bound"][1]
    # 1. before the first measurement: the true feature, zero command
    _set_box(st, s0, s1, 0.0, 0.0)
    for k in range(min(L, n_check)):
        if not _frame_start_ok(prm, st, k * T, 0.0, 0.0, True):
            return k, BEFORE_FIRST
        propagate_box_k(prm, st["box"], 0.0, 0.0, 0.0, 0.0)
    if L >= n_check:
        return -1, OK
    # 2. the first measured frame
    _set_box(st, s0, s1, 2 * n0, 2 * n1)
    for _ in range(L):
        if not propagate_box_k(prm, st["box"], 0.0, 0.0, 0.0, 0.0):
            return L, FIRST_FRAME
    if not _certified_at(prm, st, L * T, 0.0, 0.0):
        return L, FIRST_FRAME
    # 3. later frames: the box's width from a measurement carried through the latency at full speed
    vm, wm = prm["v_max"], prm["omega_max"]
    _set_box(st, prm["s_star"][0], prm["s_star"][1], n0, n1)
    for _ in range(L):
        if not propagate_box_k(prm, st["box"], vm, wm, vm, wm):
            return L + 1, NARROW
    w0 = 0.5 * (st["box"][0, 1] - st["box"][0, 0])
    w1 = 0.5 * (st["box"][1, 1] - st["box"][1, 0])
    # the feature cannot have moved from s(0) faster than the largest feature speed over the funnel at t = 0
    flo0, flo1, fhi0, fhi1 = sampled_funnel_d(prm, 1.0, 1.0)
    speed = rates_k(prm, prm["s_star"][0] + flo0, prm["s_star"][0] + fhi0, prm["s_star"][1] + flo1,
                    prm["s_star"][1] + fhi1, vm, wm)
    m0, m1 = speed[6], speed[7]
    rate_v = math.isfinite(prm["a_max"])
    rate_w = math.isfinite(prm["alpha_max"])
    stride = max(1, (n_check - L - 1) // MAX_CHECKED_FRAMES)
    for k in range(L + 1, n_check):
        if (k - L - 1) % stride != 0 and k != n_check - 1:
            continue
        t = k * T
        d0, d1 = decay_k(prm, t + T)
        lo0, lo1, hi0, hi1 = sampled_funnel_d(prm, d0, d1)
        a0, b0 = prm["s_star"][0] + lo0 + w0, prm["s_star"][0] + hi0 - w0
        a1, b1 = prm["s_star"][1] + lo1 + w1, prm["s_star"][1] + hi1 - w1
        if a0 > b0 or a1 > b1:
            return k, NARROW
        # ... and the box's centre is within its half-width of the feature, reachable from s(0) in time t
        a0, b0 = max(a0, s0 - t * m0 - w0), min(b0, s0 + t * m0 + w0)
        a1, b1 = max(a1, s1 - t * m1 - w1), min(b1, s1 + t * m1 + w1)
        if a0 > b0 or a1 > b1:
            continue
        inside = 0
        for cv in range(3 if rate_v else 1):
            for cw in range(3 if rate_w else 1):
                vp = (cv - 1) * vm if rate_v else 0.0
                wp = (cw - 1) * wm if rate_w else 0.0
                for i in range(GRID):
                    for j in range(GRID):
                        c0 = a0 + (b0 - a0) * i / (GRID - 1)
                        c1 = a1 + (b1 - a1) * j / (GRID - 1)
                        got = _point_k(prm, st, t, c0, c1, w0, w1, vp, wp)
                        if got == OUTSIDE:
                            continue
                        inside += 1
                        if got == INFEASIBLE:
                            return k, NO_COMMAND
        if inside == 0:
            return k, NARROW
    return -1, OK


@dataclass
class Verdict:
    """``visform certify``'s answer for one follower (docs/certified.md, section 4)."""

    follower: str
    leader: str
    law: str
    holds: bool
    fails_at_s: float | None = None
    reason: str = ""
    breaks: list[str] = field(default_factory=list)  # declared bounds whose relaxation makes it hold
    breaks_together: bool = False  # True: no one of them alone, all of them together (empty: not even all)
    frame_period_s: float = 0.0
    max_frame_period_s: float | None = None  # the largest frame period (latency in frames kept) at which it holds
    latency_frames: int = 0
    max_latency_frames: int | None = None  # the largest latency (frame period kept) at which it holds
    bounds: dict = field(default_factory=dict)  # the declared bounds it was computed for

    def as_dict(self) -> dict:
        return asdict(self)


def floor_time(prm) -> float:
    """When every side of the funnel (S1) is within FLOOR_TOL of its floor ``rho_inf``."""
    C = np.concatenate([np.ravel(prm["C_lo"]), np.ravel(prm["C_hi"])])
    rho = np.concatenate([np.ravel(prm["rho_inf"])] * 2)
    lam = np.concatenate([np.ravel(prm["decay"])] * 2)
    return float(np.max(np.log(np.maximum(C - rho, 1e-300) / (FLOOR_TOL * rho)) / lam))


def check(prm: np.ndarray, s0: np.ndarray, duration: float) -> tuple[bool, float | None, str]:
    """The checks for one record ``prm`` (a 0-d PARAMS array) with true start feature ``s0``: (holds, fails at, why)."""
    prm = np.asarray(prm).reshape(1)
    T = float(prm["frame_period"][0])
    n_check = int(min(math.ceil(duration / T), math.ceil(floor_time(prm[0]) / T) + 2))
    st = initial_state(prm)
    with np.errstate(all="ignore"):
        k, why = check_k(prm[0], st[0], float(s0[0]), float(s0[1]), max(n_check, 1))
    return k < 0, (None if k < 0 else k * T), REASONS[why]


def _with(prm: np.ndarray, **fields) -> np.ndarray:
    out = np.array(prm, copy=True).reshape(1)
    for k, v in fields.items():
        out[k] = v
    return out


def _relaxations(prm: np.ndarray, lam_true: float) -> dict[str, np.ndarray]:
    """Each declared bound at its ideal: what the user would have to know (or build) better."""
    lam = abs(lam_true)
    return {
        "bounds.noise_px (the detector's error bound)": _with(prm, noise_bound=0.0),
        "sim.latency_frames": _with(prm, latency=0),
        "bounds.leader_speed": _with(prm, leader_speed=0.0),
        "controller.height_bounds (h known exactly)": _with(prm, lam_lo=lam, lam_hi=lam),
        "limits.velocity_lag_s": _with(prm, lag=0.0),
        "limits.a_max, limits.alpha_max (the rate limits)": _with(prm, a_max=np.inf, alpha_max=np.inf),
    }


def _breaking(prm: np.ndarray, lam_true: float, s0, duration: float) -> tuple[list[str], bool]:
    """The declared bounds that break the certificate: those whose relaxation alone makes it hold, ``(names,
    False)``; when none alone does, a greedy set that together does (each step the relaxation that moves the
    first failure latest), ``(names, True)``; ``([], True)`` when not even all of them together do."""
    single = [k for k, p in _relaxations(prm, lam_true).items() if check(p, s0, duration)[0]]
    if single:
        return single, False
    chosen: list[str] = []
    cur = prm
    for _ in range(len(_relaxations(prm, lam_true))):
        best, best_t, best_p = None, -1.0, None
        for k, p in _relaxations(cur, lam_true).items():
            if k in chosen:
                continue
            holds, at, _ = check(p, s0, duration)
            t = math.inf if holds else float(at)
            if t > best_t:
                best, best_t, best_p = k, t, p
        if best is None:
            break
        chosen.append(best)
        cur = best_p
        if best_t == math.inf:
            return chosen, True
    return [], True


def _largest_period(prm: np.ndarray, s0, duration: float) -> float | None:
    """The largest frame period (latency in frames and everything else kept) at which :func:`check` holds,
    searched on [T/64, 4 T] by bisection (None: not even at T/64)."""
    T = float(np.ravel(prm["frame_period"])[0])
    holds = lambda t: check(_with(prm, frame_period=t), s0, duration)[0]  # noqa: E731
    lo, hi = (T, 4 * T) if holds(T) else (T / 64, T)
    if hi == T and not holds(lo):
        return None
    if lo == T and holds(hi):
        return hi
    for _ in range(10):
        mid = math.sqrt(lo * hi)
        lo, hi = (mid, hi) if holds(mid) else (lo, mid)
    return lo


def _largest_latency(prm: np.ndarray, s0, duration: float, up_to: int = 10) -> int | None:
    best = None
    for L in range(up_to + 1):
        if not check(_with(prm, latency=L), s0, duration)[0]:
            break
        best = L
    return best


def certify(scenario, analyse: bool = True) -> list[Verdict]:
    """The offline certificate of every follower of a sampled-mode :class:`visform.scenario.Scenario`, computed for
    the certified law with the bounds the scenario declares (whatever law it runs). ``analyse``: also the bounds
    that break it and the largest frame period and latency (a few dozen checks more)."""
    if scenario.spec.sim.mode != "sampled":
        raise ValueError("the certificate is for a robot loop: set [sim] mode = \"sampled\" (and a frame rate)")
    plant: list[str] | None = None  # MuJoCo's plant against the declared lag, checked once, when first needed
    prm_all = np.asarray(scenario.loop_params())  # whatever law the follower runs: the kernels read no law field
    fm = scenario.formation
    _, s0_all = fm.observe(scenario.poses0)
    duration = scenario.spec.duration
    out = []
    for j, name in enumerate(fm.follower_names):
        prm = prm_all[j:j + 1]
        s0 = s0_all[j]
        leader = fm.names[int(fm.leaders_of_followers[j])]
        bounds = {
            "leader_speed_m_s": _json_float(prm["leader_speed"][0]),
            "height_bounds_m": [_json_float(1 / prm["lam_hi"][0]), _json_float(1 / prm["lam_lo"][0])],
            "noise_bound_px": _json_float(prm["noise_bound"][0][0] * fm.camera.fx),
            "latency_frames": int(prm["latency"][0]),
            "v_max": _json_float(prm["v_max"][0]), "omega_max": _json_float(prm["omega_max"][0]),
            "a_max": _json_float(prm["a_max"][0]), "alpha_max": _json_float(prm["alpha_max"][0]),
            "velocity_lag_s": [float(x) for x in prm["lag"][0]],
        }
        v = Verdict(name, leader, scenario.controllers[j].law, False, frame_period_s=float(prm["frame_period"][0]),
                    latency_frames=int(prm["latency"][0]), bounds=bounds)
        unbounded = [k for k, x in (("bounds.leader_speed", prm["leader_speed"][0]), ("limits.v_max", prm["v_max"][0]),
                                    ("limits.omega_max", prm["omega_max"][0])) if not math.isfinite(x)]
        if unbounded:
            v.reason = f"unbounded: {', '.join(unbounded)} (declare them; the worst case needs every bound)"
            out.append(v)
            continue
        if plant is None:
            plant = []
            if scenario.spec.measurement.source == "mujoco":  # does MuJoCo follow the declared lag?
                from visform.sim.identify import plant_check

                plant = plant_check(scenario)
        if plant:
            v.reason = "the plant breaks a declared bound: " + "; ".join(plant)
            out.append(v)
            continue
        v.holds, v.fails_at_s, v.reason = check(prm, s0, duration)
        if not analyse:
            out.append(v)
            continue
        if not v.holds:
            v.breaks, v.breaks_together = _breaking(prm, 1.0 / float(fm.height[j]), s0, duration)
        v.max_frame_period_s = _largest_period(prm, s0, duration)
        v.max_latency_frames = _largest_latency(prm, s0, duration)
        out.append(v)
    return out


def _json_float(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def verdict_line(v: Verdict) -> str:
    """One line of ``visform certify``'s answer for a follower."""
    head = f"{v.follower} (of {v.leader}): "
    if v.holds:
        line = head + "certified"
    elif v.fails_at_s is None:
        line = head + f"not certified: {v.reason}"
    else:
        line = head + f"not certified from t = {v.fails_at_s:.3g} s: {v.reason}"
    if v.breaks:
        line += "; holds with " + (" and " if v.breaks_together else " or ").join(v.breaks) + " relaxed"
    if v.max_frame_period_s is not None:
        line += (f"; largest frame period {1e3 * v.max_frame_period_s:.3g} ms ({1 / v.max_frame_period_s:.3g} Hz; "
                 f"now {1e3 * v.frame_period_s:.3g} ms)")
    elif not v.holds and not v.reason.startswith("unbounded"):
        line += f"; not at any frame period down to {1e3 * v.frame_period_s / 64:.3g} ms"
    if v.max_latency_frames is not None:
        line += f"; largest latency {v.max_latency_frames} frame(s) (now {v.latency_frames})"
    return line


__all__ = ["Verdict", "certify", "check", "verdict_line"]
