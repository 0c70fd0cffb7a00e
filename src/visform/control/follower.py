"""A thin stateful shell around :func:`visform.control.loop.step_k` for a hand-written robot loop."""

from __future__ import annotations

import math
import sys
from collections import deque
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from visform.camera import Camera, desired_feature
from visform.control.certified import UNCERTIFIED, UNMEASURED
from visform.control.loop import (
    initial_state,
    law_funnel,
    law_funnel_k,
    make_loop_params,
    predicted_next_k,
    step_k,
)
from visform.control.ppc import make_params
from visform.control.records import PARAMS, law_info, state_dtype
from visform.control.velocity_loop import VelocityLoop
from visform.jit import entry_point, kernel
from visform.scenario.checks import height_bounds_problem, horizon_side_problem, image_problems, rho_inf_problems
from visform.scenario.schema import ControllerConfig, LimitsConfig, ScenarioError, SimConfig, validate_model

#: the scenario files' defaults ([controller]): the Follower's too, except ``transform`` and ``law`` (see
#: :meth:`Follower.from_desired_feature`; [sim]'s frame rate and latency it requires)
_CONTROLLER = ControllerConfig()
#: the keywords of :func:`~visform.control.loop.make_loop_params` a Follower takes that are [controller] keys:
#: checked by :class:`~visform.scenario.schema.ControllerConfig`, as a scenario file's are
_new_tuple = tuple.__new__
#: a stamp more frames than this after the previous frame's restarts the controller (:meth:`Follower.update`):
#: about 55 minutes at 30 Hz; shorter gaps are stepped frame by frame (a few microseconds each)
RESTART_AFTER_FRAMES = 100_000
_CONTROLLER_LOOP_KEYS = ("on_lost", "max_lost_frames", "bandwidth", "drift_psd", "ibvs_gain", "sd_threshold",
                         "cbf_alpha")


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
    # the frame's stamp against the previous frame's (Follower.update's time base): a duplicate (less than half a
    # period after it, equal included) or a backwards stamp (before it) steps nothing and returns the previous
    # frame's command and info with the flag set; ``skipped``: the frames missing before this one (a gap of k
    # periods: k - 1), stepped as lost before it; ``restarted``: the gap was longer than RESTART_AFTER_FRAMES, the
    # controller started again from its initial state with this stamp as its first
    duplicate: bool = False
    backwards: bool = False
    skipped: int = 0
    restarted: bool = False


@kernel
def _predicted(P, S):
    return predicted_next_k(P[0], S[0])


@kernel
def _update(P, S, z0: float, z1: float, t: float):
    """:func:`step_k` on the follower's records: its command, :class:`FollowerInfo`'s fields up to ``cmd_raw``, the
    certified law's flags and the detector's gate for a later frame (:func:`predicted_next_k` after the step, as
    the simulator's frame loop computes it) (plain tuples: numba boxes a named tuple for Python several times
    slower)."""
    r = step_k(P[0], S[0], z0, z1, t)
    lo0, lo1, hi0, hi1 = law_funnel_k(P[0], max(t, 0.0) if math.isfinite(t) else 0.0)
    e = (r.s_p - P[0]["s_star"][0], r.s_q - P[0]["s_star"][1])
    info = (r.valid, r.saturated, r.clamped, r.lam_hat, (r.s_p, r.s_q), e, (lo0, lo1), (hi0, hi1), S[0]["lost"],
            (r.v_raw, r.omega_raw))
    return r.v, r.omega, info, S[0]["flags"], predicted_next_k(P[0], S[0])


def _plain(value: Any) -> Any:
    """numpy scalars and arrays as Python numbers and lists (the schema's strict types take no numpy integer)."""
    if isinstance(value, (np.ndarray, np.generic)):
        return value.tolist()
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


def _checked(model: type, **values: Any) -> Any:
    """``values`` as the scenario files' ``model`` (their one validator); a ValueError naming each wrong keyword."""
    try:
        return validate_model(model, {k: _plain(v) for k, v in values.items()})
    except ScenarioError as exc:
        raise ValueError(str(exc)) from None


