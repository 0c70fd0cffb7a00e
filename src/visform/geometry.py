"""Planar robot motion and the leader pose seen from the follower, eqs. (1)-(5).

All functions are batch-first: a pose is an array of shape ``(..., 3)`` holding
``(x, y, theta)``, velocities are arrays broadcastable to ``(...)``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]


def unicycle_rhs(pose: ArrayLike, v: ArrayLike, omega: ArrayLike) -> Array:
    """Unicycle kinematics, eq. (1): ``x' = v cos th, y' = v sin th, th' = omega``."""
    pose = np.asarray(pose, dtype=float)
    v = np.asarray(v, dtype=float)
    omega = np.asarray(omega, dtype=float)
    th = pose[..., 2]
    return np.stack(np.broadcast_arrays(v * np.cos(th), v * np.sin(th), omega), axis=-1)


def unicycle_arc(pose: ArrayLike, v: ArrayLike, omega: ArrayLike, dt: float) -> Array:
    """Exact solution of eq. (1) over ``dt`` with ``(v, omega)`` held constant.

    The robot moves on a circular arc (a straight line when ``omega = 0``). The
    formula uses ``sin(w dt / 2) / (w / 2)``, which is evaluated stably near
    ``omega = 0``.
    """
    pose = np.asarray(pose, dtype=float)
    v = np.asarray(v, dtype=float)
    omega = np.asarray(omega, dtype=float)
    half = 0.5 * omega * dt
    # chord length / v: dt * sinc(half), np.sinc is sin(pi x)/(pi x)
    chord = v * dt * np.sinc(half / np.pi)
    th = pose[..., 2]
    mid = th + half
    return np.stack(
        np.broadcast_arrays(
            pose[..., 0] + chord * np.cos(mid),
            pose[..., 1] + chord * np.sin(mid),
            th + omega * dt,
        ),
        axis=-1,
    )


def relative_pose(leader: ArrayLike, follower: ArrayLike) -> Array:
    """Leader pose in the follower frame, eqs. (2) and (4).

    Returns ``(..., 3)`` with ``(x_lf, y_lf, theta_lf)`` where
    ``r_lf = R(theta_f)(r_l - r_f)`` and ``theta_lf = theta_l - theta_f``
    (wrapped to ``[-pi, pi)``).
    """
    leader = np.asarray(leader, dtype=float)
    follower = np.asarray(follower, dtype=float)
    dx = leader[..., 0] - follower[..., 0]
    dy = leader[..., 1] - follower[..., 1]
    th = follower[..., 2]
    c, s = np.cos(th), np.sin(th)
    th_lf = np.remainder(leader[..., 2] - th + np.pi, 2 * np.pi) - np.pi
    return np.stack([c * dx + s * dy, -s * dx + c * dy, th_lf], axis=-1)


def relative_kinematics(
    rel: ArrayLike, v_l: ArrayLike, omega_l: ArrayLike, v_f: ArrayLike, omega_f: ArrayLike
) -> Array:
    """Time derivative of the relative pose, eq. (5)."""
    rel = np.asarray(rel, dtype=float)
    x, y, th = rel[..., 0], rel[..., 1], rel[..., 2]
    v_l, omega_l, v_f, omega_f = (np.asarray(a, dtype=float) for a in (v_l, omega_l, v_f, omega_f))
    return np.stack(
        np.broadcast_arrays(
            omega_f * y + v_l * np.cos(th) - v_f,
            -omega_f * x + v_l * np.sin(th),
            omega_l - omega_f,
        ),
        axis=-1,
    )
