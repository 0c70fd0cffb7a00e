"""The sampled-data run loop, compiled: every frame's camera, controller and motion, for one run or many.

One run of a formation at camera rate (docs/sampled.md, section 1): per frame k at ``t = k T``

1. each follower's camera: the true ball projected, (10) and (13), Gaussian pixel noise, rounding
   to the pixel grid, dropouts in bursts (:func:`geometric_pixel_k`, :func:`dropout_k`), and the
   measurement of ``latency`` frames ago handed to the controller;
2. the controller, :func:`visform.control.loop.step_k` per follower (:func:`control_frame_k`);
3. the command held over the frame's pieces (:class:`visform.sim.frames.Schedule`): every robot on
   its exact arc (1) (:func:`move_k`), the true state recorded and measured at the output times
   (:func:`sample_k`, :func:`visform.sim.metrics.accumulate_k`).

:func:`run_k` does all of it for the geometric detector model; the rendered and MuJoCo sources run
the same :func:`control_frame_k` and :func:`sample_k` from a Python frame loop
(:func:`visform.sim.frames.simulate_sampled_batch`). :func:`run_batch_k` runs independent runs in
parallel over the cores (a sweep), recording nothing but the metrics.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from visform.camera import feature_k, visible_k
from visform.control.certified import INCONSISTENT, UNCERTIFIED, UNMEASURED, lag_end_k, lag_mean_k
from visform.control.loop import (
    I_CLAMPED,
    I_LAM,
    I_SAT,
    I_SP,
    I_SQ,
    I_V,
    I_VALID,
    I_VRAW,
    I_W,
    I_WRAW,
    N_STEP,
    STEP_COLUMNS,
    step_k,
    store_step_k,
)
from visform.control.ppc import decay_k
from visform.geometry import Array, arc_turned_k, relative_k, wrap_k
from visform.jit import kernel, prange
from visform.sim.metrics import Sample, accumulate_k, reset_k

# columns of a frame's per-follower info: the step's outputs (visform.control.loop.Step), then the measurement
INFO_COLUMNS = (*STEP_COLUMNS, "z_p", "z_q")
N_INFO = len(INFO_COLUMNS)
I_ZP, I_ZQ = N_STEP, N_STEP + 1
# columns of a run's per-follower frame counts (float64: whole numbers, and two sums): lost, saturated, clamped
# frames; the certified law's uncertified, inconsistent and unmeasured (before the first valid measurement, counted in
# uncertified too) ones; the frames stepped; the index of the frame after the last uncertified one (every frame from
# it on certified: 0 when none was uncertified, the frames stepped when the last one was not); the chatter
# (:func:`count_change_k`): the frames whose command changed by a rate limit, the sums of the squared changes of v
# and omega from the frame before
(C_LOST, C_SAT, C_CLAMPED, C_UNCERTIFIED, C_INCONSISTENT, C_UNMEASURED, C_FRAMES, C_CERTIFIED_FROM,
 C_RATE_LIMITED, C_DV2, C_DW2) = range(11)
N_COUNTS = 11
RATE_LIMIT_TOL = 1e-9  # a change of at least (1 - RATE_LIMIT_TOL) a_max T counts as at the rate limit


class Tree(NamedTuple):
    """The formation's tree: follower j is robot ``fol[j]``, its leader robot ``lead[j]``; the driven robots."""

    fol: Array  # (F,) int
    lead: Array  # (F,) int
    driven: Array  # (R,) int


class Timeline(NamedTuple):
    """A run's frames and output samples: the pieces of :class:`visform.sim.frames.Schedule` (frame k holds its
    command over pieces ``start[k] <= e < start[k + 1]``) and the output times."""

    start: Array  # (frames + 1,) int
    dt: Array  # (E,) each piece's length
    driven: Array  # (E, R, 2) the driven robots' commands
    record: Array  # (E,) int: the output sample a piece ends on (-1: none)
    t_out: Array  # (n_out,) the output times
    tail: Array  # (n_out,) bool: the steady state's samples


class Sensor(NamedTuple):
    """The camera and the geometric detector model (in a batch, the last three one per run)."""

    cam: Array  # (fx, fy, cx, cy)
    fov: Array  # (2, 2) the image in normalized coordinates
    quantize: bool  # rounded to the pixel grid
    noise_px: float | Array  # the Gaussian pixel noise's standard deviation
    burst_len: int | Array  # frames of a dropout burst
    p_start: float | Array  # probability that a burst starts at a frame not in one


