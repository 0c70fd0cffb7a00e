"""The sampled-data run loop, compiled: every frame's camera, controller and motion, for one run or many.

One run of a formation at camera rate (docs/sampled.md, section 1): per frame k at ``t = k T``

1. each follower's camera: the true ball projected, (10) and (13), Gaussian pixel noise, rounding
   to the pixel grid, dropouts in bursts (:func:`geometric_pixel_k`, :func:`dropout_k`), and the
   measurement of ``latency`` frames ago handed to the controller;
2. the controller, :func:`visform.control.loop.step_k` per follower (:func:`control_frame_k`);
3. the command held over the frame's pieces (:class:`visform.sim.sampled.Schedule`): every robot on
   its exact arc (1) (:func:`move_k`), the true state recorded and measured at the output times
   (:func:`sample_k`, :func:`visform.sim.metrics.accumulate_k`).

:func:`run_k` does all of it for the geometric detector model; the rendered and MuJoCo sources run
the same :func:`control_frame_k` and :func:`sample_k` from a Python frame loop
(:func:`visform.sim.sampled.simulate_sampled_batch`). :func:`run_batch_k` runs independent runs in
parallel over the cores (a sweep), recording nothing but the metrics.
"""

from __future__ import annotations

import math

import numpy as np

from visform.camera import feature_k, visible_k
from visform.control.certified import INCONSISTENT, UNCERTIFIED, UNMEASURED, lag_end_k, lag_mean_k
from visform.control.loop import step_k
from visform.control.ppc import decay_k
from visform.geometry import arc_turned_k, relative_k, wrap_k
from visform.jit import kernel, prange
from visform.sim.metrics import accumulate_k, reset_k

# columns of a frame's per-follower info: the step's outputs, then the measurement it was given
(I_V, I_W, I_VALID, I_SAT, I_CLAMPED, I_LAM, I_SP, I_SQ, I_VRAW, I_WRAW, I_ZP, I_ZQ) = range(12)
N_INFO = 12
# columns of a run's per-follower frame counts: lost, saturated, clamped frames; the certified law's uncertified,
# inconsistent and unmeasured (before the first valid measurement, counted in uncertified too) ones; the frames
# stepped; the index of the frame after the last uncertified one (every frame from it on certified: 0 when none was
# uncertified, the frames stepped when the last one was not)
(C_LOST, C_SAT, C_CLAMPED, C_UNCERTIFIED, C_INCONSISTENT, C_UNMEASURED, C_FRAMES, C_CERTIFIED_FROM) = range(8)
N_COUNTS = 8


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


@kernel
def control_frame_k(prm, st, z, t: float, info, counts) -> None:
    """:func:`visform.control.loop.step_k` for every follower on measurements ``z`` (F, 2);
    ``info`` (F, N_INFO) gets its outputs and ``counts`` (F, N_COUNTS) the lost, saturated, clamped frames, the
    certified law's uncertified, inconsistent and unmeasured ones (:mod:`visform.control.certified`), the frames and
    the frame from which every frame was certified (the ``C_*`` columns)."""
    for j in range(prm.shape[0]):
        r = step_k(prm[j], st[j], z[j, 0], z[j, 1], t)
        info[j, I_V], info[j, I_W], info[j, I_VALID], info[j, I_SAT], info[j, I_CLAMPED] = r[0], r[1], r[2], r[3], r[4]
        info[j, I_LAM], info[j, I_SP], info[j, I_SQ], info[j, I_VRAW], info[j, I_WRAW] = r[5], r[6], r[7], r[8], r[9]
        info[j, I_ZP] = z[j, 0]
        info[j, I_ZQ] = z[j, 1]
        counts[j, 0] += 0 if r[2] else 1
        counts[j, 1] += 1 if r[3] else 0
        counts[j, 2] += 1 if r[4] else 0
        flags = st[j]["flags"]  # written by the certified law alone
        counts[j, C_UNCERTIFIED] += 1 if flags & UNCERTIFIED else 0
        counts[j, C_INCONSISTENT] += 1 if flags & INCONSISTENT else 0
        counts[j, C_UNMEASURED] += 1 if flags & UNMEASURED else 0
        counts[j, C_FRAMES] += 1
        if flags & UNCERTIFIED:
            counts[j, C_CERTIFIED_FROM] = counts[j, C_FRAMES]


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


