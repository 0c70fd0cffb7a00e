"""The per-follower records the controller runs on: parameters, state, and the named modes.

One record per follower (a numpy structured dtype, which numba reads field by field):
:data:`PARAMS` holds everything the per-frame step needs (the law (25)-(27), the sampled law
(S1)-(S6), the IBVS baseline, the lost-ball mode, the limits, the frame period);
:func:`state_dtype` the state it carries from frame to frame. A batch of followers is an array
of records, of any shape; a robot's controller is an array of one.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from enum import IntEnum
from typing import NamedTuple

import numpy as np


class Law(IntEnum):
    """The law a follower runs (``controller.law``)."""

    PAPER = 0  # the paper's adaptive PPC-IBVS law (25)-(27)
    SAMPLED = 1  # visform's sampled-data law (S1)-(S6), docs/sampled.md
    IBVS = 2  # classic IBVS with the true h, no funnel: the baseline
    FUNNEL_SD = 3  # sampled-data funnel control (Lanza et al., arXiv 2303.00523), docs/baselines.md
    CBF = 4  # IBVS filtered by a sampled-data CBF keeping the ball in the image (Breeden et al.), docs/baselines.md
    CERTIFIED = 5  # the sampled law with a per-frame worst-case certificate (C1)-(C3), docs/certified.md


@dataclass(frozen=True)
class LawInfo:
    """What a law is and what it needs: the one place every check, builder and command reads it from
    (:data:`LAW_INFO`). The kernels branch on the :class:`Law` values themselves (numba reads no table)."""

    law: Law
    continuous: bool  # has a continuous-time form (continuous_law_k): runs with sim.mode = "continuous"
    filtered: bool  # runs the sampled law's filter (S2)-(S3) and funnel (S1); its estimate of 1/h is the filter's
    needs_true_h: bool  # a baseline given the true h: make_loop_params needs lam_true = 1/h
    needs_limits: bool  # bounds its worst case by the actuator limits: needs finite v_max and omega_max
    certifies: bool  # carries a per-frame certificate (flags), for a declared bound on the leader's speed
    compared: bool  # run by ``visform compare`` without --laws (where the scenario's mode runs it)
    summary: str  # one line: what it is

    @property
    def name(self) -> str:
        """The law's name in scenario files (``controller.law``)."""
        return self.law.name.lower()


LAW_INFO: dict[Law, LawInfo] = {i.law: i for i in (
    LawInfo(Law.PAPER, continuous=True, filtered=False, needs_true_h=False, needs_limits=False, certifies=False,
            compared=True, summary="the paper's adaptive PPC-IBVS law (25)-(27)"),
    LawInfo(Law.SAMPLED, continuous=False, filtered=True, needs_true_h=False, needs_limits=False, certifies=False,
            compared=True, summary="visform's sampled-data law (S1)-(S6)"),
    LawInfo(Law.IBVS, continuous=True, filtered=False, needs_true_h=True, needs_limits=False, certifies=False,
            compared=True, summary="classic IBVS with the true h, no funnel"),
    LawInfo(Law.FUNNEL_SD, continuous=False, filtered=False, needs_true_h=False, needs_limits=False, certifies=False,
            compared=False, summary="sampled-data funnel control (Lanza et al.)"),
    LawInfo(Law.CBF, continuous=True, filtered=False, needs_true_h=True, needs_limits=False, certifies=False,
            compared=False, summary="IBVS filtered by a sampled-data CBF (Breeden et al.)"),
    LawInfo(Law.CERTIFIED, continuous=False, filtered=True, needs_true_h=False, needs_limits=True, certifies=True,
            compared=False, summary="the sampled law with a per-frame worst-case certificate (C1)-(C3)"),
)}
assert tuple(LAW_INFO) == tuple(sorted(Law, key=int)), "one row per law, in value order"


def law_info(law: str | int | Law) -> LawInfo:
    """The row of :data:`LAW_INFO` of a law given by name (``"sampled"``) or value; a clear error on an unknown one."""
    got = [i for i in LAW_INFO.values() if (i.name == law if isinstance(law, str) else i.law == law)]
    if not got:
        raise ValueError(f"law must be one of {', '.join(f'{i.name} ({int(i.law)})' for i in LAW_INFO.values())}, "
                         f"got {law!r}")
    return got[0]


def law_names(**capabilities: bool) -> tuple[str, ...]:
    """The names of the laws (value order) whose :class:`LawInfo` has the given capabilities, e.g.
    ``law_names(continuous=True)``; all of them without any."""
    return tuple(i.name for i in LAW_INFO.values() if all(getattr(i, k) == v for k, v in capabilities.items()))


def law_mask(law, capability: str) -> np.ndarray:
    """Where the laws ``law`` (values, any shape) have ``capability``, a flag of :class:`LawInfo` (``"filtered"``)."""
    return np.isin(np.asarray(law), [int(i.law) for i in LAW_INFO.values() if getattr(i, capability)])