class Draws(NamedTuple):
    """A run's random numbers: standard normals of the pixel noise, uniforms of the dropouts."""

    noise: Array  # (frames, F, 2)
    unif: Array  # (frames, F)


class Record(NamedTuple):
    """What a recorded run stores at its output samples (empty arrays: nothing recorded)."""

    poses: Array  # (n_out, N, 3)
    cmd: Array  # (n_out, N, 2) the held commands
    rel: Array  # (n_out, F, 3) the true relative poses
    info: Array  # (n_out, F, N_INFO) the last frame's info


class Workspace(NamedTuple):
    """The arrays one run works in (:func:`workspace_k`)."""

    poses: Array  # (N, 3)
    heading: Array  # (N, 2) cosine and sine of the headings
    trig: Array  # (N, 3) the half turns of move_k
    u: Array  # (N, 2) the held commands
    ring: Array  # (F, L + 1, 2) the measurements of the last L + 1 frames
    bursts: Array  # (F,) dropout frames left
    z: Array  # (F, 2) the measurements given to the controllers
    info: Array  # (F, N_INFO)
    ua: Array  # (N, 2) the lagged velocities
    um: Array  # (N, 2) scratch
    dq: Array  # (N, N_DELAY) the dead time's state (lagged_move_k)


@kernel
def geometric_pixel_k(p: float, q: float, seen: bool, n0: float, n1: float, noise_px: float, quantize: bool,
                      fx: float, fy: float, cx: float, cy: float) -> tuple[float, float]:
    """The geometric detector model: the true pixel (6) plus Gaussian noise ``noise_px`` (standard normals
    ``n0, n1`` given), rounded to the pixel grid if ``quantize``; then normalized again (8)."""
    if not seen:
        p, q = 0.0, 0.0
    m = p * fx + cx + n0 * noise_px
    n = q * fy + cy + n1 * noise_px
    if quantize:
        m = np.rint(m)
        n = np.rint(n)
    return (m - cx) / fx, (n - cy) / fy


@kernel
def dropout_k(bursts: int, u: float, p_start: float, burst_len: int) -> tuple[bool, int]:
    """Dropouts in bursts: a burst of ``burst_len`` frames starts with probability ``p_start`` (uniform ``u``)
    at a frame not in a burst; returns ``(dropped, bursts left)``."""
    if bursts == 0 and u < p_start:
        bursts = burst_len
    return bursts > 0, max(bursts - 1, 0)


@kernel(inline=True)
def count_change_k(prm, counts, j: int, dv: float, dw: float) -> None:
    """The chatter of follower ``j``'s frame (parameter record ``prm``): its command changed by ``(dv, dw)`` from
    the frame before (from rest at the first frame). Counts the frame as rate-limited when ``|dv| >= a_max T
    (1 - RATE_LIMIT_TOL)`` or ``|dw| >= alpha_max T (1 - RATE_LIMIT_TOL)`` (an infinite limit, none declared,
    never), and adds ``dv^2``, ``dw^2`` to the sums (README, 'Metrics': rate-limited fraction, RMS change)."""
    T = prm["frame_period"]
    tol = 1.0 - RATE_LIMIT_TOL
    at_limit = abs(dv) >= prm["a_max"] * T * tol or abs(dw) >= prm["alpha_max"] * T * tol
    counts[j, C_RATE_LIMITED] += 1 if at_limit else 0
    counts[j, C_DV2] += dv * dv
    counts[j, C_DW2] += dw * dw


@kernel(inline=True)
def count_frame_k(counts, j: int, r, flags: int) -> None:
    """One frame of follower ``j`` into its counts (the ``C_*`` columns but the chatter's, :func:`count_change_k`):
    the :class:`~visform.control.loop.Step` ``r`` and the certified law's ``flags``
    (:mod:`visform.control.certified`)."""
    counts[j, C_LOST] += 0 if r.valid else 1
    counts[j, C_SAT] += 1 if r.saturated else 0
    counts[j, C_CLAMPED] += 1 if r.clamped else 0
    counts[j, C_UNCERTIFIED] += 1 if flags & UNCERTIFIED else 0
    counts[j, C_INCONSISTENT] += 1 if flags & INCONSISTENT else 0
    counts[j, C_UNMEASURED] += 1 if flags & UNMEASURED else 0
    counts[j, C_FRAMES] += 1
    if flags & UNCERTIFIED:
        counts[j, C_CERTIFIED_FROM] = counts[j, C_FRAMES]