@kernel
def lagged_move_k(prm, fol, poses, heading, trig, u, ua, um, dt: float) -> None:
    """:func:`move_k` with every follower's velocity loop a first-order lag (``prm[j]["lag"]``, s per channel)
    from its held command ``u``; ``ua`` (N, 2) the velocities (updated), ``um`` scratch. Each substep moves on
    the arc of the substep's exact mean velocity. With no lag anywhere: :func:`move_k` on ``u`` itself."""
    lagged = False
    for j in range(fol.shape[0]):
        lagged = lagged or prm[j]["lag"][0] > 0 or prm[j]["lag"][1] > 0
    if not lagged:
        move_k(poses, heading, trig, u, dt)
        for j in range(fol.shape[0]):
            ua[fol[j], 0], ua[fol[j], 1] = u[fol[j], 0], u[fol[j], 1]
        return
    n = max(1, int(math.ceil(dt / LAG_SUBSTEP_S)))
    h = dt / n
    for i in range(poses.shape[0]):
        um[i, 0], um[i, 1] = u[i, 0], u[i, 1]
    for _ in range(n):
        for j in range(fol.shape[0]):
            f = fol[j]
            for c in range(2):  # the lag's exact mean over the substep and its end (the law's own model)
                tau = prm[j]["lag"][c]
                a, b = lag_mean_k(h, tau)
                um[f, c] = (a * u[f, c] + b * ua[f, c]) / h
                ua[f, c] = lag_end_k(h, tau, u[f, c], ua[f, c])
        move_k(poses, heading, trig, um, h)


@kernel
def sample_k(prm, h, poses, heading, lead, fol, u, info, t: float, tail: bool, last: bool, cam, fov, acc, record: bool,
             rec: int, r_poses, r_cmd, r_rel, r_info) -> None:
    """An output sample: each follower's true relative pose, measured (:func:`accumulate_k`) and, with
    ``record``, stored at row ``rec`` (poses (N, 3), held commands (N, 2), relative poses (F, 3), info)."""
    d0 = d1 = 0.0
    for j in range(prm.shape[0]):
        a, f = lead[j], fol[j]
        x, y = relative_k(poses[a, 0], poses[a, 1], poses[f, 0], poses[f, 1], heading[f, 0], heading[f, 1])
        if j == 0 or prm[j]["decay"][0] != prm[j - 1]["decay"][0] or prm[j]["decay"][1] != prm[j - 1]["decay"][1]:
            d0, d1 = decay_k(prm[j], t)  # followers mostly share l: one exponential per sample
        accumulate_k(acc[j], prm[j], h[j], d0, d1, x, y, u[f, 0], u[f, 1], info[j, I_CLAMPED] > 0, info[j, I_LAM],
                     tail, last, cam[0], cam[1], fov)
        if record:
            r_rel[rec, j, 0] = x
            r_rel[rec, j, 1] = y
            r_rel[rec, j, 2] = wrap_k(poses[a, 2] - poses[f, 2])
            for c in range(N_INFO):
                r_info[rec, j, c] = info[j, c]
    if record:
        for i in range(poses.shape[0]):
            for c in range(3):
                r_poses[rec, i, c] = poses[i, c]
            r_cmd[rec, i, 0] = u[i, 0]
            r_cmd[rec, i, 1] = u[i, 1]


@kernel(allocates=True)
def workspace_k(F: int, N: int, L: int):
    """The arrays one run works in (:func:`run_k` allocates nothing itself)."""
    return (np.empty((N, 3)), np.empty((N, 2)), np.empty((N, 3)), np.empty((N, 2)), np.empty((F, L + 1, 2)),
            np.empty(F, np.int64), np.empty((F, 2)), np.empty((F, N_INFO)), np.empty((N, 2)), np.empty((N, 2)))


