"""A thin stateful shell around :func:`visform.control.loop.step_k` for a hand-written robot loop."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from visform.camera import Camera, desired_feature
from visform.control.certified import UNCERTIFIED, UNMEASURED
from visform.control.loop import (
    LAWS,
    filtered_k,
    initial_state,
    law_funnel_k,
    make_loop_params,
    predicted_next_k,
    step_k,
)
from visform.control.ppc import make_params
from visform.control.records import MAX_LATENCY, PARAMS, Law, state_dtype
from visform.jit import entry_point, kernel


class FollowerInfo(NamedTuple):
    """What one :meth:`Follower.update` decided, as Python floats and bools."""

    valid: bool  # the measurement was used
    saturated: bool  # the command was limited
    clamped: bool  # the law's error was outside its funnel
    lam_hat: float  # the law's estimate of 1/h
    s_hat: tuple[float, float]  # the feature the law acted on (normalized)
    e: tuple[float, float]  # s_hat - s*
    lower: tuple[float, float]  # the law's funnel at t
    upper: tuple[float, float]
    lost: int  # consecutive frames without a valid measurement
    cmd_raw: tuple[float, float]  # the law's command before the limits
    certified: bool | None = None  # law = "certified": this frame's command carries the certificate (else None)
    measured: bool | None = None  # law = "certified": a valid measurement has arrived (this frame or before; else None)


@kernel
def _predicted(P, S):
    return predicted_next_k(P[0], S[0])


@kernel
def _update(P, S, z0: float, z1: float, t: float):
    """:func:`step_k` on the follower's records: its command, :class:`FollowerInfo`'s fields up to ``cmd_raw`` and the
    certified law's flags (plain tuples: numba boxes a named tuple for Python several times slower)."""
    r = step_k(P[0], S[0], z0, z1, t)
    lo0, lo1, hi0, hi1 = law_funnel_k(P[0], max(t, 0.0) if math.isfinite(t) else 0.0)
    e = (r.s_p - P[0]["s_star"][0], r.s_q - P[0]["s_star"][1])
    info = (r.valid, r.saturated, r.clamped, r.lam_hat, (r.s_p, r.s_q), e, (lo0, lo1), (hi0, hi1), S[0]["lost"],
            (r.v_raw, r.omega_raw))
    return r.v, r.omega, info, S[0]["flags"]


def _positive(name: str, value: Any, *, allow_none: bool = False) -> float | None:
    if value is None and allow_none:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{name}: must be a number, got {value!r}")
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name}: must be finite and > 0, got {value!r}")
    return float(value)


def _pair(name: str, value: Any) -> tuple[float, float]:
    a = np.asarray(value, dtype=object)
    if a.shape != (2,):
        raise ValueError(f"{name}: must be two numbers, got {value!r}")
    return _positive(f"{name}[0]", a[0]), _positive(f"{name}[1]", a[1])


def _derived(params: Any) -> dict[str, Any]:
    """What :meth:`Follower.update` reads from ``params``: the records as a plain PARAMS array, the law's flag,
    the latency; and no resolved step (resolved again at the next update)."""
    P = np.asarray(params)
    if P.shape != (1,) or P.dtype != PARAMS:
        layout = "" if P.dtype == PARAMS else ", another record layout" if P.dtype.names else f", dtype {P.dtype}"
        raise ValueError(f"params: a (1,) array of PARAMS records (make_loop_params), got shape {P.shape}{layout}")
    # the dtype object PARAMS itself: numba's dispatcher types an argument fast by a dtype object it has seen,
    # and a recarray's record dtype is a new one per controller (measured: 2.5 us more per update)
    records = np.ascontiguousarray(P).view(np.ndarray).view(PARAMS)
    latency = int(records["latency"][0])
    return {"_records": records, "_certified": bool(records["law"][0] == Law.CERTIFIED),
            "_latency": latency, "_latency_s": latency * float(records["frame_period"][0]), "_step_state": None}