@kernel
def control_frame_k(prm, st, z, t: float, info, counts) -> None:
    """:func:`visform.control.loop.step_k` for every follower on measurements ``z`` (F, 2);
    ``info`` (F, N_INFO) gets its outputs and the measurement (the ``I_*`` columns), ``counts`` (F, N_COUNTS) the
    lost, saturated, clamped frames, the certified law's uncertified, inconsistent and unmeasured ones, the frames
    and the frame from which every frame was certified (:func:`count_frame_k`), and the chatter
    (:func:`count_change_k`)."""
    for j in range(prm.shape[0]):
        v_prev, w_prev = st[j]["cmd"][0], st[j]["cmd"][1]  # the command sent at the frame before (0: at rest)
        r = step_k(prm[j], st[j], z[j, 0], z[j, 1], t)
        count_change_k(prm[j], counts, j, r.v - v_prev, r.omega - w_prev)
        store_step_k(info, j, r)
        info[j, I_ZP] = z[j, 0]
        info[j, I_ZQ] = z[j, 1]
        count_frame_k(counts, j, r, st[j]["flags"])  # the flags: written by the certified law alone


@kernel
def commanded_changes_k(prm, counts, prev, cmd) -> None:
    """:func:`count_change_k` for every follower of a frame whose commands ``cmd`` (F, 2) were given from outside
    (the ROS software in the loop); ``prev`` (F, 2) the commands held before them."""
    for j in range(prm.shape[0]):
        count_change_k(prm[j], counts, j, cmd[j, 0] - prev[j, 0], cmd[j, 1] - prev[j, 1])


@kernel
def set_heading_k(poses, heading) -> None:
    """The cosine and sine of every robot's heading, which :func:`move_k` then carries along the arcs."""
    for i in range(poses.shape[0]):
        heading[i, 0] = math.cos(poses[i, 2])
        heading[i, 1] = math.sin(poses[i, 2])


@kernel
def move_k(poses, heading, trig, u, dt: float) -> None:
    """Every robot on its arc (1) for ``dt`` with its command ``u`` (N, 2) held (:func:`arc_turned_k`).

    ``trig[i] = (h, sin h, cos h)`` keeps robot i's half turn: a frame's pieces mostly share their
    length and the command, so sin and cos are taken once per frame, not once per piece.
    """
    for i in range(poses.shape[0]):
        half = 0.5 * u[i, 1] * dt
        if half != trig[i, 0]:
            trig[i, 0] = half
            trig[i, 1] = math.sin(half)
            trig[i, 2] = math.cos(half)
        poses[i, 0], poses[i, 1], poses[i, 2], heading[i, 0], heading[i, 1] = arc_turned_k(
            poses[i, 0], poses[i, 1], poses[i, 2], heading[i, 0], heading[i, 1], u[i, 0], u[i, 1], dt,
            trig[i, 1], trig[i, 2])


LAG_SUBSTEP_S = 0.002  # a lagged follower's piece is moved in substeps no longer than this
N_DELAY = 6  # columns of a plant's dead-time state: the held command, the one before it, the time since it changed


@kernel
def loop_piece_k(h: float, g: float, d: float, tau: float, u: float, up: float, el: float,
                 ua: float) -> tuple[float, float]:
    """One channel of the velocity loop's member (V1) over a substep of ``h`` with the command ``u`` held since
    ``el`` s (``up`` before it), from the velocity ``ua``: ``(mean velocity over the substep, velocity at its
    end)``. The delayed command switches from ``g up`` to ``g u`` at ``d - el``; each part is the lag's exact mean
    and end (the law's own model, :func:`visform.control.certified.lag_mean_k`)."""
    s = d - el  # when the delayed command switches, from the substep's start
    if not s > 0:
        a, b = lag_mean_k(h, tau)
        return (a * g * u + b * ua) / h, lag_end_k(h, tau, g * u, ua)
    if s >= h:
        a, b = lag_mean_k(h, tau)
        return (a * g * up + b * ua) / h, lag_end_k(h, tau, g * up, ua)
    a1, b1 = lag_mean_k(s, tau)
    mid = lag_end_k(s, tau, g * up, ua)
    a2, b2 = lag_mean_k(h - s, tau)
    return (a1 * g * up + b1 * ua + a2 * g * u + b2 * mid) / h, lag_end_k(h - s, tau, g * u, mid)