@dataclass(frozen=True)
class LoopDefaults:
    """The per-frame loop's defaults, one set: a scenario file's ``[controller]`` defaults
    (:class:`visform.scenario.schema.ControllerConfig` takes them from :data:`LOOP_DEFAULTS`), hence
    :class:`visform.control.Follower`'s, and :func:`visform.control.loop.make_loop_params`'. Declared here, next to
    the records they fill, since the control modules cannot import the scenario package (it imports them)."""

    law: str = "paper"
    on_lost: str = "hold"
    max_lost_frames: int = 25
    drift_psd: float = 0.01  # the sampled law's random-walk intensity of the leader's image drift
    ibvs_gain: float = 2.0  # the IBVS baseline's gain, 1/s
    sd_threshold: float = 0.5  # funnel_sd: activation threshold in (0, 1)
    cbf_alpha: float = 5.0  # cbf: class-K gain of the barrier, 1/s


LOOP_DEFAULTS = LoopDefaults()


class LeaderMotion(NamedTuple):
    """How a certified follower's leader may move besides its speed (docs/certified.md, section 2a), per follower or
    for all; None: unbounded (the observer is then off)."""

    accel: float | np.ndarray | None = None  # m/s^2
    turn_rate: float | np.ndarray | None = None  # rad/s
    jump: float | np.ndarray = 0.0  # m/s: the largest jump of its speed within the observer's span (steps)


class OnLost(IntEnum):
    """What a follower does while its ball is lost (``controller.on_lost``)."""

    STOP = 0  # zero command
    HOLD = 1  # repeat the last command (at most max_lost frames)
    COAST = 2  # the law on the predicted feature (at most max_lost frames)


def names(enum: type[IntEnum]) -> tuple[str, ...]:
    """The lower-case names of an enum's members, in value order (what scenario files say)."""
    return tuple(m.name.lower() for m in sorted(enum, key=int))


def index_of(enum: type[IntEnum], value) -> np.ndarray:
    """Names (or an array of names) -> int values of ``enum``; a clear error on an unknown name."""
    table = names(enum)
    arr = np.asarray(value)
    bad = sorted({str(v) for v in np.ravel(arr).tolist()} - set(table))
    if bad:
        raise ValueError(f"{enum.__name__.lower()} must be one of {', '.join(table)}, got {', '.join(map(repr, bad))}")
    return np.vectorize(table.index, otypes=[np.int64])(arr) if arr.size else np.zeros(arr.shape, np.int64)


_F2 = ("f8", (2,))
PARAMS = np.dtype([
    # the paper's law (16)-(27), per image coordinate where the field has 2 entries
    ("s_star", *_F2),  # desired normalized feature (p*, q*)
    ("C_lo", *_F2),  # (18)-(19): distances to the image edges
    ("C_hi", *_F2),
    ("rho_inf", *_F2),  # steady-state bound, normalized units
    ("rho_floor", *_F2),  # rho_inf / max(C_lo, C_hi), the limit of (17)
    ("decay", *_F2),  # l of (17)
    ("centered", "i8"),  # 1: the centered transformation (eps shifted so that e = 0 gives eps = 0), 0: the paper's
    ("hor_bound", "f8"),  # |q*| - m: the horizon-safe bound of q's funnel on the horizon's side (inf: none)
    ("k1", *_F2),  # diag K1
    ("k2", *_F2),  # diag K2
    ("gamma", "f8"),  # adaptation gain of (27)
    ("h_sign", "f8"),  # sgn(h), known (Assumption 3)
    ("lam_lo", "f8"),  # 1/h_max
    ("lam_hi", "f8"),  # 1/h_min
    # the per-frame loop
    ("law", "i8"),  # Law
    ("on_lost", "i8"),  # OnLost
    ("max_lost", "i8"),  # frames of hold/coast before stop
    ("latency", "i8"),  # frames between capture and use, known to the controller
    ("frame_period", "f8"),  # T, s: the rate limits and the sampled law use it, never a clock difference
    ("lam_hat0", "f8"),  # initial estimate of 1/h
    ("ibvs_gain", "f8"),  # IBVS baseline, 1/s
    ("lam_ibvs", "f8"),  # the true 1/h the IBVS baseline is given
    ("v_max", "f8"),  # limits (inf: none)
    ("omega_max", "f8"),
    ("a_max", "f8"),
    ("alpha_max", "f8"),
    # the sampled law (S1)-(S6)
    ("kappa", "f8"),  # per-frame contraction 1 - exp(-w_c T)
    ("funnel_margin", "f8"),  # the next predicted error is kept within this fraction of the funnel (S5)
    ("meas_var", *_F2),  # measurement noise variance, normalized units^2
    ("drift_psd", "f8"),  # random-walk intensity of the image drift d
    ("lam_psd", "f8"),  # random-walk intensity of lam = 1/h
    # the literature's sampled-data baselines (control/baselines.py, docs/baselines.md)
    ("sd_threshold", "f8"),  # funnel_sd: activation threshold lambda in (0, 1) of the normalized error e / psi
    ("sd_beta", *_F2),  # funnel_sd: magnitude of the safety branch, image velocity (normalized units/s)
    ("cbf_alpha", "f8"),  # cbf: the class-K function alpha(b) = cbf_alpha b, 1/s
    ("drift_bound", *_F2),  # both: bound on the image velocity the law does not command (leader, model), 1/s
    # the certified law's declared bounds (docs/certified.md); the velocity loop's interval model (V1) of
    # control.velocity_loop, [channel (v, omega), lo/hi]
    ("loop_gain", "f8", (2, 2)),  # steady gain
    ("loop_dead_time", "f8", (2, 2)),  # dead time, s (below a frame period)
    ("loop_tau", "f8", (2, 2)),  # time constant of the first-order lag, s (0: none)
    ("loop_disturbance", *_F2),  # (V1'): the velocity within this of a member's, (m/s, rad/s)
    ("leader_speed", "f8"),  # bound on the leader's speed, m/s
    ("leader_accel", "f8"),  # bound on the leader's acceleration, m/s^2 (inf: none; control/leader.py)
    ("leader_turn_rate", "f8"),  # bound on the leader's turn rate, rad/s (inf: none)
    ("leader_jump", "f8"),  # the largest jump of the leader's speed within the observer's span, m/s
    ("noise_bound", *_F2),  # hard bound on the measurement's error, normalized units
    ("cert_margin", *_F2),  # the least margin (C3) keeps from the funnel a frame on (certified.cert_margin_k)
    # the simulator's kinematic plant, read by no law: the member of the velocity loop it runs, [channel, (gain,
    # dead time s, tau s)] ([sim] velocity_loop_member)
    ("plant_loop", "f8", (2, 3)),
    ("plant_offset", *_F2),  # and (V1')'s disturbance it adds to the member's velocity, constant (m/s, rad/s)
], align=True)


