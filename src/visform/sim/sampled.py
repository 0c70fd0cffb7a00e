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
   and runs :func:`visform.control.loop.step_k` (law, lost ball, limits).

The loop itself is compiled (:mod:`visform.sim.engine`): one function for ``visform run``, the
sweeps and every test, so a sweep row and a run of it give the same numbers, bit for bit. The
rendered and MuJoCo sources run the same per-frame kernels from a Python frame loop here.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from visform.control.loop import LAWS, initial_state, law_funnel, paper_funnel
from visform.formation import Formation
from visform.geometry import Array
from visform.results import SimulationResult
from visform.sim import engine
from visform.sim.continuous import output_times
from visform.sim.metrics import ACC, tail_mask


@dataclass(frozen=True)
class MeasurementModel:
    """The detector's model. In a batch, the numeric fields may be arrays, one value per run."""

    noise_px: float | Array = 0.0
    quantize: bool = False
    dropout_prob: float | Array = 0.0  # long-run fraction of frames lost
    dropout_burst_frames: int | Array = 1
    noise_max_px: float | Array = np.inf  # the Gaussian noise truncated at this bound (a detector with a hard bound)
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
    noise, unif = out
    rng.standard_normal(out=noise)
    rng.random(out=unif)
    return out


def truncate_noise(noise: Array, noise_px: Array, noise_max_px: Array) -> Array:
    """The standard normals of a run's pixel noise clipped at ``noise_max_px / noise_px`` (in place): the
    detector's error then never exceeds ``noise_max_px``. Leading axes of ``noise`` match the arrays'."""
    with np.errstate(divide="ignore", invalid="ignore"):
        c = np.where(np.asarray(noise_px, float) > 0, np.asarray(noise_max_px, float) / np.asarray(noise_px, float),
                     np.inf)
    c = np.reshape(c, np.shape(c) + (1,) * (noise.ndim - np.ndim(c)))
    return np.clip(noise, -c, c, out=noise)


def counter_dict(counts: Array, n_frames: int, frame_period: float) -> dict:
    """A run's frame counts (F, N_COUNTS) by name, as :func:`visform.sim.metrics.follower_rows` reads them:
    ``certified_from_s`` is the time ``k T`` of the frame from which every frame was certified (NaN when the last
    one was not; 0 for the laws without a certificate too, which follower_rows reports as None)."""
    start = counts[:, engine.C_CERTIFIED_FROM]
    return {"lost": counts[:, engine.C_LOST], "saturated": counts[:, engine.C_SAT],
            "clamped": counts[:, engine.C_CLAMPED], "uncertified": counts[:, engine.C_UNCERTIFIED],
            "inconsistent": counts[:, engine.C_INCONSISTENT], "unmeasured": counts[:, engine.C_UNMEASURED],
            "certified_from_s": np.where(start < n_frames, start * frame_period, np.nan),
            "frames": n_frames}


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


def simulate_sampled(formation: Formation, loop: np.ndarray, poses0: Array, duration: float, *,
                     rng: np.random.Generator | None = None, name: str = "", **batch_keywords) -> SimulationResult:
    """Run one formation at camera rate from ``poses0`` (N, 3): a batch of one of :func:`simulate_sampled_batch`,
    whose keywords (``frame_rate_hz``, ``output_rate_hz``, ``measurement``, ``progress``) it passes on."""
    rng = np.random.default_rng(0) if rng is None else rng
    return simulate_sampled_batch(formation_batch([formation]), np.asarray(loop)[None], np.asarray(poses0, float)[None],
                                  duration, rngs=[rng], names=[name], **batch_keywords)[0]


def formation_batch(formations: list[Formation]) -> Formation:
    """B formations with the same tree and driven motion as one Formation with batched params (B, F)."""
    f0 = formations[0]
    for f in formations[1:]:
        if f.names != f0.names or (f.leader != f0.leader).any():
            raise ValueError("a batch needs formations with the same robots and tree")
    params = np.stack([np.asarray(f.params) for f in formations]).view(np.recarray)
    return Formation(f0.names, f0.leader, f0.camera, params, np.stack([f.height for f in formations]), f0.profiles)


