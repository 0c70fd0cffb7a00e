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

from visform.camera import visible
from visform.control.loop import LAWS, LoopParams, initial_state, law_funnel, loop_step
from visform.formation import Formation
from visform.geometry import Array, unicycle_arc
from visform.results import SimulationResult
from visform.sim.continuous import output_times


@dataclass(frozen=True)
class MeasurementModel:
    """The detector's model. In a batch, the numeric fields may be arrays, one value per run."""

    noise_px: float | Array = 0.0
    quantize: bool = False
    dropout_prob: float | Array = 0.0  # long-run fraction of frames lost
    dropout_burst_frames: int | Array = 1
    source: str = "geometric"  # "rendered": draw the camera image, detect the ball; "mujoco": MuJoCo physics and images
    ball_radius: float = 0.04
    image_noise: float = 2.0
    blur_px: float = 0.0

    def burst_start_prob(self) -> Array:
        """Probability that a burst starts at a frame not in a burst, for a lost fraction ``dropout_prob``.

        A burst of N frames after a geometric wait with start probability p loses the
        fraction ``N p / (N p + 1 - p)``; solved for p.
        """
        f = np.asarray(self.dropout_prob, float)
        n = np.asarray(self.dropout_burst_frames, float)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(f > 0, f / (n * (1 - f) + f), 0.0)


def draw_noise(rng: np.random.Generator, n_frames: int, n_followers: int,
               out: tuple[Array, Array] | None = None) -> tuple[Array, Array]:
    """One run's random numbers, drawn at once: pixel noise (frames, F, 2) and dropout uniforms (frames, F).

    ``out``: two arrays of those shapes to draw into (the same numbers).
    """
    if out is None:
        return rng.standard_normal((n_frames, n_followers, 2)), rng.random((n_frames, n_followers))
    rng.standard_normal(out=out[0])
    rng.random(out=out[1])
    return out


def n_frames_of(duration: float, frame_rate_hz: float) -> int:
    return int(np.ceil(duration * frame_rate_hz - 1e-9))


@dataclass(frozen=True)
class Schedule:
    """How time advances between frames, the same for every run of a batch.

    Frame k holds its command over the pieces ``start[k] <= e < start[k + 1]``: piece e moves
    every robot on its arc for ``dt[e]`` (0: no motion) with the driven robots at
    ``driven[e]`` (R, 2), then records output sample ``record[e]`` (-1: none). Pieces end at
    the output times and at the driven robots' breakpoints, so nothing between frames is missed.
    """

    start: Array  # (frames + 1,) int
    dt: Array  # (E,)
    driven: Array  # (E, R, 2)
    record: Array  # (E,) int


def frame_schedule(formation: Formation, duration: float, frame_rate_hz: float, t_out: Array) -> Schedule:
    """The :class:`Schedule` of a run of ``duration`` at ``frame_rate_hz`` with output times ``t_out``."""
    T = 1.0 / frame_rate_hz
    n_frames = n_frames_of(duration, frame_rate_hz)
    breaks = formation.breakpoints(duration)
    R = len(formation.driven)
    start, dts, drv, rec = [0], [], [], []
    k_out = 0
    for k in range(n_frames):
        t0 = k * T
        t1 = min((k + 1) * T, duration)
        ts = t_out[(t_out >= t0 - 1e-12) & (t_out < t1 - 1e-12)] if k < n_frames - 1 else t_out[t_out >= t0 - 1e-12]
        marks = np.unique(np.concatenate([[t0], ts, breaks[(breaks > t0) & (breaks < t1)], [t1]]))
        tc = t0
        for tm in marks:
            dt = tm - tc if tm > tc else 0.0
            drv.append(formation.driven_velocity(0.5 * (tc + tm)) if dt > 0 and R else np.zeros((R, 2)))
            tc = tm if dt > 0 else tc
            dts.append(dt)
            if k_out < len(t_out) and abs(tm - t_out[k_out]) < 1e-9:
                rec.append(k_out)
                k_out += 1
            else:
                rec.append(-1)
        start.append(len(dts))
    return Schedule(np.array(start), np.array(dts), np.array(drv).reshape(len(dts), R, 2), np.array(rec))


