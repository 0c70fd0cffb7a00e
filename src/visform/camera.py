"""Pinhole camera, normalized image coordinates, field of view and the ball's
image, eqs. (6)-(14) and (23).

Conventions (the paper's, Fig. 3): the optical axis is the follower's x axis;
the camera frame is ``[X, Y, Z] = [-y_lf, h, x_lf]`` (10), so ``p = X/Z`` grows to
the image right and ``q = Y/Z`` grows downwards. ``h`` is the height of the ball
*below* the optical centre (``h < 0``: ball above the camera). The image spans
``0 <= m <= width`` and ``0 <= n <= height`` pixels (7).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from visform.geometry import Array


@dataclass(frozen=True)
class Camera:
    """Intrinsics ``fx = alpha_m``, ``fy = alpha_n``, ``cx = m0``, ``cy = n0`` (6), image size in px."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @property
    def focal(self) -> Array:
        """``(alpha_m, alpha_n)`` as an array, for per-coordinate pixel scaling."""
        return np.array([self.fx, self.fy])

    def normalize(self, pixel: ArrayLike) -> Array:
        """Pixel ``(m, n)`` to normalized ``(p, q)``, eq. (8)."""
        pixel = np.asarray(pixel, dtype=float)
        return (pixel - np.array([self.cx, self.cy])) / self.focal

    def to_pixel(self, s: ArrayLike) -> Array:
        """Normalized ``(p, q)`` to pixel ``(m, n)``, eq. (6)."""
        s = np.asarray(s, dtype=float)
        return s * self.focal + np.array([self.cx, self.cy])

    def fov(self) -> Array:
        """Field-of-view box in normalized coordinates, eq. (9): ``[[p_min, p_max], [q_min, q_max]]``."""
        lo = self.normalize([0.0, 0.0])
        hi = self.normalize([float(self.width), float(self.height)])
        return np.stack([lo, hi], axis=-1)


def camera_point(rel: ArrayLike, h: ArrayLike) -> Array:
    """The ball in the camera frame, eq. (10): ``[X, Y, Z] = [-y_lf, h, x_lf]``."""
    rel = np.asarray(rel, dtype=float)
    h = np.asarray(h, dtype=float)
    return np.stack(np.broadcast_arrays(-rel[..., 1], h, rel[..., 0]), axis=-1)


def feature(rel: ArrayLike, h: ArrayLike) -> Array:
    """Normalized feature of the ball, eqs. (8), (10), (13): ``p = -y_lf/x_lf``, ``q = h/x_lf``.

    Only meaningful in front of the camera (``x_lf > 0``); :func:`visible` tells.
    """
    P = camera_point(rel, h)
    with np.errstate(divide="ignore", invalid="ignore"):
        return P[..., :2] / P[..., 2:3]


def visible(rel: ArrayLike, s: ArrayLike, fov: ArrayLike) -> Array:
    """True where the ball is in front of the camera and its image inside the box (7)/(9)."""
    rel = np.asarray(rel, dtype=float)
    s = np.asarray(s, dtype=float)
    fov = np.asarray(fov, dtype=float)
    inside = (s >= fov[..., 0]) & (s <= fov[..., 1])
    return (rel[..., 0] > 0) & inside.all(axis=-1)


def desired_feature(position: ArrayLike, h: ArrayLike) -> Array:
    """Desired feature ``s*`` of a desired leader position ``r_lf^d = (x_d, y_d)``, eqs. (10), (13)."""
    position = np.asarray(position, dtype=float)
    h = np.asarray(h, dtype=float)
    return np.stack(np.broadcast_arrays(-position[..., 1] / position[..., 0], h / position[..., 0]), -1)


def desired_position(s_star: ArrayLike, h: ArrayLike) -> Array:
    """Inverse of :func:`desired_feature`: ``x_d = h/q*``, ``y_d = -p* x_d``."""
    s_star = np.asarray(s_star, dtype=float)
    x = np.asarray(h, dtype=float) / s_star[..., 1]
    return np.stack(np.broadcast_arrays(x, -s_star[..., 0] * x), -1)


def interaction_matrix(s: ArrayLike) -> Array:
    """``G = [[pq, 1 + p^2], [q^2, pq]]`` of eq. (23), shape (..., 2, 2)."""
    s = np.asarray(s, dtype=float)
    p, q = s[..., 0], s[..., 1]
    pq = p * q
    return np.stack([np.stack([pq, 1 + p * p], -1), np.stack([q * q, pq], -1)], -2)


Q_MIN = 1e-6  # |q| below this is the horizon line, where G is singular


def guard_q(q: ArrayLike, q_sign: ArrayLike) -> Array:
    """q away from the horizon line: ``|q| < Q_MIN`` (G singular, Assumption 3) becomes ``q_sign Q_MIN``."""
    q = np.asarray(q, float)
    return np.where(np.abs(q) < Q_MIN, np.asarray(q_sign, float) * Q_MIN, q)


def interaction_solve(s: ArrayLike, r: ArrayLike, q_sign: ArrayLike) -> tuple[Array, Array]:
    """``[a, b] = G(s)^-1 r`` in closed form (23): ``det G = -q^2``.

    Where ``|q| < Q_MIN`` (G singular: the ball on the horizon line, Assumption 3)
    q is replaced by ``q_sign Q_MIN`` so the result stays finite.
    """
    s = np.asarray(s, float)
    r = np.asarray(r, float)
    p, q = s[..., 0], guard_q(s[..., 1], q_sign)
    return ((1.0 + p * p) * r[..., 1] - p * q * r[..., 0]) / (q * q), r[..., 0] - (p / q) * r[..., 1]


def own_motion_rate(s: ArrayLike, lam_v: ArrayLike, omega: ArrayLike) -> Array:
    """``G(s) [lam v, omega]``: the feature velocity the follower's own motion causes, (14)/(23)."""
    s = np.asarray(s, float)
    p, q = s[..., 0], s[..., 1]
    pq = p * q
    return np.stack([pq * lam_v + (1 + p * p) * omega, q * q * lam_v + pq * omega], -1)


def leader_term(s: ArrayLike, theta_lf: ArrayLike) -> Array:
    """``f = [-q sin th_lf - pq cos th_lf, -q^2 cos th_lf]`` of eq. (23)."""
    s = np.asarray(s, dtype=float)
    p, q = s[..., 0], s[..., 1]
    c, sn = np.cos(theta_lf), np.sin(theta_lf)
    return np.stack([-q * sn - p * q * c, -q * q * c], -1)


def image_kinematics(
    s: ArrayLike, h: ArrayLike, v_f: ArrayLike, omega_f: ArrayLike, theta_lf: ArrayLike, v_l: ArrayLike
) -> Array:
    """Feature velocity, eq. (14) = (23): ``s' = G [v_f/h, omega_f] + f v_l / h``."""
    lam = 1.0 / np.asarray(h, dtype=float)
    own = own_motion_rate(s, lam * np.asarray(v_f, float), np.asarray(omega_f, float))
    return own + (lam * np.asarray(v_l, float))[..., None] * leader_term(s, theta_lf)