def take(formation: Formation, b: int) -> Formation:
    """Run ``b`` of a batched formation."""
    return Formation(formation.names, formation.leader, formation.camera, formation.params[b], formation.height[b],
                     formation.profiles)


@dataclass
class Recording:
    """The arrays one run records at its output times (T samples)."""

    poses: Array  # (T, N, 3)
    cmd: Array  # (T, N, 2) the held commands
    rel: Array  # (T, F, 3) true relative poses
    info: Array  # (T, F, engine.N_INFO) the last frame's step outputs and measurement
    acc: np.ndarray  # (F,) metrics accumulators
    counts: Array  # (F, engine.N_COUNTS) frame counts (engine.C_*)
    flags: Array | None = None  # (F, 3) frames of a wrong target, ambiguous, occluded (rendered and MuJoCo sources)

    @classmethod
    def empty(cls, n_out: int, n: int, f: int) -> Recording:
        return cls(np.zeros((n_out, n, 3)), np.zeros((n_out, n, 2)), np.zeros((n_out, f, 3)),
                   np.zeros((n_out, f, engine.N_INFO)), np.zeros(f, ACC), np.zeros((f, engine.N_COUNTS), np.int64))

    def arrays(self) -> engine.Record:
        """The arrays the compiled run stores its output samples in."""
        return engine.Record(self.poses, self.cmd, self.rel, self.info)


def shared_arrays(formation: Formation, duration: float, frame_rate_hz: float, output_rate_hz: float) -> dict:
    """The arrays every run of a batch shares: the tree, the camera, the schedule, the output times (by name, and
    as the engine's :class:`~visform.sim.engine.Tree` and :class:`~visform.sim.engine.Timeline`)."""
    cam = formation.camera
    t_out = output_times(duration, output_rate_hz)
    sched = frame_schedule(formation, duration, frame_rate_hz, t_out)
    sh = dict(
        fol=formation.followers.astype(np.int64), lead=formation.leaders_of_followers.astype(np.int64),
        driven=formation.driven.astype(np.int64), cam=np.array([cam.fx, cam.fy, cam.cx, cam.cy], float),
        fov=np.ascontiguousarray(cam.fov()), start=sched.start.astype(np.int64), seg_dt=sched.dt.astype(float),
        seg_drv=np.ascontiguousarray(sched.driven, float), seg_rec=sched.record.astype(np.int64), t_out=t_out,
        tail=tail_mask(t_out))
    sh["tree"] = engine.Tree(sh["fol"], sh["lead"], sh["driven"])
    sh["timeline"] = engine.Timeline(sh["start"], sh["seg_dt"], sh["seg_drv"], sh["seg_rec"], sh["t_out"], sh["tail"])
    return sh


def _run_geometric(sh: dict, prm: np.ndarray, h: Array, poses0: Array, sensor: engine.Sensor,
                   draws: engine.Draws) -> Recording:
    F, N = len(sh["fol"]), poses0.shape[0]
    rec = Recording.empty(len(sh["t_out"]), N, F)
    st = initial_state(prm)
    with np.errstate(all="ignore"):
        engine.run_k(prm, st, h, poses0, sh["tree"], sh["timeline"], sensor, draws, rec.acc, rec.counts,
                     rec.arrays(), engine.workspace_k(F, N, int(prm["latency"][0])))
    return rec


def make_scene_source(formation: Formation, measurement: MeasurementModel, scene, rng: np.random.Generator, plant=None):
    """The :class:`visform.vision.measure.SceneMeasurement` of a rendered or MuJoCo run (its renderer seeded
    from the run's Generator)."""
    from visform.vision.measure import SceneMeasurement

    return SceneMeasurement(formation, formation.camera, scene, measurement.ball_radius, rng,
                            image_noise=measurement.image_noise, blur_px=measurement.blur_px, plant=plant)