def _desired(camera: Camera, s_star: ArrayLike, h_sign: Any, c: ControllerConfig) -> np.ndarray:
    """``s*`` checked as the scenario checks check a follower's (:mod:`visform.scenario.checks`), with what goes
    with it: the sign of h, the interval of |h|, and the steady-state bound inside the funnel."""
    if not isinstance(h_sign, (int, float, np.integer, np.floating)) or h_sign not in (-1, 1):
        raise ValueError(f"h_sign: the sign of h, -1 (ball above the camera) or +1, got {h_sign!r}")
    problem = height_bounds_problem(c.height_bounds)
    if problem:
        raise ValueError(f"height_bounds: {problem}")
    s = np.asarray(s_star, dtype=float)
    if s.shape != (2,) or not np.isfinite(s).all():
        raise ValueError(f"desired feature: two finite numbers, got {s_star!r}")
    fov = camera.fov()
    problems = image_problems(s, fov) + [p for p in (horizon_side_problem(s[1], float(h_sign)),) if p]
    if problems:
        raise ValueError("desired feature: " + "; ".join(problems))
    problems = rho_inf_problems(s, fov, c.rho_inf_px, camera.focal)
    if problems:
        raise ValueError("rho_inf_px: " + "; ".join(problems))
    return s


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
    try:
        certifies = law_info(records["law"][0]).certifies
    except ValueError as exc:
        raise ValueError(f"params: {exc}") from None
    T = float(records["frame_period"][0])
    return {"_records": records, "_certified": certifies, "_T": T,
            "_latency": latency, "_latency_s": latency * T, "_step_state": None,
            "_gates": None, "_memo": [None]}


