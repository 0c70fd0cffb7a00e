"""A thin stateful shell around :func:`visform.control.loop.loop_step` for a hand-written robot loop."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from visform.camera import Camera, desired_feature
from visform.control.loop import LoopParams, LoopState, StepInfo, initial_state, loop_step, make_loop_params
from visform.control.ppc import make_params


@dataclass
class Follower:
    """One follower's controller: feed it each camera frame's measurement, get ``(v, omega)``.

    Example, in a robot loop running at camera rate::

        ctrl = Follower.from_desired_pixel(camera, (474.0, 32.1), h_sign=-1, law="sampled",
                                           frame_rate_hz=50, latency_frames=1, v_max=0.5, omega_max=1.5)
        while True:
            m, n = detect_ball(frame)            # pixels; None when not found
            v, omega, info = ctrl.update((m, n), t)

    Everything at the edges (lost ball, non-finite or out-of-image input, the error
    outside the funnel, the limits) is decided in :func:`loop_step`, as in the simulator.
    """

    camera: Camera
    params: LoopParams
    state: LoopState
    frame_period: float
    _t_prev: float | None = field(default=None, repr=False)

    @classmethod
    def from_desired_feature(
        cls,
        camera: Camera,
        s_star: ArrayLike,
        *,
        h_sign: float,
        k1: ArrayLike = (0.05, 0.08),
        k2: ArrayLike = (0.005, 0.002),
        gamma: float = 0.5,
        rho_inf_px: float = 5.0,
        decay: float = 2.0,
        height_bounds: ArrayLike = (0.05, 1.0),
        transform: str = "paper",
        frame_rate_hz: float = 50.0,
        **loop,
    ) -> "Follower":
        """Controller for the desired normalized feature ``s* = (p*, q*)``.

        Defaults are the paper's simulation parameters and law; ``loop`` takes the
        keywords of :func:`visform.control.loop.make_loop_params` (``law``, ``latency_frames``,
        ``v_max``, ``omega_max``, ``on_lost``, ``noise_px``, ...).
        """
        ppc = make_params(
            np.asarray(s_star, float), camera.fov(), k1=k1, k2=k2, gamma=gamma,
            rho_inf=rho_inf_px / camera.focal, decay=decay, height_bounds=height_bounds,
            h_sign=h_sign, transform=transform,
        )
        T = 1.0 / frame_rate_hz
        params = make_loop_params(ppc, camera.focal, frame_period=T, **loop)
        return cls(camera, params, initial_state(params), T)

    @classmethod
    def from_desired_pixel(cls, camera: Camera, pixel: ArrayLike, **kw) -> "Follower":
        """Controller for a desired ball pixel ``(m*, n*)`` (recorded with the follower at its desired pose)."""
        return cls.from_desired_feature(camera, camera.normalize(pixel), **kw)

    @classmethod
    def from_desired_position(cls, camera: Camera, position: ArrayLike, h: float, **kw) -> "Follower":
        """Controller for a desired leader position ``(x_d, y_d)`` in the follower frame, given h."""
        return cls.from_desired_feature(camera, desired_feature(position, h), h_sign=np.sign(h), **kw)

    @property
    def lam_hat(self) -> float:
        """The current estimate of 1/h."""
        return float(self.state.lam_hat if self.params.law != 1 else self.state.filt.x[..., 4])

    def update(self, measurement: ArrayLike | None, t: float, *, normalized: bool = False) -> tuple[float, float, StepInfo]:
        """One frame: the ball's pixel (or normalized with ``normalized=True``; None if not found) at time t."""
        s = np.full(2, np.nan) if measurement is None else np.asarray(measurement, float)
        if measurement is not None and not normalized:
            s = self.camera.normalize(s)
        dt = self.frame_period
        if self._t_prev is not None and np.isfinite(t) and t > self._t_prev:
            dt = t - self._t_prev
        cmd, self.state, info = loop_step(self.params, self.state, s, t, dt)
        if np.isfinite(t):
            self._t_prev = float(t)
        return float(cmd[0]), float(cmd[1]), info