@kernel
def lagged_move_k(prm, fol, poses, heading, trig, u, ua, um, dq, dt: float) -> None:
    """:func:`move_k` with every follower's velocity loop the member ``prm[j]["plant_loop"]`` (per channel gain, dead
    time, time constant) of its interval (V1), from its held command ``u``; ``ua`` (N, 2) the velocities (updated),
    ``um`` scratch, ``dq`` (N, :data:`N_DELAY`) the dead time's state (the held command, the one before it, the time
    since each channel's changed; a command that changes is seen at the piece it first appears in). Each substep
    moves on the arc of the substep's exact mean velocity (:func:`loop_piece_k`) plus the record's ``plant_offset``
    ((V1')'s disturbance; ``ua`` stays the member's). With no offset, lag, dead time or gain
    other than 1 anywhere: :func:`move_k` on ``u`` itself."""
    lagged = False
    for j in range(fol.shape[0]):
        m, off = prm[j]["plant_loop"], prm[j]["plant_offset"]
        for c in range(2):
            lagged = lagged or m[c, 2] > 0 or m[c, 1] > 0 or m[c, 0] != 1.0 or off[c] != 0.0
    if not lagged:
        move_k(poses, heading, trig, u, dt)
        for j in range(fol.shape[0]):
            ua[fol[j], 0], ua[fol[j], 1] = u[fol[j], 0], u[fol[j], 1]
        return
    for j in range(fol.shape[0]):
        f = fol[j]
        for c in range(2):
            if u[f, c] != dq[f, c]:
                dq[f, 2 + c], dq[f, c], dq[f, 4 + c] = dq[f, c], u[f, c], 0.0
    n = max(1, int(math.ceil(dt / LAG_SUBSTEP_S)))
    h = dt / n
    for i in range(poses.shape[0]):
        um[i, 0], um[i, 1] = u[i, 0], u[i, 1]
    for _ in range(n):
        for j in range(fol.shape[0]):
            f = fol[j]
            m, off = prm[j]["plant_loop"], prm[j]["plant_offset"]
            for c in range(2):
                um[f, c], ua[f, c] = loop_piece_k(h, m[c, 0], m[c, 1], m[c, 2], u[f, c], dq[f, 2 + c], dq[f, 4 + c],
                                                  ua[f, c])
                um[f, c] += off[c]  # (V1'): the robot's velocity within delta of the member's
                dq[f, 4 + c] += h
        move_k(poses, heading, trig, um, h)


@kernel(inline=True)
def sample_k(prm, h, tree, timeline, i: int, poses, heading, u, info, sensor, acc, rec) -> None:
    """Output sample ``i`` of the ``timeline``: each follower's true relative pose, measured (:func:`accumulate_k`)
    and, when ``rec`` (a :class:`Record`) is not empty, stored at its row ``i`` (poses (N, 3), held commands (N, 2),
    relative poses (F, 3), info)."""
    t, tail, last = timeline.t_out[i], timeline.tail[i], i == timeline.t_out.shape[0] - 1
    lead, fol = tree.lead, tree.fol
    d0 = d1 = 0.0
    for j in range(prm.shape[0]):
        a, f = lead[j], fol[j]
        x, y = relative_k(poses[a, 0], poses[a, 1], poses[f, 0], poses[f, 1], heading[f, 0], heading[f, 1])
        if j == 0 or prm[j]["decay"][0] != prm[j - 1]["decay"][0] or prm[j]["decay"][1] != prm[j - 1]["decay"][1]:
            d0, d1 = decay_k(prm[j], t)  # followers mostly share l: one exponential per sample
        smp = Sample(x, y, u[f, 0], u[f, 1], info[j, I_CLAMPED] > 0, info[j, I_LAM], tail, last)
        accumulate_k(acc[j], prm[j], h[j], d0, d1, smp, sensor.cam[0], sensor.cam[1], sensor.fov)
        if rec.poses.shape[0] > 0:
            rec.rel[i, j, 0] = x
            rec.rel[i, j, 1] = y
            rec.rel[i, j, 2] = wrap_k(poses[a, 2] - poses[f, 2])
            for c in range(N_INFO):
                rec.info[i, j, c] = info[j, c]
    if rec.poses.shape[0] > 0:
        for n in range(poses.shape[0]):
            for c in range(3):
                rec.poses[i, n, c] = poses[n, c]
            rec.cmd[i, n, 0] = u[n, 0]
            rec.cmd[i, n, 1] = u[n, 1]


NO_RECORD = Record(np.empty((0, 0, 3)), np.empty((0, 0, 2)), np.empty((0, 0, 3)), np.empty((0, 0, N_INFO)))