@kernel
def run_k(prm, st, h, poses0, fol, lead, driven, cam, fov, quantize, start, seg_dt, seg_drv, seg_rec, t_out, tail,
          noise, unif, noise_px: float, burst_len: int, p_start: float,
          acc, counts, record: bool, r_poses, r_cmd, r_rel, r_info, ws) -> None:
    """One run with the geometric detector model through every frame (module docstring).

    ``prm``, ``st`` (F,) parameter and state records, ``h`` (F,) the true heights, ``poses0`` (N, 3),
    ``cam = (fx, fy, cx, cy)``, the schedule's arrays, ``noise`` (frames, F, 2) standard normals (truncated
    by :func:`visform.sim.sampled.truncate_noise`) and
    ``unif`` (frames, F) uniforms of this run; ``acc`` (F,) metrics, ``counts`` (F, N_COUNTS) frame counts;
    ``ws`` its :func:`workspace_k`.
    """
    F, N = fol.shape[0], poses0.shape[0]
    T = prm[0]["frame_period"]
    L = st[0]["hist"].shape[0] - 1
    n_frames = start.shape[0] - 1
    poses, heading, trig, u, ring, bursts, z, info, ua, um = ws  # ring: the measurements of the last L + 1 frames
    for i in range(N):
        for c in range(3):
            poses[i, c] = poses0[i, c]
        trig[i, 0], trig[i, 1], trig[i, 2] = 0.0, 0.0, 1.0  # h = 0: sin 0, cos 0
        u[i, 0], u[i, 1] = 0.0, 0.0
        ua[i, 0], ua[i, 1] = 0.0, 0.0
    set_heading_k(poses, heading)
    for j in range(F):
        bursts[j] = 0
        for c in range(N_INFO):
            info[j, c] = 0.0
        for r in range(L + 1):
            ring[j, r, 0], ring[j, r, 1] = math.nan, math.nan
        reset_k(acc[j])
        for c in range(N_COUNTS):
            counts[j, c] = 0
    fx, fy, cx, cy = cam[0], cam[1], cam[2], cam[3]
    n_out = t_out.shape[0]
    for k in range(n_frames):
        t = k * T
        slot = k % (L + 1)
        oldest = (slot + 1) % (L + 1)  # the measurement taken L frames ago
        for j in range(F):
            a, f = lead[j], fol[j]
            x, y = relative_k(poses[a, 0], poses[a, 1], poses[f, 0], poses[f, 1], heading[f, 0], heading[f, 1])
            p, q = feature_k(x, y, h[j])
            seen = visible_k(x, p, q, fov[0, 0], fov[0, 1], fov[1, 0], fov[1, 1])
            zp, zq = geometric_pixel_k(p, q, seen, noise[k, j, 0], noise[k, j, 1], noise_px, quantize, fx, fy, cx, cy)
            dropped, bursts[j] = dropout_k(bursts[j], unif[k, j], p_start, burst_len)
            if seen and not dropped:
                ring[j, slot, 0], ring[j, slot, 1] = zp, zq
            else:
                ring[j, slot, 0], ring[j, slot, 1] = math.nan, math.nan
            z[j, 0] = ring[j, oldest, 0] if k >= L else math.nan
            z[j, 1] = ring[j, oldest, 1] if k >= L else math.nan
        control_frame_k(prm, st, z, t, info, counts)
        for j in range(F):
            u[fol[j], 0] = info[j, I_V]
            u[fol[j], 1] = info[j, I_W]
        for e in range(start[k], start[k + 1]):
            if seg_dt[e] > 0:
                for d in range(driven.shape[0]):
                    u[driven[d], 0] = seg_drv[e, d, 0]
                    u[driven[d], 1] = seg_drv[e, d, 1]
                lagged_move_k(prm, fol, poses, heading, trig, u, ua, um, seg_dt[e])
            rec = seg_rec[e]
            if rec >= 0:
                sample_k(prm, h, poses, heading, lead, fol, u, info, t_out[rec], tail[rec], rec == n_out - 1, cam, fov,
                         acc, record, rec, r_poses, r_cmd, r_rel, r_info)


@kernel(parallel=True, allocates=True)
def run_batch_k(prm, st, h, poses0, fol, lead, driven, cam, fov, quantize, start, seg_dt, seg_drv, seg_rec, t_out,
                tail, noise, unif, noise_px, burst_len, p_start, acc, counts) -> None:
    """:func:`run_k` for B independent runs (leading axis B everywhere), in parallel, metrics only."""
    e3 = np.empty((0, 0, 3))
    e2 = np.empty((0, 0, 2))
    ei = np.empty((0, 0, N_INFO))
    F, N, L = fol.shape[0], poses0.shape[1], st[0, 0]["hist"].shape[0] - 1
    for b in prange(prm.shape[0]):
        run_k(prm[b], st[b], h[b], poses0[b], fol, lead, driven, cam, fov, quantize, start, seg_dt, seg_drv, seg_rec,
              t_out, tail, noise[b], unif[b], noise_px[b], burst_len[b], p_start[b], acc[b], counts[b], False,
              e3, e2, e3, ei, workspace_k(F, N, L))
