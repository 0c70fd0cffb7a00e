"""The velocity loop as an interval model (``[limits] velocity_loop``), derived in docs/certified.md, section 7.

Per channel (``v``, ``omega``) the robot's velocity ``u_a`` follows its command ``u_c`` through a first-order lag
with a steady gain and a dead time,

    tau u_a'(t) = g u_c(t - d) - u_a(t)          (tau = 0: u_a(t) = g u_c(t - d))                    (V1)

and the user declares intervals, ``g in [g_lo, g_hi]`` (> 0), ``d in [d_lo, d_hi]`` (``d_hi`` below a frame
period: over a frame the delayed command is this frame's or the previous one's), ``tau in [tau_lo, tau_hi]``.
``velocity_lag_s = [a, b]`` is the member ``g = 1, d = 0, tau = a`` (``b``) alone. A real loop is not exactly
first order (MuJoCo's wheels chatter on contact): the robot's velocity is within a declared ``delta`` of a member's,

    u_r(t) = u_a(t) + e(t),   |e(t)| <= delta,   u_a a member's response (V1)                          (V1')

(``disturbance = [delta_v, delta_omega]``, 0 by default); :func:`disturbed_k` adds it to (C2)'s bounds.

The certified law's enclosure (C2) takes a *nominal* member for its linear term and bounds the rest:

* :func:`loop_split_k`: the frame's integral of the nominal member ``int_0^T u_a = A u + B u_a(0)`` (gain the
  middle of its interval, no dead time, ``B`` the middle of ``b(tau) = tau (1 - e^{-T/tau})``'s range), and the
  constants of the remainder (V2);
* :func:`remainder_k`: (V2), the largest distance over the frame between any member's ``int_0^t u_a`` and the
  nominal chord ``(t/T) (A u + B u_a(0))``;
* :func:`end_range_k`: (V3), the range of ``u_a(T)`` over every member (the next frame's start velocity).

:class:`VelocityLoop` is the declared model in Python (the scenario's ``[limits]``), with the members the
simulator's kinematic plant can run (:meth:`VelocityLoop.member`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from visform.control.intervals import prod_range_k
from visform.jit import kernel

#: ``tau / T`` where a first-order lag's chord gap (:func:`lag_gap_k`) is largest: the gap is ``T psi(tau / T)``
#: with ``psi`` unimodal (checked in tests/test_velocity_loop.py), so its supremum over an interval of ``tau`` is
#: at this point clipped into the interval
GAP_ARGMAX = 0.35378200320859826
MEMBERS = ("nominal", "worst", "random")  # the members [sim] velocity_loop_member names


@kernel
def lag_b_k(T: float, tau: float) -> float:
    """``b(tau) = tau (1 - e^{-T/tau})``, the share of the start velocity in a frame's ``int_0^T u_a`` of a
    first-order lag (0 for ``tau = 0``); increasing in ``tau``."""
    if not tau > 0:
        return 0.0
    return -tau * math.expm1(-T / tau)


@kernel
def lag_gap_k(T: float, tau: float) -> float:
    """The largest gap between ``int_0^t u_a`` and its chord ``(t/T) int_0^T u_a`` over ``[0, T]`` per unit of
    ``|u_a(0) - u_c|``, for a first-order lag of ``tau`` (0 for ``tau = 0``): ``b(t) - (t/T) b(T)`` at its maximum,
    where ``e^{-t/tau} = b(T)/T``."""
    return gap_of_b_k(T, tau, lag_b_k(T, tau))


@kernel
def gap_of_b_k(T: float, tau: float, b: float) -> float:
    """:func:`lag_gap_k` given ``b = b(tau)`` (:func:`lag_b_k`) already computed."""
    if not tau > 0:
        return 0.0
    ts = -tau * math.log(b / T)
    return max(-tau * math.expm1(-ts / tau) - (ts / T) * b, 0.0)


@kernel
def gap_sup_k(T: float, tau_lo: float, tau_hi: float) -> float:
    """The supremum of :func:`lag_gap_k` over ``tau`` in ``[tau_lo, tau_hi]`` (unimodal in ``tau / T``, largest at
    :data:`GAP_ARGMAX`)."""
    return lag_gap_k(T, min(max(GAP_ARGMAX * T, tau_lo), tau_hi))


@kernel
def loop_split_k(T: float, g_lo: float, g_hi: float, d_hi: float, tau_lo: float, tau_hi: float):
    """One channel's interval model over a frame of ``T``: ``(A, B, Ph, Kg, Kd, E_lo, E_hi, th)``.

    ``A u + B u_a(0)`` is the nominal member's ``int_0^T u_a`` (``g_n = (g_lo + g_hi) / 2``, no dead time,
    ``B = b_n`` the middle of ``[b(tau_lo), b(tau_hi)]``, ``A = g_n (T - b_n)``); the remainder (V2) of
    :func:`remainder_k` is ``Kg |u| + Ph |u_a(0) - g u| + Kd |u - u_p|`` with ``Ph`` the chord gap's supremum plus
    ``b``'s half-range, ``Kg = dg (T - b_n)`` and ``Kd = g_hi d_hi``; ``E_lo, E_hi`` the range of ``e^{-T/tau}`` and
    ``th = (T - d_hi) / T`` the least weight of this frame's command in the frame's end velocity (V3).
    With ``g = 1, d = 0, tau_lo = tau_hi``: the exact lag's ``(T - b, b, phi)``, bit for bit."""
    b_lo = lag_b_k(T, tau_lo)
    one = tau_hi == tau_lo  # one time constant (the exact lag): half the transcendental calls
    b_hi = b_lo if one else lag_b_k(T, tau_hi)
    b_n = 0.5 * (b_lo + b_hi)
    g_n = 0.5 * (g_lo + g_hi)
    tau_s = min(max(GAP_ARGMAX * T, tau_lo), tau_hi)  # where the chord gap is largest (gap_sup_k)
    b_s = b_lo if tau_s == tau_lo else (b_hi if tau_s == tau_hi else lag_b_k(T, tau_s))
    ph = gap_of_b_k(T, tau_s, b_s) + max(b_hi - b_n, b_n - b_lo)
    kg = max(g_hi - g_n, g_n - g_lo) * (T - b_n)
    e_lo = math.exp(-T / tau_lo) if tau_lo > 0 else 0.0
    e_hi = e_lo if one else (math.exp(-T / tau_hi) if tau_hi > 0 else 0.0)
    th = 1.0 if not d_hi > 0 else max(0.0, (T - d_hi) / T)
    return g_n * (T - b_n), b_n, ph, kg, g_hi * d_hi, e_lo, e_hi, th


