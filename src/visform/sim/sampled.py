"""Sampled-data simulation: the controller runs once per camera frame, the command is held.

Between frames every robot moves on its exact unicycle arc (1) (driven robots split
their arcs at the breakpoints of their profile), and the true state is recorded at
the output rate, so a violation between frames is seen. Per frame, for each follower:

1. the true ball is projected (10), (13); if it is behind the camera or outside the
   image nothing is detected;
2. the detector's pixel gets Gaussian noise (``noise_px``, seeded), is rounded to the
   pixel grid if ``quantize``, and is dropped in bursts of ``dropout_burst_frames``
   frames so that a fraction ``dropout_prob`` of the frames is lost in the long run;
3. the controller receives the measurement captured ``latency_frames`` frames earlier
   and runs :func:`visform.control.loop.loop_step` (law, lost ball, limits).
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from visform import funnel
from visform.camera import visible
from visform.control.loop import LAWS, LoopParams, initial_state, loop_step
from visform.formation import Formation
from visform.geometry import Array, unicycle_arc
from visform.results import SimulationResult
from visform.sim.continuous import output_times


@dataclass(frozen=True)
class MeasurementModel:
    noise_px: float = 0.0
    quantize: bool = False
    dropout_prob: float = 0.0  # long-run fraction of frames lost
    dropout_burst_frames: int = 1
    source: str = "geometric"  # "rendered": draw the camera image, detect the ball; "mujoco": MuJoCo physics and images
    ball_radius: float = 0.04
    image_noise: float = 2.0
    blur_px: float = 0.0

    def burst_start_prob(self) -> float:
        """Probability that a burst starts at a frame not in a burst, for a lost fraction ``dropout_prob``.

        A burst of N frames after a geometric wait with start probability p loses the
        fraction ``N p / (N p + 1 - p)``; solved for p.
        """
        f, n = self.dropout_prob, self.dropout_burst_frames
        return 0.0 if f <= 0 else f / (n * (1 - f) + f)


def simulate_sampled(
    formation: Formation,
    loop: LoopParams,
    poses0: Array,
    duration: float,
    *,
    frame_rate_hz: float,
    output_rate_hz: float = 100.0,
    measurement: MeasurementModel = MeasurementModel(),
    rng: np.random.Generator | None = None,
    name: str = "",
    progress: Callable[[float], None] | None = None,
) -> SimulationResult:
    """Run the formation at camera rate from ``poses0`` (N, 3); see the module docstring."""
    rng = np.random.default_rng(0) if rng is None else rng
    cam = formation.camera
    fov = cam.fov()
    fol = formation.followers
    nF = len(fol)
    n = len(formation.names)
    T = 1.0 / frame_rate_hz
    n_frames = int(np.ceil(duration * frame_rate_hz - 1e-9))
    t_out = output_times(duration, output_rate_hz)
    out_poses = np.empty((len(t_out), n, 3))
    out_cmd = np.zeros((len(t_out), n, 2))
    out_lam = np.empty((len(t_out), nF))
    out_clamped = np.zeros((len(t_out), nF), bool)
    bursts = np.zeros(nF, int)
    p_start = measurement.burst_start_prob()
    buffer: deque = deque([np.full((nF, 2), np.nan)] * loop.latency, maxlen=loop.latency + 1)
    if measurement.source == "rendered":
        from visform.camera import camera_point
        from visform.vision.detect import BallDetector
        from visform.vision.render import Renderer, Sphere

        renderer = Renderer(cam, noise_sigma=measurement.image_noise, blur_sigma_px=measurement.blur_px,
                            seed=int(rng.integers(1 << 31)))
        detectors = [BallDetector(cam) for _ in range(nF)]
    plant = None
    if measurement.source == "mujoco":
        from visform.sim.mujoco_plant import MujocoPlant
        from visform.vision.detect import BallDetector

        plant = MujocoPlant(formation, poses0, measurement.ball_radius)
        detectors = [BallDetector(cam) for _ in range(nF)]
    state = initial_state(loop)
    counts = {"lost": np.zeros(nF, int), "saturated": np.zeros(nF, int), "clamped": np.zeros(nF, int)}
    breaks = formation.breakpoints(duration)
    poses = np.asarray(poses0, float).copy() if plant is None else plant.poses()
    k_out = 0
    wall0 = time.perf_counter()
    for k in range(n_frames):
        t0 = k * T
        t1 = min((k + 1) * T, duration)
        # ---- camera and detector ----
        rel, s_true = formation.observe(poses)
        seen = visible(rel, s_true, fov)
        noise = rng.standard_normal((nF, 2)) * measurement.noise_px
        u_drop = rng.random(nF)
        if plant is not None:
            pix = np.array([detectors[j].detect(plant.render(formation.names[fol[j]])).center for j in range(nF)])
            seen = np.isfinite(pix).all(axis=1)
        elif measurement.source == "rendered":
            # the follower's camera image, the ball found in it (the detector decides what is seen)
            P = camera_point(rel, formation.height)
            pix = np.full((nF, 2), np.nan)
            for j in range(nF):
                if P[j, 2] > measurement.ball_radius:
                    img = renderer.render([Sphere(tuple(P[j]), measurement.ball_radius)], poses[fol[j]])
                    d = detectors[j].detect(img)
                    pix[j] = d.center
            seen = np.isfinite(pix).all(axis=1)
        else:
            pix = cam.to_pixel(np.where(seen[:, None], s_true, 0.0)) + noise
            if measurement.quantize:
                pix = np.round(pix)
        start = (bursts == 0) & (u_drop < p_start)
        bursts = np.where(start, measurement.dropout_burst_frames, bursts)
        dropped = bursts > 0
        bursts = np.maximum(bursts - 1, 0)
        buffer.append(np.where((seen & ~dropped)[:, None], cam.normalize(pix), np.nan))
        z = buffer[0]
        # ---- controller ----
        cmd, state, info = loop_step(loop, state, z, t0, T)
        counts["lost"] += ~info.valid
        counts["saturated"] += info.saturated
        counts["clamped"] += info.clamped
        # ---- hold the command, move exactly, record the true state ----
        u = np.zeros((n, 2))
        u[fol] = cmd
        ts = t_out[(t_out >= t0 - 1e-12) & (t_out < t1 - 1e-12)] if k < n_frames - 1 else t_out[t_out >= t0 - 1e-12]
        marks = np.unique(np.concatenate([[t0], ts, breaks[(breaks > t0) & (breaks < t1)], [t1]]))
        tc = t0
        for tm in marks:
            if tm > tc:
                mid = 0.5 * (tc + tm)
                if len(formation.driven):
                    u[formation.driven] = formation.driven_velocity(mid)
                if plant is None:
                    poses = unicycle_arc(poses, u[:, 0], u[:, 1], tm - tc)
                else:
                    plant.advance(u, tm - tc)
                    poses = plant.poses()
                tc = tm
            if k_out < len(t_out) and abs(tm - t_out[k_out]) < 1e-9:
                out_poses[k_out] = poses
                uu = u.copy()
                if len(formation.driven):
                    uu[formation.driven] = formation.driven_velocity(tm)
                out_cmd[k_out] = uu
                out_lam[k_out] = info.lam_hat
                out_clamped[k_out] = info.clamped
                k_out += 1
        if progress is not None:
            progress(t1 / duration)
    wall = time.perf_counter() - wall0
    rel, s = formation.observe(out_poses)
    P = loop.ppc
    e = s - P.s_star
    rho = funnel.performance(t_out[:, None], P.rho_inf, P.C_lo, P.C_hi, P.decay)
    pl, pu = funnel.bounds(rho, P.C_lo, P.C_hi)
    sl_lo, sl_hi = funnel.per_side_bounds(t_out[:, None], P.rho_inf, P.C_lo, P.C_hi, P.decay)
    use_side = (loop.law == 1)[None, :, None]
    counts["frames"] = n_frames
    info = {"mode": "sampled", "frame_rate_hz": frame_rate_hz, "latency_frames": loop.latency,
            "frames": n_frames, "wall_s": wall, "noise_px": measurement.noise_px, "quantize": measurement.quantize,
            "dropout_prob": measurement.dropout_prob, "dropout_burst_frames": measurement.dropout_burst_frames,
            "source": measurement.source}
    return SimulationResult(
        name=name, formation=formation, t=t_out, poses=out_poses, rel=rel, s=s, e=e,
        lower=np.where(use_side, sl_lo, pl), upper=np.where(use_side, sl_hi, pu),
        lam_hat=out_lam, v=out_cmd[..., 0], omega=out_cmd[..., 1], clamped=out_clamped, info=info,
        paper_lower=pl, paper_upper=pu, counters=counts, laws=tuple(LAWS[i] for i in loop.law),
    )
