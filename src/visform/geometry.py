"""Planar robot motion and the leader pose seen from the follower, eqs. (1)-(5).

Scalar kernels (:mod:`visform.jit`) for the per-frame loops, and their batch-first forms: a pose
is an array of shape ``(..., 3)`` holding ``(x, y, theta)``, velocities broadcast to ``(...)``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from visform.jit import batch, kernel

# a numpy array; its dtype (floats, a bool mask, indices) and shape are said where one is declared
Array = NDArray[Any]


# ---------------------------------------------------------------- scalar kernels
@kernel
def unicycle_rhs_k(theta: float, v: float, omega: float) -> tuple[float, float, float]:
    """Unicycle kinematics, eq. (1): ``x' = v cos th, y' = v sin th, th' = omega``."""
    return v * math.cos(theta), v * math.sin(theta), omega


@kernel
def arc_turned_k(x: float, y: float, theta: float, c: float, s: float, v: float, omega: float, dt: float,
                 sh: float, ch: float) -> tuple[float, float, float, float, float]:
    """Exact solution of eq. (1) over ``dt`` with ``(v, omega)`` held: ``(x, y, theta, cos theta, sin theta)``.

    The robot moves on a circular arc (a line when ``omega = 0``): the chord
    ``v dt sin(h) / h``, ``h = omega dt / 2``, along ``theta + h``. ``c, s`` are ``cos, sin`` of
    theta and ``sh, ch`` of h, given so that a loop can carry the heading's cosine and sine
    from arc to arc (angle-sum formulas) instead of calling trigonometry each time.
    """
    half = 0.5 * omega * dt
    if half == 0.0:
        return x + v * dt * c, y + v * dt * s, theta, c, s
    chord = v * dt * (sh / half)
    cm = c * ch - s * sh  # cos, sin of theta + h
    sm = s * ch + c * sh
    return x + chord * cm, y + chord * sm, theta + omega * dt, cm * ch - sm * sh, sm * ch + cm * sh


@kernel
def arc_k(x: float, y: float, theta: float, v: float, omega: float, dt: float) -> tuple[float, float, float]:
    """:func:`arc_turned_k` from a pose alone."""
    half = 0.5 * omega * dt
    x1, y1, theta1, _, _ = arc_turned_k(x, y, theta, math.cos(theta), math.sin(theta), v, omega, dt, math.sin(half),
                                        math.cos(half))
    return x1, y1, theta1


@kernel
def relative_k(lx: float, ly: float, fx: float, fy: float, c: float, s: float) -> tuple[float, float]:
    """Leader position in the follower frame, eqs. (2), (4): ``r_lf = R(theta_f)(r_l - r_f)``
    with ``c, s`` the cosine and sine of the follower's heading."""
    dx = lx - fx
    dy = ly - fy
    return c * dx + s * dy, -s * dx + c * dy


@kernel
def wrap_k(angle: float) -> float:
    """An angle in ``[-pi, pi)`` (``theta_lf = theta_l - theta_f`` of (4))."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


# ---------------------------------------------------------------- batch-first forms
_rhs = batch(unicycle_rhs_k, 3)
_arc = batch(arc_k, 3)
_relative = batch(relative_k, 2)
_wrap = batch(wrap_k)


def unicycle_rhs(pose: ArrayLike, v: ArrayLike, omega: ArrayLike) -> Array:
    """:func:`unicycle_rhs_k` (1), batch-first: (..., 3)."""
    return np.stack(_rhs(np.asarray(pose, float)[..., 2], v, omega), axis=-1)


def unicycle_arc(pose: ArrayLike, v: ArrayLike, omega: ArrayLike, dt: float) -> Array:
    """:func:`arc_k`, batch-first: the poses (..., 3) after ``dt`` on their arcs."""
    pose = np.asarray(pose, dtype=float)
    return np.stack(_arc(pose[..., 0], pose[..., 1], pose[..., 2], v, omega, dt), axis=-1)


def relative_pose(leader: ArrayLike, follower: ArrayLike) -> Array:
    """Leader pose in the follower frame, eqs. (2) and (4): ``(x_lf, y_lf, theta_lf)`` (..., 3),
    ``theta_lf = theta_l - theta_f`` wrapped to ``[-pi, pi)``."""
    leader = np.asarray(leader, dtype=float)
    follower = np.asarray(follower, dtype=float)
    th = follower[..., 2]
    x, y = _relative(leader[..., 0], leader[..., 1], follower[..., 0], follower[..., 1], np.cos(th), np.sin(th))
    return np.stack([x, y, _wrap(leader[..., 2] - th)], axis=-1)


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