@dataclass
class Follower:
    """One follower's controller: feed it each camera frame's measurement, get ``(v, omega)``.

    Example, in a robot loop running at camera rate::

        ctrl = Follower.from_desired_pixel(camera, (474.0, 32.1), h_sign=-1, law="sampled",
                                           frame_rate_hz=50, latency_frames=1, v_max=0.5, omega_max=1.5)
        while True:
            m, n = detect_ball(frame)            # pixels; None when not found
            v, omega, info = ctrl.update((m, n), t)                      # t: now, when (v, omega) goes out
            # or, with the frame's capture stamp: ctrl.update((m, n), capture_time=stamp)

    ``t`` is the present frame's time, when the command goes out; the pixel was captured ``latency_frames``
    frames earlier (``t - latency_frames T``), as in the simulators.

    Everything at the edges (lost ball, non-finite or out-of-image input, the error outside
    the funnel, the limits, clock jumps) is decided in :func:`~visform.control.loop.step_k`,
    as in the simulators. The limits ``v_max`` and ``omega_max`` are required; the transformation
    defaults to ``"centered"`` (no steady-state bias; ``transform="paper"`` for the paper's).
    """

    camera: Camera
    params: np.recarray  # (1,) PARAMS record
    state: np.ndarray  # (1,) state record
    frame_period: float
    _records: np.ndarray = field(init=False, repr=False)  # params as a plain PARAMS array (fast to pass)
    _certified: bool = field(init=False, repr=False)
    _step: Any = field(init=False, repr=False, default=None)  # _update's entry point for (records, state)
    _step_state: Any = field(init=False, repr=False, default=None)  # the state array it was resolved for
    _step_dtype: Any = field(init=False, repr=False, default=None)  # and that array's dtype object
    _latency: int = field(init=False, repr=False, default=0)
    _latency_s: float = field(init=False, repr=False, default=0.0)  # latency_frames T (the record's frame period)

    def __setattr__(self, name: str, value: Any) -> None:
        if name == "params":  # at construction and whenever params are replaced: what update reads from them,
            derived = _derived(value)  # checked before anything is changed
            object.__setattr__(self, name, value)
            for k, v in derived.items():
                object.__setattr__(self, k, v)
            return
        object.__setattr__(self, name, value)

    def __getstate__(self) -> dict:
        """Pickle and copy without the resolved entry point (compiled code does not pickle; resolved again)."""
        return {**self.__dict__, "_step": None, "_step_state": None, "_step_dtype": None}

    @classmethod
    def from_desired_feature(
        cls,
        camera: Camera,
        s_star: ArrayLike,
        *,
        h_sign: float,
        v_max: float,
        omega_max: float,
        k1: ArrayLike = (0.05, 0.08),
        k2: ArrayLike = (0.005, 0.002),
        gamma: float = 0.5,
        rho_inf_px: float = 5.0,
        decay: float = 2.0,
        height_bounds: ArrayLike = (0.05, 1.0),
        transform: str = "centered",
        funnel: str = "horizon",
        frame_rate_hz: float = 50.0,
        law: str = "paper",
        **loop: Any,
    ) -> Follower:
        """Controller for the desired normalized feature ``s* = (p*, q*)``.

        Gains default to the paper's simulation parameters; ``loop`` takes the other keywords of
        :func:`visform.control.loop.make_loop_params` (``latency_frames``, ``a_max``, ``alpha_max``,
        ``on_lost``, ``max_lost_frames``, ``noise_px``, ``lam_true``, ``leader_speed`` (default ``v_max``; the
        certified law needs it given), ...). Every argument is checked:
        a ValueError names the one that is wrong.
        """
        if not isinstance(h_sign, (int, float, np.integer, np.floating)) or h_sign not in (-1, 1):
            raise ValueError(f"h_sign: the sign of h, -1 (ball above the camera) or +1, got {h_sign!r}")
        if law not in LAWS:
            raise ValueError(f"law: must be one of {', '.join(LAWS)}, got {law!r}")
        if transform not in ("paper", "centered"):
            raise ValueError(f"transform: must be 'paper' or 'centered', got {transform!r}")
        if funnel not in ("horizon", "paper"):
            raise ValueError(f"funnel: must be 'horizon' (q's funnel bounded by the horizon) or 'paper', "
                             f"got {funnel!r}")
        if law == "certified" and loop.get("leader_speed") is None:
            raise ValueError("leader_speed: law 'certified' needs the bound on the leader's speed (m/s) it certifies")
        if loop.get("leader_speed") is None:  # a leader faster than the follower could not be followed
            loop["leader_speed"] = v_max
        fr = _positive("frame_rate_hz", frame_rate_hz)
        limits = {k: _positive(k, v) for k, v in (("v_max", v_max), ("omega_max", omega_max))}
        for k in ("a_max", "alpha_max"):
            limits[k] = _positive(k, loop.pop(k, None), allow_none=True)
        k1, k2 = _pair("k1", k1), _pair("k2", k2)
        hb = _pair("height_bounds", height_bounds)
        if not hb[0] < hb[1]:
            raise ValueError(f"height_bounds: need min < max, got {hb}")
        latency = loop.get("latency_frames", 0)
        if (isinstance(latency, bool) or not isinstance(latency, (int, np.integer))
                or not 0 <= latency <= MAX_LATENCY):
            raise ValueError(f"latency_frames: an integer in [0, {MAX_LATENCY}], got {latency!r}")
        s = np.asarray(s_star, dtype=float)
        if s.shape != (2,) or not np.isfinite(s).all():
            raise ValueError(f"desired feature: two finite numbers, got {s_star!r}")
        fov = camera.fov()
        for k, c in enumerate("pq"):
            if not fov[k, 0] < s[k] < fov[k, 1]:
                raise ValueError(f"desired feature: {c}* = {s[k]:.4g} puts the ball outside the image "
                                 f"({fov[k, 0]:.4g}, {fov[k, 1]:.4g})")
        if np.sign(s[1]) != h_sign:
            raise ValueError(f"desired feature: q* = {s[1]:.4g} must have the sign of h ({h_sign:+g}): on the other "
                             "side of the horizon the ball would be behind the camera")
        rho_inf = _positive("rho_inf_px", rho_inf_px) / camera.focal
        ppc = make_params(s, fov, k1=k1, k2=k2, gamma=_positive("gamma", gamma), rho_inf=rho_inf,
                          decay=_positive("decay", decay), height_bounds=hb, h_sign=h_sign, transform=transform,
                          funnel_kind=funnel)
        if (rho_inf >= np.maximum(ppc.C_lo, ppc.C_hi)).any():
            raise ValueError(f"rho_inf_px: {rho_inf_px} px is not smaller than the funnel it bounds")
        T = 1.0 / fr
        params = make_loop_params(ppc[None], camera.focal, frame_period=T, law=law, **limits, **loop)
        return cls(camera, params, initial_state(params), T)

    @classmethod
    def from_desired_pixel(cls, camera: Camera, pixel: ArrayLike, **kw: Any) -> Follower:
        """Controller for a desired ball pixel ``(m*, n*)`` (recorded with the follower at its desired pose)."""
        return cls.from_desired_feature(camera, camera.normalize(pixel), **kw)

    @classmethod
    def from_desired_position(cls, camera: Camera, position: ArrayLike, h: float, **kw: Any) -> Follower:
        """Controller for a desired leader position ``(x_d, y_d)`` in the follower frame, given h."""
        return cls.from_desired_feature(camera, desired_feature(position, h), h_sign=float(np.sign(h)), **kw)

    @property
    def lam_hat(self) -> float:
        """The current estimate of 1/h."""
        st = self.state[0]
        return float(st["x"][4] if filtered_k(int(self._records["law"][0])) else st["lam_hat"])

    def predicted(self, state: np.ndarray | None = None) -> tuple[float, float]:
        """Where the law expects the ball at the next frame's capture, normalized (NaN: no estimate yet):
        the detector's gate (:class:`visform.vision.measure.LeaderTracker`). ``state``: an earlier copy of
        :attr:`state` to predict from (default: the current one)."""
        p, q = _predicted(self._records, self.state if state is None else state)
        return float(p), float(q)

    def update(self, measurement: ArrayLike | None, t: float | None = None, *, capture_time: float | None = None,
               normalized: bool = False) -> tuple[float, float, FollowerInfo]:
        """One frame: the ball's pixel ``(m, n)`` (normalized with ``normalized=True``; None if not found).

        Its time, exactly one of: ``t``, the present frame's time (s), when the command returned goes out (the
        pixel was captured ``latency_frames`` frames earlier, at ``t - latency_frames T``: the simulators'
        convention, :func:`visform.control.loop.step_k`); or ``capture_time``, the pixel's capture stamp (s),
        taken as ``t = capture_time + latency_frames T``. Both or neither: a ValueError naming them.
        Anything that is not two finite numbers inside the image counts as lost."""
        if (t is None) == (capture_time is None):
            raise ValueError("update: give exactly one of t (the present frame's time, when the command goes out) "
                             "and capture_time (the pixel's capture stamp, t - latency_frames T), got "
                             + ("both" if t is not None else "neither"))
        z0 = z1 = math.nan
        if measurement is not None:
            try:
                m, n = measurement  # exactly two items: a scalar or a 1- or 3-tuple is not a pixel
                z0, z1 = float(m), float(n)
            except (TypeError, ValueError):
                z0 = z1 = math.nan
            if not normalized:
                cam = self.camera
                z0, z1 = (z0 - cam.cx) / cam.fx, (z1 - cam.cy) / cam.fy
        try:
            t = float(t) if capture_time is None else float(capture_time) + self._latency_s
        except (TypeError, ValueError):
            t = math.nan
        S = self.state
        # the compiled step reads S as the array it was resolved for: a replaced state, or one reshaped or
        # retyped in place, is checked and resolved again (S, not self.state, goes in: another thread may swap it)
        if (S is not self._step_state or S.shape != (1,) or S.dtype is not self._step_dtype
                or not S.flags.writeable):
            if not (isinstance(S, np.ndarray) and S.dtype == state_dtype(self._latency)
                    and S.shape == (1,) and S.flags.c_contiguous and S.flags.writeable and S.flags.aligned):
                raise ValueError(f"state: a writeable (1,) array of state_dtype({self._latency}) (initial_state), "
                                 f"got {type(S).__name__} {getattr(S, 'dtype', None)} {getattr(S, 'shape', None)}")
            self._step = entry_point(_update, self._records, S, z0, z1, t)
            self._step_state, self._step_dtype = S, S.dtype
        v, omega, fields, flags = self._step(self._records, S, z0, z1, t)
        cert = measured = None
        if self._certified:  # every frame of the certified law is certified or flagged (no box: UNCERTIFIED)
            cert, measured = not flags & UNCERTIFIED, not flags & UNMEASURED
        return float(v), float(omega), FollowerInfo(*fields, cert, measured)


__all__ = ["Follower", "FollowerInfo"]