def simulate_sampled(formation: Formation, loop: LoopParams, poses0: Array, duration: float, *,
                     rng: np.random.Generator | None = None, name: str = "", **batch_keywords) -> SimulationResult:
    """Run one formation at camera rate from ``poses0`` (N, 3): a batch of one of :func:`simulate_sampled_batch`,
    whose keywords (``frame_rate_hz``, ``output_rate_hz``, ``measurement``, ``progress``) it passes on."""
    rng = np.random.default_rng(0) if rng is None else rng
    return simulate_sampled_batch(formation_batch([formation]), _batch_field(loop), np.asarray(poses0, float)[None],
                                  duration, rngs=[rng], names=[name], **batch_keywords)[0]


def _batch_field(a):
    """Add a leading batch axis of one to every array of a (nested) NamedTuple; leave ints alone."""
    if isinstance(a, tuple) and hasattr(a, "_fields"):
        return type(a)(*(_batch_field(x) for x in a))
    return a[None] if isinstance(a, np.ndarray) else a


def formation_batch(formations: list[Formation]) -> Formation:
    """B formations with the same tree and driven motion as one Formation with batched params (B, F, ...)."""
    f0 = formations[0]
    for f in formations[1:]:
        if f.names != f0.names or (f.leader != f0.leader).any():
            raise ValueError("a batch needs formations with the same robots and tree")
    params = type(f0.params)(*(np.stack([getattr(f.params, k) for f in formations]) for k in f0.params._fields))
    return Formation(f0.names, f0.leader, f0.camera, params, np.stack([f.height for f in formations]), f0.profiles)


def take(formation: Formation, b: int) -> Formation:
    """Run ``b`` of a batched formation."""
    return Formation(formation.names, formation.leader, formation.camera,
                     type(formation.params)(*(a[b] for a in formation.params)), formation.height[b], formation.profiles)