def _run_frames(sh: dict, formation: Formation, prm: np.ndarray, poses0: Array, measurement: MeasurementModel,
                rng: np.random.Generator, progress, scene=None) -> Recording:
    """The Python frame loop of the rendered and MuJoCo sources around the compiled kernels: every follower's
    camera sees the whole scene (:class:`visform.vision.measure.SceneMeasurement`), its detector gated
    on where its law expects the ball (:func:`visform.control.loop.predicted_next_k`)."""
    from visform.control.loop import predicted_many_k
    from visform.vision.measure import AMBIGUOUS, OCCLUDED, WRONG

    cam = formation.camera
    fol, driven = sh["fol"], sh["driven"]
    F, N = len(fol), poses0.shape[0]
    rec = Recording.empty(len(sh["t_out"]), N, F)
    for j in range(F):
        engine.reset_k(rec.acc[j])
    st = initial_state(prm)
    T = float(prm["frame_period"][0])
    L = int(prm["latency"][0])
    plant = None
    if measurement.source == "mujoco":
        from visform.sim.mujoco_plant import MujocoPlant

        plant = MujocoPlant(formation, poses0, measurement.ball_radius, scene=scene)
    source = make_scene_source(formation, measurement, scene, rng, plant)
    poses = np.array(poses0, float) if plant is None else plant.poses()
    heading = np.empty((N, 2))
    engine.set_heading_k(poses, heading)
    trig = np.zeros((N, 3))
    trig[:, 2] = 1.0
    u = np.zeros((N, 2))
    ua, um = np.zeros((N, 2)), np.zeros((N, 2))
    info = np.zeros((F, engine.N_INFO))
    predicted = np.full((F, 2), np.nan)
    flag_counts = np.zeros((F, 3), np.int64)
    buffer: deque = deque([np.full((F, 2), np.nan)] * L, maxlen=L + 1)
    n_frames = len(sh["start"]) - 1
    for k in range(n_frames):
        pix, flags = source.measure(poses, predicted)
        flag_counts += np.stack([(flags & WRONG) > 0, (flags & AMBIGUOUS) > 0, (flags & OCCLUDED) > 0], -1)
        buffer.append(cam.normalize(pix))
        with np.errstate(all="ignore"):
            engine.control_frame_k(prm, st, np.ascontiguousarray(buffer[0]), k * T, info, rec.counts)
            predicted_many_k(prm, st, predicted)
        u[fol] = info[:, engine.I_V:engine.I_W + 1]
        for e in range(sh["start"][k], sh["start"][k + 1]):
            dt = sh["seg_dt"][e]
            if dt > 0:
                u[driven] = sh["seg_drv"][e]
                if plant is None:
                    engine.lagged_move_k(prm, fol, poses, heading, trig, u, ua, um, dt)
                else:
                    plant.advance(u, dt)
                    poses = plant.poses()
                    engine.set_heading_k(poses, heading)
            r = sh["seg_rec"][e]
            if r >= 0:
                engine.sample_k(prm, formation.height, sh["tree"], sh["timeline"], r, poses, heading, u, info,
                                engine.Sensor(sh["cam"], sh["fov"], False, 0.0, 1, 0.0), rec.acc, rec.arrays())
        if progress is not None:
            progress((k + 1) / n_frames)
    rec.flags = flag_counts
    return rec