@kernel
def remainder_k(g_lo: float, g_hi: float, kg: float, ph: float, kd: float, u_lo: float, u_hi: float, a_lo: float,
                a_hi: float, p_lo: float, p_hi: float) -> float:
    """(V2) for one channel: a bound on ``|int_0^t u_a - (t/T)(A u + B u_a(0))|`` over the frame, every member of
    the interval (:func:`loop_split_k`'s ``kg, ph, kd``) and every command ``u``, start velocity ``u_a(0)`` and
    previous command ``u_p`` in their ranges:

        Kg max|u| + Ph max|u_a(0) - g u| + Kd max|u - u_p|                                       (V2)

    (the gain's deviation from the nominal one, the lag's chord gap and ``b``'s spread, the dead time's pulse)."""
    gl, gh = prod_range_k(g_lo, g_hi, u_lo, u_hi)
    dm = max(a_hi - gl, gh - a_lo)
    jump = max(u_hi - p_lo, p_hi - u_lo)
    return kg * max(abs(u_lo), abs(u_hi)) + dm * ph + kd * jump


@kernel
def disturbed_k(vm: float, wm: float, dv: float, dw: float, delta_v: float, delta_w: float,
                T: float) -> tuple[float, float, float, float]:
    """(V1')'s bounds over a frame of ``T``: the speeds ``vm + delta_v``, ``wm + delta_w`` and the remainders (V2)
    ``dv + delta_v T``, ``dw + delta_w T`` (``|int_0^t e| <= delta t <= delta T``). (V3) carries the member's
    velocity ``u_a``, not ``u_r``: the disturbance never accumulates from frame to frame. ``delta = 0``: the same
    bits."""
    if delta_v > 0:
        vm, dv = vm + delta_v, dv + delta_v * T
    if delta_w > 0:
        wm, dw = wm + delta_w, dw + delta_w * T
    return vm, wm, dv, dw


@kernel
def end_range_k(g_lo: float, g_hi: float, e_lo: float, e_hi: float, th: float, a_lo: float, a_hi: float,
                u_lo: float, u_hi: float, p_lo: float, p_hi: float) -> tuple[float, float]:
    """(V3) the range of the velocity at a frame's end over every member, from a start velocity in ``[a_lo, a_hi]``,
    this frame's command in ``[u_lo, u_hi]`` and the previous one in ``[p_lo, p_hi]``:

        u_a(T) = c u_a(0) + (1 - c) g m,   c = e^{-T/tau},   m = th' u + (1 - th') u_p,  th' in [th, 1]   (V3)

    (``e_lo, e_hi, th`` of :func:`loop_split_k`); linear in ``c`` and in ``m``, so the range is at the ends.
    With ``g = 1, d = 0`` and one ``tau``: the exact lag's end ``u + (u_a(0) - u) e^{-T/tau}``, bit for bit."""
    m_lo, m_hi = min(u_lo, th * u_lo + (1.0 - th) * p_lo), max(u_hi, th * u_hi + (1.0 - th) * p_hi)
    y_lo, y_hi = prod_range_k(g_lo, g_hi, m_lo, m_hi)
    lo = min(y_lo + (a_lo - y_lo) * e_lo, y_lo + (a_lo - y_lo) * e_hi)
    hi = max(y_hi + (a_hi - y_hi) * e_lo, y_hi + (a_hi - y_hi) * e_hi)
    return lo, hi