@dataclass
class Follower:
    """One follower's controller: feed it each camera frame's measurement, get ``(v, omega)``.

    Example, in a robot loop running at camera rate::

        ctrl = Follower.from_desired_pixel(camera, (474.0, 32.1), h_sign=-1, frame_rate_hz=30,
                                           latency_frames=1, v_max=0.22, omega_max=2.0)   # the sampled law
        # or the very controller `visform run` runs for robot R2:  Follower.from_scenario("scn.toml", "R2")
        while True:
            m, n, stamp = detect_ball(frame)      # pixels (None when not found); the image's capture stamp (s)
            v, omega, info = ctrl.update((m, n), capture_time=stamp)    # stamps in any epoch (time.time(), ROS)

    The time base (:func:`~visform.control.loop.step_k`'s, the simulators' and the ROS node's: one definition):
    the law's time ``t`` is the present frame's, when its command goes out, counted from the first frame
    (``t = k T`` at frame ``k``); the measurement it acts on was captured ``latency_frames`` frames earlier, at
    ``t - latency_frames T``. See :meth:`update`.

    Everything at the edges (lost ball, non-finite or out-of-image input, the error outside
    the funnel, the limits) is decided in :func:`~visform.control.loop.step_k`, as in the simulators;
    the stamps (duplicate, backwards, gaps) in :meth:`update`. The limits ``v_max`` and ``omega_max``, the
    frame rate and the latency are required; the law defaults to ``"sampled"``, the transformation to
    ``"centered"`` (no steady-state bias; ``transform="paper"`` for the paper's).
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
    _T: float = field(init=False, repr=False, default=0.0)  # the record's frame period
    _latency_s: float = field(init=False, repr=False, default=0.0)  # latency_frames T (the record's frame period)
    _origin: float = field(init=False, repr=False, default=0.0)  # the present time of the law's frame 0 (update)
    _memo: Any = field(init=False, repr=False, default=None)  # [(state array, FollowerInfo) of the last step]
    _gates: Any = field(init=False, repr=False, default=None)  # the predictions after the last latency + 1 steps
    _t_prev: Any = field(init=False, repr=False, default=None)  # the state's t_prev field (a view)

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
        k1: ArrayLike = _CONTROLLER.k1,
        k2: ArrayLike = _CONTROLLER.k2,
        gamma: float = _CONTROLLER.gamma,
        rho_inf_px: float = _CONTROLLER.rho_inf_px,
        decay: float = _CONTROLLER.decay,
        height_bounds: ArrayLike = _CONTROLLER.height_bounds,
        # not [controller]'s "paper"s on purpose: a scenario file reproduces the paper (its figures, its bias), a
        # robot wants the bias-free transformation (docs/errata.md, 2) and a law stable at camera rate
        transform: str = "centered",
        funnel: str = _CONTROLLER.funnel,
        frame_rate_hz: float | None = None,
        latency_frames: int | None = None,
        law: str = "sampled",
        **loop: Any,
    ) -> Follower:
        """Controller for the desired normalized feature ``s* = (p*, q*)``.

        ``frame_rate_hz`` (Hz) and ``latency_frames`` (from an image's capture to its command, 0 if within the
        frame) are required: nothing is assumed about the camera. The law defaults to ``"sampled"`` (the paper's,
        ``law="paper"``, is unstable at camera rate: docs/sampled.md), the transformation to ``"centered"``, the
        rest to a scenario file's (:class:`~visform.scenario.schema.ControllerConfig`). ``loop`` takes
        the other keywords of :func:`visform.control.loop.make_loop_params` (``a_max``, ``alpha_max``,
        ``on_lost``, ``max_lost_frames``, ``noise_px``, ``lam_true``, ``leader_speed`` (default ``v_max``; the
        certified law needs it given), ``velocity_lag_s`` or ``velocity_loop`` (``[limits]``'s), ...). Every
        argument is checked, by the scenario files' validator where it is a scenario key: a ValueError names it.
        :meth:`from_scenario` builds a scenario file's controller instead."""
        _required(frame_rate_hz, latency_frames)
        c = _checked(ControllerConfig, k1=k1, k2=k2, gamma=gamma, rho_inf_px=rho_inf_px, decay=decay,
                     height_bounds=height_bounds, transform=transform, funnel=funnel, law=law,
                     **{k: loop.pop(k) for k in _CONTROLLER_LOOP_KEYS if k in loop})
        sim = _checked(SimConfig, frame_rate_hz=frame_rate_hz, latency_frames=latency_frames)
        lim = _limits(v_max, omega_max, loop)
        s = _desired(camera, s_star, h_sign, c)
        if loop.get("leader_speed") is None:
            if law_info(c.law).certifies:
                raise ValueError(f"leader_speed: law {c.law!r} needs the bound on the leader's speed (m/s) it "
                                 "certifies")
            loop["leader_speed"] = lim.v_max  # a leader faster than the follower could not be followed
        ppc = make_params(s, camera.fov(), k1=c.k1, k2=c.k2, gamma=c.gamma, rho_inf=c.rho_inf_px / camera.focal,
                          decay=c.decay, height_bounds=c.height_bounds, h_sign=h_sign, transform=c.transform,
                          funnel_kind=c.funnel)
        T = 1.0 / sim.frame_rate_hz
        params = make_loop_params(
            ppc[None], camera.focal, frame_period=T, law=c.law, latency_frames=sim.latency_frames,
            v_max=lim.v_max, omega_max=lim.omega_max, a_max=lim.a_max, alpha_max=lim.alpha_max,
            on_lost=c.on_lost, max_lost_frames=c.max_lost_frames, bandwidth=c.bandwidth, drift_psd=c.drift_psd,
            ibvs_gain=c.ibvs_gain, sd_threshold=c.sd_threshold, cbf_alpha=c.cbf_alpha, **loop)
        return cls(camera, params, initial_state(params), T)

    @classmethod
    def from_desired_pixel(cls, camera: Camera, pixel: ArrayLike, **kw: Any) -> Follower:
        """Controller for a desired ball pixel ``(m*, n*)`` (recorded with the follower at its desired pose)."""
        return cls.from_desired_feature(camera, camera.normalize(pixel), **kw)

    @classmethod
    def from_desired_position(cls, camera: Camera, position: ArrayLike, h: float, **kw: Any) -> Follower:
        """Controller for a desired leader position ``(x_d, y_d)`` in the follower frame, given h."""
        return cls.from_desired_feature(camera, desired_feature(position, h), h_sign=float(np.sign(h)), **kw)

    @classmethod
    def from_scenario(cls, scenario: Any, robot: str, sets: list[str] | None = None) -> Follower:
        """The controller ``visform run`` runs for follower ``robot`` of a sampled-mode scenario: a file's path, a
        shipped scenario's name (``paper_fig5_30hz``) or a loaded :class:`~visform.scenario.Scenario`, with
        ``sets`` (``KEY=VALUE`` strings, as ``--set``) applied first. The robot's record of
        ``Scenario.loop_params()``, the very record the simulators step (law, gains, funnel, lost-ball policy,
        limits, velocity loop, latency, frame rate, filter, declared bounds) and the scenario's camera. A robot
        that is not a follower, or a continuous-mode scenario (no frames to run), is a ValueError naming it."""
        from visform import scenario as scn
        from visform.shipped import resolve

        if isinstance(scenario, scn.Scenario):
            s = scenario if not sets else scn.from_dict(scn.apply_overrides(
                scenario.spec.model_dump(mode="json", exclude_none=True), list(sets)))
        else:
            s = scn.load(resolve(scenario), list(sets or []))
        if s.spec.sim.mode != "sampled":
            raise ValueError(f"sim.mode: scenario {s.name!r} is {s.spec.sim.mode!r}: visform run integrates it in "
                             "continuous time, with no frames; a robot runs per frame: sets=['sim.mode=\"sampled\"']")
        return cls.of_record(s, robot, "robot")

    @classmethod
    def of_record(cls, scenario: Any, robot: str, name: str = "robot") -> Follower:
        """The Follower of robot ``robot``'s record of ``scenario.loop_params()`` and the scenario's camera, in any
        ``sim.mode`` (:meth:`from_scenario` checks that first; the ROS node's core builds with this too)."""
        j = follower_index(scenario, robot, name)
        params = scenario.loop_params()[j:j + 1].copy()  # the follower's record, an array of one
        return cls(scenario.formation.camera, params, initial_state(params), 1.0 / scenario.spec.sim.frame_rate_hz)

    @property
    def lam_hat(self) -> float:
        """The current estimate of 1/h."""
        st = self.state[0]
        return float(st["x"][4] if law_info(self._records["law"][0]).filtered else st["lam_hat"])

    def predicted(self, state: np.ndarray | None = None) -> tuple[float, float]:
        """Where the law expects the ball at the next frame's capture, normalized (NaN: no estimate yet):
        the detector's gate (:class:`visform.vision.measure.LeaderTracker`). ``state``: an earlier copy of
        :attr:`state` to predict from (default: the current one)."""
        p, q = _predicted(self._records, self.state if state is None else state)
        return float(p), float(q)

    def gate(self) -> tuple[float, float]:
        """Where the law expects the ball in the next image to arrive, normalized (NaN: no estimate yet): the
        detector's gate (:class:`visform.vision.measure.LeaderTracker`), as the simulator computes it: the
        prediction made after the frame before that image's capture, ``latency_frames + 1`` steps ago."""
        gates = self._gates
        if gates is None or len(gates) < self._latency + 1:
            return math.nan, math.nan
        p, q = gates[0]
        return float(p), float(q)

    def update(self, measurement: ArrayLike | None, t: float | None = None, *, capture_time: float | None = None,
               normalized: bool = False) -> tuple[float, float, FollowerInfo]:
        """One frame: the ball's pixel ``(m, n)`` (normalized with ``normalized=True``; None if not found).

        Its time, exactly one of (seconds, any epoch: ``time.time()``, a ROS stamp, 0): ``capture_time``, the
        image's capture stamp; or ``t``, the present time, when the command returned goes out (the image was
        captured ``latency_frames`` frames earlier). Both or neither, or a stamp that is not a finite number: a
        ValueError naming them.

        The time base: the law's time is counted from the first frame, the present time of its frame 0. With
        ``t``, the first ``t`` is that frame: the law runs at ``t - first t``. With ``capture_time``, the first
        image is the first the law can act on, ``latency_frames`` frames after frame 0, as in the simulator
        (whose latency buffer is empty for its first ``latency_frames`` frames): its first call steps those
        frames with no measurement, then the image at ``(capture_time - first capture_time) + latency_frames T``.
        Subtracting the first stamp is exact in float64 for stamps within a factor 2 of it (Sterbenz: any epoch
        stamp); an epoch stamp of 1.7e9 s is itself rounded to 2.4e-7 s (its ulp), far below any frame period.

        Each stamp is placed against the previous frame's (the state's ``t_prev``, so a state put back resumes
        its own clock) in frame periods ``T``, rounded to the nearest: 0 (less than ``T / 2`` later, equal
        included) is a duplicate and before is backwards: nothing is stepped (the filter never steps twice for
        one frame), the previous frame's command and info come back with ``info.duplicate`` or
        ``info.backwards`` set. ``k > 1`` periods is a gap: its ``k - 1`` missing frames are stepped as lost
        (``info.skipped``), as if given None at ``t_prev + i T``, then this one. A gap of more than
        ``RESTART_AFTER_FRAMES`` frames restarts the controller (``info.restarted``; this stamp is its first).
        A fresh state (:func:`~visform.control.loop.initial_state`) starts a new time base at its first stamp.
        Against the previous stamp, not a grid: a camera off its declared rate (29.97 Hz declared 30) drifts
        nothing; stamp jitter of up to about ``T / 4`` either way (``(3/2 - r) / 2`` periods for a true period
        ``r T``) counts no false frame, but beyond it neighbours come less than ``T / 2`` apart (a real frame
        dropped as a duplicate) or more than ``3 T / 2`` (a frame stepped as lost): measured at uniform
        +-0.4 T jitter, 8 % and 11 % of frames (tests/test_robot_api.py, the jitter test).
        Anything that is not two finite numbers inside the image counts as lost."""
        if (t is None) == (capture_time is None):
            raise ValueError("update: give exactly one of t (the present frame's time, when the command goes out) "
                             "and capture_time (the pixel's capture stamp, t - latency_frames T), got "
                             + ("both" if t is not None else "neither"))
        z0, z1 = self._normalized(measurement, normalized)
        capture = capture_time is not None
        stamp: Any = capture_time if capture else t
        if type(stamp) is not float or stamp - stamp != 0.0:  # (a finite float passes as it is)
            stamp = _stamp("capture_time" if capture else "t", stamp)
        S = self.state
        if S is not self._step_state or S.shape != (1,) or S.dtype is not self._step_dtype or not S.flags.writeable:
            self._resolve(S)
        t_prev = float(self._t_prev[0])  # a view of the state's field: the last frame's time
        if t_prev != t_prev:  # NaN: a fresh state, this stamp is its first
            self._start(S, stamp, capture)
            t_prev = float(self._t_prev[0])
        now = (stamp - self._origin) + (self._latency_s if capture else 0.0)
        dt = now - t_prev  # NaN: nothing stepped yet (the first t, or no latency)
        if dt < self._T / 2:  # a duplicate (within half a period, equal included) or backwards: nothing stepped
            return self._ignored(S, duplicate=dt >= 0)
        if not dt >= 1.5 * self._T:  # the next frame (NaN: the first)
            return self._step_once(S, z0, z1, now)
        return self._after_gap(S, z0, z1, stamp, capture, now, t_prev)

    def _after_gap(self, S: np.ndarray, z0: float, z1: float, stamp: float, capture: bool, now: float,
                   t_prev: float) -> tuple[float, float, FollowerInfo]:
        """A frame more than one period after the last: the missing frames stepped as lost, then this one; or,
        after more than RESTART_AFTER_FRAMES of them, the controller started again at this stamp."""
        ratio = (now - t_prev) / self._T
        skipped = math.floor(ratio + 0.5) - 1 if math.isfinite(ratio) else sys.maxsize
        if skipped > RESTART_AFTER_FRAMES:
            self.state = S = initial_state(self._records)
            self._resolve(S)
            self._start(S, stamp, capture)
            return self._step_once(S, z0, z1, self._latency_s if capture else 0.0, skipped, True)
        for i in range(1, skipped + 1):
            self._step_once(S, math.nan, math.nan, t_prev + i * self._T)
        return self._step_once(S, z0, z1, now, skipped)

    def _normalized(self, measurement: Any, normalized: bool) -> tuple[float, float]:
        """The measurement as a normalized feature (NaN: not two numbers)."""
        z0 = z1 = math.nan
        if measurement is not None:
            try:
                items: Any = measurement  # anything: the unpacking and float() below check it
                m, n = items  # exactly two items: a scalar or a 1- or 3-tuple is not a pixel
                z0, z1 = float(m), float(n)
            except (TypeError, ValueError):
                z0 = z1 = math.nan
            if not normalized:
                cam = self.camera
                z0, z1 = (z0 - cam.cx) / cam.fx, (z1 - cam.cy) / cam.fy
        return z0, z1

    def _resolve(self, S: Any) -> None:
        """Check the state and resolve the compiled step for it."""
        # the compiled step reads S as the array it was resolved for: a replaced state, or one reshaped or
        # retyped in place, is checked and resolved again (S, not self.state, goes in: another thread may swap it)
        if not (isinstance(S, np.ndarray) and S.dtype == state_dtype(self._latency)
                and S.shape == (1,) and S.flags.c_contiguous and S.flags.writeable and S.flags.aligned):
            raise ValueError(f"state: a writeable (1,) array of state_dtype({self._latency}) (initial_state), "
                             f"got {type(S).__name__} {getattr(S, 'dtype', None)} {getattr(S, 'shape', None)}")
        self._step = entry_point(_update, self._records, S, 0.0, 0.0, 0.0)
        self._step_state, self._step_dtype, self._t_prev = S, S.dtype, S["t_prev"]

    def _start(self, S: np.ndarray, stamp: float, capture: bool) -> None:
        """A new time base at ``stamp``: with a capture stamp, the frames before the first image the law can act
        on (the simulator's empty latency buffer) are stepped with no measurement, at ``t = 0, T, ...``."""
        self._origin, self._gates = stamp, deque(maxlen=self._latency + 1)
        for i in range(self._latency if capture else 0):
            self._step_once(S, math.nan, math.nan, i * self._T)

    def _step_once(self, S: np.ndarray, z0: float, z1: float, t: float, skipped: int = 0,
                   restarted: bool = False) -> tuple[float, float, FollowerInfo]:
        """One compiled step at the law's time ``t``; the command and its info (kept for an ignored frame)."""
        v, omega, fields, flags, gate = self._step(self._records, S, z0, z1, t)
        cert = measured = None
        if self._certified:  # every frame of the certified law is certified or flagged (no box: UNCERTIFIED)
            cert, measured = not flags & UNCERTIFIED, not flags & UNMEASURED
        # tuple.__new__: a NamedTuple's own __new__ (a Python function of 16 arguments) costs twice as much
        info = _new_tuple(FollowerInfo, (*fields, cert, measured, False, False, skipped, restarted))
        self._memo[0] = (S, info)  # (a list's item: Follower.__setattr__ is a Python call per attribute set)
        gates = self._gates
        if gates is None:
            gates = self._gates = deque(maxlen=self._latency + 1)
        gates.append(gate)
        return float(v), float(omega), info

    def _ignored(self, S: np.ndarray, duplicate: bool) -> tuple[float, float, FollowerInfo]:
        """A duplicate or backwards stamp: nothing stepped; the command sent last and the last step's info,
        flagged (a state put back that this Follower has not stepped: its own numbers, the funnel at its time)."""
        st = S[0]
        last = self._memo[0]
        if last is not None and last[0] is S:
            info = last[1]
        else:
            lo, hi = law_funnel(self._records, float(st["t_prev"]))
            flags = int(st["flags"])
            nan2 = (math.nan, math.nan)
            info = FollowerInfo(False, False, False, self.lam_hat, nan2, nan2, (float(lo[0, 0]), float(lo[0, 1])),
                                (float(hi[0, 0]), float(hi[0, 1])), int(st["lost"]),
                                (float(st["cmd"][0]), float(st["cmd"][1])),
                                certified=not flags & UNCERTIFIED if self._certified else None,
                                measured=not flags & UNMEASURED if self._certified else None)
        return (float(st["cmd"][0]), float(st["cmd"][1]),
                info._replace(duplicate=duplicate, backwards=not duplicate, skipped=0, restarted=False))


def _stamp(name: str, value: Any) -> float:
    """A stamp as float seconds; a ValueError naming it when it is not a finite number."""
    try:
        x = float(value)
    except (TypeError, ValueError):
        x = math.nan
    if not math.isfinite(x):
        raise ValueError(f"{name}: a stamp is a finite number of seconds, got {value!r}")
    return x


def _limits(v_max: Any, omega_max: Any, loop: dict[str, Any]) -> LimitsConfig:
    """``[limits]`` of a Follower's keywords (taken out of ``loop``; its velocity loop put back as a
    :class:`VelocityLoop`), checked by the scenario files' validator; the speed limits required."""
    vl = loop.pop("velocity_loop", None)  # [limits] velocity_loop: a table, or a VelocityLoop
    lim = _checked(LimitsConfig, v_max=v_max, omega_max=omega_max, a_max=loop.pop("a_max", None),
                   alpha_max=loop.pop("alpha_max", None), velocity_lag_s=loop.pop("velocity_lag_s", None),
                   velocity_loop=vl.as_toml() if isinstance(vl, VelocityLoop) else vl)
    if lim.velocity_loop is not None or lim.velocity_lag_s is not None:
        loop["velocity_loop"] = lim.loop()
    for k in ("v_max", "omega_max"):
        if getattr(lim, k) is None:
            raise ValueError(f"{k}: a Follower's commands are limited: give a number > 0, got None")
    return lim


def _required(frame_rate_hz: Any, latency_frames: Any) -> None:
    """The camera's timing, which a Follower never assumes: a ValueError naming what is missing."""
    for name, value, what in (("frame_rate_hz", frame_rate_hz, "the camera's frame rate in Hz (the law steps its "
                               "filter, funnel and rate limits by 1 / frame_rate_hz)"),
                              ("latency_frames", latency_frames, "the frames from an image's capture to its "
                               "command going out (0 if within the frame)")):
        if value is None:
            raise ValueError(f"{name}: required, {what}; a Follower assumes no camera timing")


def follower_index(scenario: Any, robot: str, name: str = "--robot") -> int:
    """The follower index (into ``scenario.formation.followers``) of robot ``robot``; a ValueError naming
    ``name`` (the argument that gave it) and the followers there are."""
    fm = scenario.formation
    followers = fm.follower_names
    if robot not in fm.names:
        raise ValueError(f"{name}: no robot named {robot!r} in scenario {scenario.name!r} "
                         f"(followers: {', '.join(followers)})")
    if robot not in followers:
        raise ValueError(f"{name}: {robot!r} has no leader in scenario {scenario.name!r}: it is driven, not a "
                         f"follower (followers: {', '.join(followers)})")
    return followers.index(robot)


__all__ = ["RESTART_AFTER_FRAMES", "Follower", "FollowerInfo", "follower_index"]