def simulate_sampled_batch(
    formation: Formation,
    loop: np.ndarray,
    poses0: Array,
    duration: float,
    *,
    frame_rate_hz: float,
    output_rate_hz: float = 100.0,
    measurement: MeasurementModel = MeasurementModel(),
    rngs: list[np.random.Generator],
    names: list[str] | None = None,
    progress: Callable[[float], None] | None = None,
    scene=None,
) -> list[SimulationResult]:
    """B independent runs of one formation tree (batch-first: (B, F, ...) everywhere), each recorded.

    ``formation`` and ``loop`` carry parameters with a leading batch axis (:func:`formation_batch`),
    ``poses0`` is (B, N, 3), ``rngs`` one Generator per run (its numbers are drawn at once with
    :func:`draw_noise`, so a run's numbers do not depend on the batch it is in).
    """
    loop = np.asarray(loop)
    B, nF = loop.shape[:2]
    n_frames = n_frames_of(duration, frame_rate_hz)
    sh = shared_arrays(take(formation, 0), duration, frame_rate_hz, output_rate_hz)
    noise_px = np.broadcast_to(np.asarray(measurement.noise_px, float), (B,))
    burst_len = np.broadcast_to(np.asarray(measurement.dropout_burst_frames, int), (B,))
    p_start = np.broadcast_to(measurement.burst_start_prob(), (B,))
    results = []
    wall0 = time.perf_counter()
    for b in range(B):
        fb = take(formation, b)
        prm = np.ascontiguousarray(loop[b])
        if measurement.source in ("rendered", "mujoco"):
            if B != 1:
                raise ValueError(f"source = {measurement.source!r} runs one formation at a time")
            rec = _run_frames(sh, fb, prm, poses0[b], measurement, rngs[b], progress, scene)
        else:
            noise, unif = draw_noise(rngs[b], n_frames, nF)
            truncate_noise(noise, noise_px[b], np.broadcast_to(measurement.noise_max_px, (B,))[b])
            sensor = engine.Sensor(sh["cam"], sh["fov"], bool(measurement.quantize), float(noise_px[b]),
                                   int(burst_len[b]), float(p_start[b]))
            rec = _run_geometric(sh, prm, np.ascontiguousarray(fb.height, float),
                                 np.ascontiguousarray(poses0[b], float), sensor, engine.Draws(noise, unif))
            if progress is not None:
                progress((b + 1) / B)
        info = {"mode": "sampled", "frame_rate_hz": frame_rate_hz, "latency_frames": int(prm["latency"][0]),
                "frames": n_frames, "wall_s": time.perf_counter() - wall0, "batch": B,
                "noise_px": float(noise_px[b]), "quantize": bool(measurement.quantize),
                "dropout_prob": float(np.broadcast_to(measurement.dropout_prob, (B,))[b]),
                "dropout_burst_frames": int(burst_len[b]), "source": measurement.source}
        results.append(_result(fb, prm, sh["t_out"], rec, info, (names or [""] * B)[b], n_frames))
    return results


def _result(fm: Formation, prm: np.ndarray, t_out: Array, rec: Recording, info: dict, name: str,
            n_frames: int) -> SimulationResult:
    from visform.camera import feature

    cmd = rec.cmd.copy()
    if len(fm.driven):  # the driven robots' commands at the output times themselves
        cmd[:, fm.driven] = np.stack([fm.driven_velocity(t) for t in t_out])
    s = feature(rec.rel, fm.height)
    lower, upper = law_funnel(prm, t_out[:, None])
    pl, pu = paper_funnel(prm, t_out[:, None])  # the paper's (16)-(19), as max_paper_funnel_ratio measures
    info_ = rec.info
    counters = counter_dict(rec.counts, n_frames, float(prm["frame_period"][0]))
    if rec.flags is not None:
        counters.update(wrong_target=rec.flags[:, 0], ambiguous=rec.flags[:, 1], occluded=rec.flags[:, 2])
    return SimulationResult(
        name=name, formation=fm, t=t_out, poses=rec.poses, rel=rec.rel, s=s, e=s - fm.params.s_star,
        lower=lower, upper=upper, lam_hat=info_[..., engine.I_LAM], v=cmd[..., 0], omega=cmd[..., 1],
        clamped=info_[..., engine.I_CLAMPED] > 0, info=info, paper_lower=pl, paper_upper=pu, counters=counters,
        laws=tuple(LAWS[i] for i in prm["law"]), z=info_[..., engine.I_ZP:engine.I_ZQ + 1],
        valid=info_[..., engine.I_VALID] > 0, cmd_raw=info_[..., engine.I_VRAW:engine.I_WRAW + 1], loop=prm)