Interval = tuple[float, float]


@dataclass(frozen=True)
class VelocityLoop:
    """The declared interval model (V1), per channel ``(v, omega)``: ``gain``, ``dead_time`` (s) and ``tau`` (s),
    each a pair of ``(lo, hi)`` intervals, and (V1')'s ``disturbance`` (m/s, rad/s). :meth:`exact_lag` is the old
    ``velocity_lag_s``."""

    gain: tuple[Interval, Interval] = ((1.0, 1.0), (1.0, 1.0))
    dead_time: tuple[Interval, Interval] = ((0.0, 0.0), (0.0, 0.0))
    tau: tuple[Interval, Interval] = ((0.0, 0.0), (0.0, 0.0))
    disturbance: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self):
        for c, x in enumerate(self.disturbance):
            if not (math.isfinite(x) and x >= 0):
                raise ValueError(f"velocity_loop.disturbance[{c}]: must be finite and >= 0, got {x}")
        for name in ("gain", "dead_time", "tau"):
            for c, (lo, hi) in enumerate(getattr(self, name)):
                if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
                    raise ValueError(f"velocity_loop.{name}[{c}]: needs finite lo <= hi, got [{lo}, {hi}]")
                if (lo <= 0) if name == "gain" else (lo < 0):
                    raise ValueError(f"velocity_loop.{name}[{c}]: must be {'> 0' if name == 'gain' else '>= 0'}, "
                                     f"got [{lo}, {hi}]")

    @classmethod
    def exact_lag(cls, tau_v: float, tau_w: float) -> VelocityLoop:
        """``velocity_lag_s = [tau_v, tau_w]``: gain 1, no dead time, one time constant per channel."""
        return cls(tau=((float(tau_v), float(tau_v)), (float(tau_w), float(tau_w))))

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(gain, dead_time, tau)`` as (2, 2) arrays ``[channel, lo/hi]`` (the records' fields)."""
        return (np.array(self.gain, float), np.array(self.dead_time, float), np.array(self.tau, float))

    def member(self, which: str, rng: np.random.Generator | None = None) -> np.ndarray:
        """A member of the interval as a (2, 3) array ``[channel, (gain, dead time, tau)]``: ``"nominal"`` the
        middle of each interval, ``"worst"`` the lowest gain, the longest dead time and the slowest lag (what the
        soundness sweeps run by default), ``"random"`` uniform in each interval (``rng`` needed)."""
        g, d, tau = self.arrays()
        if which == "nominal":
            return np.stack([g.mean(1), d.mean(1), tau.mean(1)], -1)
        if which == "worst":
            return np.stack([g[:, 0], d[:, 1], tau[:, 1]], -1)
        if which == "random":
            if rng is None:
                raise ValueError("a random member needs a Generator")
            return np.stack([rng.uniform(x[:, 0], x[:, 1]) for x in (g, d, tau)], -1)
        raise ValueError(f"velocity_loop_member: {which!r} is not one of {', '.join(MEMBERS)} (or explicit numbers)")

    def offset(self, which: str, rng: np.random.Generator | None = None) -> np.ndarray:
        """(V1')'s disturbance the kinematic plant adds to the member's velocity, (2,) constant over a run (one
        admissible ``e(t)``): ``"nominal"`` none, ``"worst"`` ``-delta`` (slower than the member, turning right of
        it), ``"random"`` uniform in ``[-delta, delta]`` (``rng`` needed; nothing drawn where ``delta = 0``)."""
        delta = np.asarray(self.disturbance, float)
        if which == "nominal" or not delta.any():
            return np.zeros(2)
        if which == "worst":
            return -delta
        if which == "random":
            if rng is None:
                raise ValueError("a random offset needs a Generator")
            return rng.uniform(-delta, delta)
        raise ValueError(f"velocity_loop_member: {which!r} is not one of {', '.join(MEMBERS)} (or explicit numbers)")

    def contains(self, member: np.ndarray) -> bool:
        """Whether the (2, 3) member lies in the interval."""
        m = np.asarray(member, float)
        return all(lo <= m[c, i] <= hi for i, x in enumerate(self.arrays()) for c, (lo, hi) in enumerate(x))

    def as_toml(self) -> dict:
        """The ``[limits] velocity_loop`` table of this model."""
        d: dict[str, list] = {"gain": [list(x) for x in self.gain], "dead_time_s": [list(x) for x in self.dead_time],
             "tau_s": [list(x) for x in self.tau]}
        if any(self.disturbance):
            d["disturbance"] = list(self.disturbance)
        return d


__all__ = ["GAP_ARGMAX", "MEMBERS", "VelocityLoop", "disturbed_k", "end_range_k", "gap_of_b_k", "gap_sup_k", "lag_b_k",
           "lag_gap_k",
           "loop_split_k", "remainder_k"]