def simulate_sampled_batch(
    formation: Formation,
    loop: LoopParams,
    poses0: Array,
    duration: float,
    *,
    frame_rate_hz: float,
    output_rate_hz: float = 100.0,
    measurement: MeasurementModel = MeasurementModel(),
    rngs: list[np.random.Generator],
    names: list[str] | None = None,
    progress: Callable[[float], None] | None = None,
) -> list[SimulationResult]:
    """B independent runs of one formation tree in lock-step (batch-first: (B, F, ...) everywhere).

    ``formation`` and ``loop`` carry parameters with a leading batch axis (:func:`formation_batch`),
    ``poses0`` is (B, N, 3), ``rngs`` one Generator per run (its numbers are drawn at once with
    :func:`draw_noise`, so a run's numbers do not depend on the batch it is in).
    """
    cam = formation.camera
    fov = cam.fov()
    fol = formation.followers
    B = poses0.shape[0]
    nF = len(fol)
    n = len(formation.names)
    T = 1.0 / frame_rate_hz
    n_frames = n_frames_of(duration, frame_rate_hz)
    t_out = output_times(duration, output_rate_hz)
    out_poses = np.empty((len(t_out), B, n, 3))
    out_cmd = np.zeros((len(t_out), B, n, 2))
    out_lam = np.empty((len(t_out), B, nF))
    out_clamped = np.zeros((len(t_out), B, nF), bool)
    drawn = [draw_noise(r, n_frames, nF) for r in rngs]
    noise_all = np.stack([d[0] for d in drawn], axis=1)  # (frames, B, F, 2)
    u_all = np.stack([d[1] for d in drawn], axis=1)  # (frames, B, F)
    noise_px = np.broadcast_to(np.asarray(measurement.noise_px, float), (B,))[:, None, None]
    burst_len = np.broadcast_to(np.asarray(measurement.dropout_burst_frames, int), (B,))[:, None]
    p_start = np.broadcast_to(measurement.burst_start_prob(), (B,))[:, None]
    bursts = np.zeros((B, nF), int)
    buffer: deque = deque([np.full((B, nF, 2), np.nan)] * loop.latency, maxlen=loop.latency + 1)
    plant = renderer = None
    if measurement.source in ("rendered", "mujoco"):
        if B != 1:
            raise ValueError(f"source = {measurement.source!r} runs one formation at a time")
        from visform.vision.detect import BallDetector

        detectors = [BallDetector(cam) for _ in range(nF)]
        if measurement.source == "rendered":
            from visform.camera import camera_point
            from visform.vision.render import Renderer, Sphere

            renderer = Renderer(cam, noise_sigma=measurement.image_noise, blur_sigma_px=measurement.blur_px,
                                seed=int(rngs[0].integers(1 << 31)))
        else:
            from visform.sim.mujoco_plant import MujocoPlant

            plant = MujocoPlant(take(formation, 0), poses0[0], measurement.ball_radius)
    state = initial_state(loop)
    counts = {"lost": np.zeros((B, nF), int), "saturated": np.zeros((B, nF), int), "clamped": np.zeros((B, nF), int)}
    sched = frame_schedule(formation, duration, frame_rate_hz, t_out)
    poses = np.asarray(poses0, float).copy() if plant is None else plant.poses()[None]
    driven = formation.driven
    wall0 = time.perf_counter()
    for k in range(n_frames):
        t0 = k * T
        # ---- camera and detector ----
        rel, s_true = formation.observe(poses)
        seen = visible(rel, s_true, fov)
        if plant is not None:
            pix = np.array([[detectors[j].detect(plant.render(formation.names[fol[j]])).center for j in range(nF)]])
            seen = np.isfinite(pix).all(axis=-1)
        elif renderer is not None:
            # the follower's camera image, the ball found in it (the detector decides what is seen)
            P = camera_point(rel, formation.height)
            pix = np.full((1, nF, 2), np.nan)
            for j in range(nF):
                if P[0, j, 2] > measurement.ball_radius:
                    img = renderer.render([Sphere(tuple(P[0, j]), measurement.ball_radius)], poses[0, fol[j]])
                    pix[0, j] = detectors[j].detect(img).center
            seen = np.isfinite(pix).all(axis=-1)
        else:
            pix = cam.to_pixel(np.where(seen[..., None], s_true, 0.0)) + noise_all[k] * noise_px
            if measurement.quantize:
                pix = np.round(pix)
        start = (bursts == 0) & (u_all[k] < p_start)
        bursts = np.where(start, burst_len, bursts)
        dropped = bursts > 0
        bursts = np.maximum(bursts - 1, 0)
        buffer.append(np.where((seen & ~dropped)[..., None], cam.normalize(pix), np.nan))
        z = buffer[0]
        # ---- controller ----
        cmd, state, info = loop_step(loop, state, z, t0, T)
        counts["lost"] += ~info.valid
        counts["saturated"] += info.saturated
        counts["clamped"] += info.clamped
        # ---- hold the command, move exactly, record the true state ----
        u = np.zeros((B, n, 2))
        u[:, fol] = cmd
        for e in range(sched.start[k], sched.start[k + 1]):
            if sched.dt[e] > 0:
                u[:, driven] = sched.driven[e]
                if plant is None:
                    poses = unicycle_arc(poses, u[..., 0], u[..., 1], sched.dt[e])
                else:
                    plant.advance(u[0], sched.dt[e])
                    poses = plant.poses()[None]
            r = sched.record[e]
            if r >= 0:
                out_poses[r] = poses
                uu = u.copy()
                if len(driven):
                    uu[:, driven] = formation.driven_velocity(t_out[r])
                out_cmd[r] = uu
                out_lam[r] = info.lam_hat
                out_clamped[r] = info.clamped
        if progress is not None:
            progress(min((k + 1) * T, duration) / duration)
    wall = time.perf_counter() - wall0
    results = []
    for b in range(B):
        fb = take(formation, b)
        rel, s = fb.observe(out_poses[:, b])
        P = fb.params
        lower, upper = law_funnel(P, loop.law[b], t_out[:, None])
        pl, pu = law_funnel(P, np.zeros_like(loop.law[b]), t_out[:, None])  # the paper's (17)-(19)
        cb = {k: v[b] for k, v in counts.items()}
        cb["frames"] = n_frames
        info = {"mode": "sampled", "frame_rate_hz": frame_rate_hz, "latency_frames": loop.latency,
                "frames": n_frames, "wall_s": wall, "batch": B,
                "noise_px": float(noise_px[b, 0, 0]), "quantize": measurement.quantize,
                "dropout_prob": float(np.broadcast_to(measurement.dropout_prob, (B,))[b]),
                "dropout_burst_frames": int(burst_len[b, 0]), "source": measurement.source}
        results.append(SimulationResult(
            name=(names or [""] * B)[b], formation=fb, t=t_out, poses=out_poses[:, b], rel=rel, s=s, e=s - P.s_star,
            lower=lower, upper=upper,
            lam_hat=out_lam[:, b], v=out_cmd[:, b, :, 0], omega=out_cmd[:, b, :, 1], clamped=out_clamped[:, b],
            info=info, paper_lower=pl, paper_upper=pu, counters=cb, laws=tuple(LAWS[i] for i in loop.law[b]),
        ))
    return results