@kernel(allocates=True)
def workspace_k(F: int, N: int, L: int) -> Workspace:
    """The arrays one run works in (:func:`run_k` allocates nothing itself)."""
    return Workspace(np.empty((N, 3)), np.empty((N, 2)), np.empty((N, 3)), np.empty((N, 2)), np.empty((F, L + 1, 2)),
                     np.empty(F, np.int64), np.empty((F, 2)), np.empty((F, N_INFO)), np.empty((N, 2)),
                     np.empty((N, 2)), np.empty((N, N_DELAY)))


@kernel
def reset_delay_k(dq, i: int) -> None:
    """Robot ``i``'s dead-time state at rest: the command 0 held, and 0 before it, since ever."""
    for c in range(2):
        dq[i, c], dq[i, 2 + c], dq[i, 4 + c] = 0.0, 0.0, math.inf


@kernel
def _start_run(poses0, acc, counts, ws) -> None:
    """A run's start: the robots at ``poses0`` at rest, no measurement yet, the metrics and counts reset."""
    for i in range(poses0.shape[0]):
        for c in range(3):
            ws.poses[i, c] = poses0[i, c]
        ws.trig[i, 0], ws.trig[i, 1], ws.trig[i, 2] = 0.0, 0.0, 1.0  # h = 0: sin 0, cos 0
        ws.u[i, 0], ws.u[i, 1] = 0.0, 0.0
        ws.ua[i, 0], ws.ua[i, 1] = 0.0, 0.0
        reset_delay_k(ws.dq, i)
    set_heading_k(ws.poses, ws.heading)
    for j in range(acc.shape[0]):
        ws.bursts[j] = 0
        for c in range(N_INFO):
            ws.info[j, c] = 0.0
        for r in range(ws.ring.shape[1]):
            ws.ring[j, r, 0], ws.ring[j, r, 1] = math.nan, math.nan
        reset_k(acc[j])
        for c in range(N_COUNTS):
            counts[j, c] = 0


@kernel(inline=True)
def camera_frame_k(k: int, h, tree, sensor, draws, ws) -> None:
    """Frame ``k``'s cameras with the geometric detector model (:func:`geometric_pixel_k`, :func:`dropout_k`): each
    follower's measurement into the ring of the last L + 1 frames, the one of L frames ago into ``ws.z`` (NaN
    before the first)."""
    poses, heading, ring, bursts, z = ws.poses, ws.heading, ws.ring, ws.bursts, ws.z
    cam, fov = sensor.cam, sensor.fov
    L = ring.shape[1] - 1
    slot = k % (L + 1)
    oldest = (slot + 1) % (L + 1)  # the measurement taken L frames ago
    for j in range(tree.fol.shape[0]):
        a, f = tree.lead[j], tree.fol[j]
        x, y = relative_k(poses[a, 0], poses[a, 1], poses[f, 0], poses[f, 1], heading[f, 0], heading[f, 1])
        p, q = feature_k(x, y, h[j])
        seen = visible_k(x, p, q, fov[0, 0], fov[0, 1], fov[1, 0], fov[1, 1])
        zp, zq = geometric_pixel_k(p, q, seen, draws.noise[k, j, 0], draws.noise[k, j, 1], sensor.noise_px,
                                   sensor.quantize, cam[0], cam[1], cam[2], cam[3])
        dropped, bursts[j] = dropout_k(bursts[j], draws.unif[k, j], sensor.p_start, sensor.burst_len)
        if seen and not dropped:
            ring[j, slot, 0], ring[j, slot, 1] = zp, zq
        else:
            ring[j, slot, 0], ring[j, slot, 1] = math.nan, math.nan
        z[j, 0] = ring[j, oldest, 0] if k >= L else math.nan
        z[j, 1] = ring[j, oldest, 1] if k >= L else math.nan


@kernel(inline=True)
def hold_frame_k(prm, h, k: int, tree, timeline, sensor, acc, rec, ws) -> None:
    """Frame ``k``'s commands held over its pieces: the driven robots' commands set, every robot moved
    (:func:`lagged_move_k`), the output samples taken (:func:`sample_k`)."""
    u = ws.u
    for e in range(timeline.start[k], timeline.start[k + 1]):
        if timeline.dt[e] > 0:
            for d in range(tree.driven.shape[0]):
                u[tree.driven[d], 0] = timeline.driven[e, d, 0]
                u[tree.driven[d], 1] = timeline.driven[e, d, 1]
            lagged_move_k(prm, tree.fol, ws.poses, ws.heading, ws.trig, u, ws.ua, ws.um, ws.dq, timeline.dt[e])
        i = timeline.record[e]
        if i >= 0:
            sample_k(prm, h, tree, timeline, i, ws.poses, ws.heading, u, ws.info, sensor, acc, rec)