N_OBS = 8  # frames the leader's observer keeps (control/leader.py)
MAX_LATENCY = 100  # frames of latency a controller takes at most (its state holds latency + 1 commands)


@functools.cache
def state_dtype(latency: int) -> np.dtype:
    """The record a follower's step carries between frames, for ``latency`` frames of latency.

    Cached: one dtype object per latency. numba's dispatcher recognizes an argument's record type quickly by
    the dtype object it has seen; each new (equal) dtype object cost every later call of a kernel on it about
    3 us of type resolution (measured: ``Follower.update`` of a second controller 4.4 us against 1.45 us)."""
    return np.dtype([
        ("t_prev", "f8"),  # time of the previous step (NaN before the first)
        ("lam_hat", "f8"),  # the paper law's estimate
        ("rate_prev", "f8"),  # its adaptation rate at the previous step
        ("cmd", "f8", (2,)),  # the last command sent
        ("lost", "i8"),  # consecutive frames without a valid measurement
        ("s_last", "f8", (2,)),  # last valid (or coasted) measurement, paper / ibvs
        ("x", "f8", (5,)),  # sampled law: [p, q, d_p, d_q, lam] at the last processed capture
        ("P", "f8", (5, 5)),  # its covariance
        ("x_now", "f8", (5,)),  # that estimate predicted to the present (latency compensation, S3)
        ("started", "?"),  # the filter has been initialized
        ("hist", "f8", (int(latency) + 1, 2)),  # the commands of the last latency + 1 frames, oldest first
        # the certified law (C1)-(C3)
        ("cmd_before", "f8", (2,)),  # the command of the frame before hist[0] (the dead time's)
        # the range of the velocity (the velocity loop's output, every member of its interval) at the start of each
        # hist frame, and now: [.., channel, lo/hi]
        ("ua_hist", "f8", (int(latency) + 1, 2, 2)),
        ("ua", "f8", (2, 2)),
        ("box", "f8", (2, 2)),  # the box of the present feature, [coordinate, lo/hi]
        ("mbox", "f8", (2, 2)),  # scratch: the measurement's box
        ("box_on", "?"),  # the box exists
        ("flags", "i8"),  # this frame's certificate flags (control.certified)
        ("lp", "f8", (12, 3)),  # scratch: the half-planes of (C3)
        # the leader's observer (L3)-(L4), control/leader.py: the last N_OBS + 1 captures' boxes, newest last
        ("ubox", "f8", (4,)),  # the box of u = w / h at the last capture (ux_lo, ux_hi, uy_lo, uy_hi)
        ("obs_n", "i8"),  # boxes kept (0: none, the prior)
        ("obs_box", "f8", (N_OBS + 1, 4)),  # the feature's box at each capture, (p_lo, p_hi, q_lo, q_hi)
        ("obs_own", "f8", (N_OBS, 4)),  # each frame's own move between them
        ("obs_enc", "f8", (N_OBS, 4)),  # each frame's enclosure
        ("obs_wm", "f8", (N_OBS,)),  # each frame's bound on |omega_a|
    ], align=True)
