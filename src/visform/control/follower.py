"""A thin stateful shell around :func:`visform.control.ppc.ppc_law` for a hand-written robot loop."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from visform.camera import Camera, desired_feature
from visform.control.ppc import Diagnostics, LawParams, make_params, ppc_law, project_lam_hat


@dataclass
class Follower:
    """One follower's controller: feed it measurements, get ``(v, omega)``.

    Example, in a robot loop running at camera rate::

        ctrl = Follower.from_desired_pixel(camera, (474.0, 30.6), h_sign=-1)
        while True:
            m, n = detect_ball(frame)            # pixels; None when not found
            v, omega, diag = ctrl.update((m, n), t)

    ``lam_hat`` (the estimate of 1/h) is integrated between calls with the
    adaptation rate of the previous call (zero-order hold, as the command).
    """

    camera: Camera
    params: LawParams
    lam_hat: float
    _t_prev: float | None = field(default=None, repr=False)
    _rate_prev: float = field(default=0.0, repr=False)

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
        lam_hat0: float | None = None,
    ) -> "Follower":
        """Controller for the desired normalized feature ``s* = (p*, q*)``; defaults are the paper's simulation."""
        params = make_params(
            np.asarray(s_star, float),
            camera.fov(),
            k1=k1,
            k2=k2,
            gamma=gamma,
            rho_inf=rho_inf_px / camera.focal,
            decay=decay,
            height_bounds=height_bounds,
            h_sign=h_sign,
            transform=transform,
        )
        if lam_hat0 is None:
            lam_hat0 = np.sign(h_sign) / float(np.asarray(height_bounds)[1])
        return cls(camera, params, float(project_lam_hat(params, lam_hat0)))

    @classmethod
    def from_desired_pixel(cls, camera: Camera, pixel: ArrayLike, **kw) -> "Follower":
        """Controller for a desired ball pixel ``(m*, n*)`` (recorded with the follower at its desired pose)."""
        return cls.from_desired_feature(camera, camera.normalize(pixel), **kw)

    @classmethod
    def from_desired_position(cls, camera: Camera, position: ArrayLike, h: float, **kw) -> "Follower":
        """Controller for a desired leader position ``(x_d, y_d)`` in the follower frame, given h."""
        return cls.from_desired_feature(camera, desired_feature(position, h), h_sign=np.sign(h), **kw)

    def update(self, measurement: ArrayLike | None, t: float, *, normalized: bool = False) -> tuple[float, float, Diagnostics]:
        """One control step: measurement in pixels (or normalized with ``normalized=True``; None if not seen)."""
        if self._t_prev is not None and np.isfinite(t) and t > self._t_prev:
            self.lam_hat = float(project_lam_hat(self.params, self.lam_hat + (t - self._t_prev) * self._rate_prev))
        if measurement is None:
            s = np.full(2, np.nan)
        else:
            s = np.asarray(measurement, float)
            s = s if normalized else self.camera.normalize(s)
        out = ppc_law(self.params, s, t, self.lam_hat)
        if np.isfinite(t):
            self._t_prev = float(t)
        self._rate_prev = float(out.lam_hat_rate)
        return float(out.v), float(out.omega), out.diag