@kernel
def run_k(prm, st, h, poses0, tree, timeline, sensor, draws, acc, counts, rec, ws) -> None:
    """One run with the geometric detector model through every frame (module docstring).

    ``prm``, ``st`` (F,) parameter and state records, ``h`` (F,) the true heights, ``poses0`` (N, 3), the
    :class:`Tree`, :class:`Timeline`, :class:`Sensor` and :class:`Draws` of the run (the noise truncated by
    :func:`visform.sim.frames.truncate_noise`); ``acc`` (F,) metrics, ``counts`` (F, N_COUNTS) frame counts,
    ``rec`` the :class:`Record` to store the output samples in (:data:`NO_RECORD`: none); ``ws`` its
    :func:`workspace_k`.
    """
    T = prm[0]["frame_period"]
    _start_run(poses0, acc, counts, ws)
    for k in range(timeline.start.shape[0] - 1):
        camera_frame_k(k, h, tree, sensor, draws, ws)
        control_frame_k(prm, st, ws.z, k * T, ws.info, counts)
        for j in range(tree.fol.shape[0]):
            ws.u[tree.fol[j], 0] = ws.info[j, I_V]
            ws.u[tree.fol[j], 1] = ws.info[j, I_W]
        hold_frame_k(prm, h, k, tree, timeline, sensor, acc, rec, ws)


@kernel(allocates=True)
def _run_of_batch(b: int, prm, st, h, poses0, tree, timeline, sensor, draws, acc, counts) -> None:
    """Run ``b`` of a batch (:func:`run_batch_k`) through :func:`run_k`, in a workspace of its own."""
    F, N, L = tree.fol.shape[0], poses0.shape[1], st[0, 0]["hist"].shape[0] - 1
    sb = Sensor(sensor.cam, sensor.fov, sensor.quantize, sensor.noise_px[b], sensor.burst_len[b], sensor.p_start[b])
    e3 = np.empty((0, 0, 3))
    none = Record(e3, np.empty((0, 0, 2)), e3, np.empty((0, 0, N_INFO)))
    run_k(prm[b], st[b], h[b], poses0[b], tree, timeline, sb, Draws(draws.noise[b], draws.unif[b]), acc[b],
          counts[b], none, workspace_k(F, N, L))


@kernel(parallel=True, allocates=True)
def run_batch_k(prm, st, h, poses0, tree, timeline, sensor, draws, acc, counts) -> None:
    """:func:`run_k` for B independent runs (leading axis B everywhere, and of the sensor's noise_px, burst_len
    and p_start), in parallel, metrics only."""
    for b in prange(prm.shape[0]):
        _run_of_batch(b, prm, st, h, poses0, tree, timeline, sensor, draws, acc, counts)


@kernel(allocates=True)
def run_serial_k(prm, st, h, poses0, tree, timeline, sensor, draws, acc, counts) -> None:
    """:func:`run_batch_k` one run after the other (one call from Python: numba's dispatcher types a named tuple's
    arrays one by one in Python, tens of microseconds a call)."""
    for b in range(prm.shape[0]):
        _run_of_batch(b, prm, st, h, poses0, tree, timeline, sensor, draws, acc, counts)


__all__ = ["C_CERTIFIED_FROM", "C_CLAMPED", "C_DV2", "C_DW2", "C_FRAMES", "C_INCONSISTENT", "C_LOST",
           "C_RATE_LIMITED", "C_SAT", "C_UNCERTIFIED", "C_UNMEASURED", "I_CLAMPED", "I_LAM", "I_SAT",
           "I_SP", "I_SQ", "I_V", "I_VALID", "I_VRAW", "I_W", "I_WRAW", "I_ZP", "I_ZQ", "INFO_COLUMNS",
           "N_COUNTS", "N_INFO", "NO_RECORD", "RATE_LIMIT_TOL", "Draws", "Record", "Sensor", "Timeline",
           "Tree", "Workspace", "commanded_changes_k", "control_frame_k", "count_change_k", "count_frame_k",
           "dropout_k", "geometric_pixel_k", "lagged_move_k", "loop_piece_k", "move_k", "reset_delay_k",
           "run_batch_k", "run_k", "run_serial_k", "sample_k", "set_heading_k", "workspace_k"]
