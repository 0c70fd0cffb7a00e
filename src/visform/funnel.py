"""Prescribed-performance funnel and error transformation, eqs. (16)-(22), J and delta.

Each equation is one scalar kernel of one image coordinate ``k`` (p or q), compiled by
:mod:`visform.jit` and called by the per-frame controller; the batch-first functions below
(arrays ending in an axis of length 2, or broadcasting against one) are those kernels
broadcast, for figures, results and tests.

Two transformations are offered, as an offset on the transformed error:

* ``"paper"``: eq. (21)/(22) as printed. ``T(0) = (C_hi - C_lo)/2``, so driving
  ``eps -> 0`` leaves the bias ``rho_inf (C_hi - C_lo) / (2 max(C_lo, C_hi))``
  (see :func:`steady_state_bias` and docs/errata.md).
* ``"centered"``: ``eps_c = eps - ln(C_lo/C_hi)``, i.e. ``T_c(eps) = T(eps + ln(C_lo/C_hi))``.
  ``T_c`` is the same strictly increasing bijection onto ``(-C_lo, C_hi)`` with
  ``T_c(0) = 0``; J and delta are unchanged, so is the proof of Theorem 1, and
  ``eps -> 0`` now means ``e -> 0``.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from visform.geometry import Array
from visform.jit import batch, kernel

TRANSFORMS = ("paper", "centered")


# ---------------------------------------------------------------- scalar kernels (one coordinate)
@kernel
def rho_d(d: float, floor: float) -> float:
    """Performance function of eq. (17), ``(1 - r) e^{-l t} + r`` with ``r = rho_inf / max(C_lo, C_hi)``,
    from its decay factor ``d = e^{-l t}`` (the loops take the exponential once per follower and time)."""
    return (1.0 - floor) * d + floor


@kernel
def rho_k(t: float, floor: float, decay: float) -> float:
    """:func:`rho_d` (17) at time t."""
    return rho_d(math.exp(-decay * t), floor)


@kernel
def rho_rate_k(t: float, floor: float, decay: float) -> float:
    """``d rho_k / dt`` of eq. (17)."""
    return -decay * (1.0 - floor) * math.exp(-decay * t)


@kernel
def side_bound_d(d: float, C: float, rho_inf: float) -> float:
    """One side of visform's per-side funnel (S1) (docs/sampled.md): ``(C - rho_inf) e^{-l t} + rho_inf``,
    from the decay factor ``d = e^{-l t}``.

    Each side starts at its own distance C to the image edge, as (16)-(19), decays at the same
    rate l and ends at ``rho_inf`` (not at ``C rho_inf / max C``, below a pixel on the side nearer the edge).
    A side nearer the edge than ``rho_inf`` (``C < rho_inf``) would grow out of the image: it is the image's
    edge ``C`` instead, so (S1) lies inside the image and never grows (docs/certified.md, section 2).
    """
    return min((C - rho_inf) * d + rho_inf, C)


@kernel
def side_bound_k(t: float, C: float, rho_inf: float, decay: float) -> float:
    """:func:`side_bound_d` (S1) at time t."""
    return side_bound_d(math.exp(-decay * t), C, rho_inf)


@kernel
def eps_arg_k(xi: float, C_lo: float, C_hi: float) -> float:
    """The argument of (22)'s logarithm, ``(xi + C_lo)/(C_hi - xi)`` (batches take the logarithm of many at once)."""
    return (xi + C_lo) / (C_hi - xi)


@kernel
def eps_k(xi: float, C_lo: float, C_hi: float, offset: float) -> float:
    """Transformed error of eq. (22), ``ln((xi + C_lo)/(C_hi - xi)) - offset``; needs ``-C_lo < xi < C_hi``."""
    return math.log(eps_arg_k(xi, C_lo, C_hi)) - offset


@kernel
def jacobian_k(xi: float, rho: float, C_lo: float, C_hi: float) -> float:
    """``J_k = d eps_k / d e_k = (C_hi + C_lo) / ((xi + C_lo)(C_hi - xi) rho)`` (corrected, docs/errata.md section 1).

    The paper prints ``C_hi - C_lo`` in the numerator; differentiating (22) gives
    the sum, which is positive everywhere inside the funnel.
    """
    return (C_hi + C_lo) / ((xi + C_lo) * (C_hi - xi) * rho)


@kernel
def delta_k(xi: float, rho_rate: float) -> float:
    """``delta_k = -rho'_k xi_k`` of eq. (24), so that ``eps' = J (e' + delta)``."""
    return -rho_rate * xi


@kernel
def bounds_k(rho: float, C_lo: float, C_hi: float) -> tuple[float, float]:
    """The funnel on the image error, eq. (16): ``(-C_lo rho, C_hi rho)``."""
    return -C_lo * rho, C_hi * rho


@kernel
def ratio_k(e: float, lower: float, upper: float) -> float:
    """``e / upper`` where ``e >= 0``, else ``e / lower``: below 1 inside the funnel ``lower < e < upper``."""
    return e / upper if e >= 0 else e / lower


# ---------------------------------------------------------------- batch-first forms
def funnel_constants(s_star: ArrayLike, fov: ArrayLike) -> tuple[Array, Array]:
    """``(C_lo, C_hi)`` from the field of view, eqs. (18)-(19).

    ``fov`` is ``[[p_min, p_max], [q_min, q_max]]``; ``C_lo = s* - s_min``, ``C_hi = s_max - s*``.
    """
    s_star = np.asarray(s_star, dtype=float)
    fov = np.asarray(fov, dtype=float)
    return s_star - fov[..., 0], fov[..., 1] - s_star


def rho_floor(rho_inf: ArrayLike, C_lo: ArrayLike, C_hi: ArrayLike) -> Array:
    """The limit of (17), ``rho_inf / max(C_lo, C_hi)`` (normalized by the funnel's width)."""
    return np.asarray(rho_inf, float) / np.maximum(C_lo, C_hi)


_rho = batch(rho_k)
_rho_rate = batch(rho_rate_k)
_side = batch(side_bound_k)
_eps = batch(eps_k)
_bounds = batch(bounds_k, 2)
jacobian = batch(jacobian_k)
delta = batch(delta_k)
funnel_ratio = batch(ratio_k)


def performance(t: ArrayLike, rho_inf: ArrayLike, C_lo: ArrayLike, C_hi: ArrayLike, decay: ArrayLike) -> Array:
    """:func:`rho_k` (17) per coordinate at times ``t`` (...), against per-coordinate parameters (..., 2)."""
    return _rho(np.asarray(t, float)[..., None], rho_floor(rho_inf, C_lo, C_hi), decay)


def performance_rate(t: ArrayLike, rho_inf: ArrayLike, C_lo: ArrayLike, C_hi: ArrayLike, decay: ArrayLike) -> Array:
    """:func:`rho_rate_k` per coordinate at times ``t`` (...)."""
    return _rho_rate(np.asarray(t, float)[..., None], rho_floor(rho_inf, C_lo, C_hi), decay)


def bounds(rho: ArrayLike, C_lo: ArrayLike, C_hi: ArrayLike) -> tuple[Array, Array]:
    """:func:`bounds_k` (16), batch-first."""
    return _bounds(rho, C_lo, C_hi)


def per_side_bounds(t: ArrayLike, rho_inf: ArrayLike, C_lo: ArrayLike, C_hi: ArrayLike,
                    decay: ArrayLike) -> tuple[Array, Array]:
    """visform's per-side funnel (S1) (:func:`side_bound_k`) at times ``t`` (...): ``(lower, upper)``."""
    t = np.asarray(t, float)[..., None]
    return -_side(t, C_lo, rho_inf, decay), _side(t, C_hi, rho_inf, decay)


def transform_offset(C_lo: ArrayLike, C_hi: ArrayLike, kind: str | ArrayLike) -> Array:
    """Offset ``eps0`` subtracted from (22): 0 for ``"paper"``, ``ln(C_lo/C_hi)`` for ``"centered"``.

    ``kind`` is one name or an array of names, one per batch element (shape of C_lo less its last axis).
    """
    kind = np.asarray(kind)
    unknown = set(np.unique(kind).tolist()) - set(TRANSFORMS)
    if unknown:
        raise ValueError(f"transform must be one of {TRANSFORMS}, got {sorted(unknown)}")
    C_lo = np.asarray(C_lo, float)
    C_hi = np.asarray(C_hi, float)
    return np.where((kind == "centered")[..., None], np.log(C_lo / C_hi), 0.0)


def transform(eps: ArrayLike, C_lo: ArrayLike, C_hi: ArrayLike, offset: ArrayLike = 0.0) -> Array:
    """Error transformation ``xi = T(eps)``, eq. (21): ``(e^{eps} C_hi - C_lo)/(e^{eps} + 1)``.

    With ``offset`` the argument is ``eps + offset`` (``"centered"``: T(0) = 0).
    Written with a logistic so that it is finite for any finite ``eps``.
    """
    z = np.asarray(eps, float) + np.asarray(offset, float)
    sig = 0.5 * (1.0 + np.tanh(0.5 * z))  # e^z / (e^z + 1)
    return sig * (np.asarray(C_hi) + np.asarray(C_lo)) - np.asarray(C_lo)


def inverse_transform(xi: ArrayLike, C_lo: ArrayLike, C_hi: ArrayLike, offset: ArrayLike = 0.0) -> Array:
    """:func:`eps_k` (22), batch-first; NaN outside ``-C_lo < xi < C_hi`` (callers clamp first, see control.ppc)."""
    xi = np.asarray(xi, float)
    ok = (xi > -np.asarray(C_lo)) & (xi < np.asarray(C_hi))
    return np.where(ok, _eps(np.where(ok, xi, 0.0), C_lo, C_hi, offset), np.nan)


def steady_state_bias(rho_inf: ArrayLike, C_lo: ArrayLike, C_hi: ArrayLike) -> Array:
    """Image error left by ``eps = 0`` once ``rho = rho_inf / max C`` with the paper's (21).

    ``e = T(0) rho_inf / max(C_lo, C_hi) = rho_inf (C_hi - C_lo) / (2 max(C_lo, C_hi))``.
    """
    C_lo = np.asarray(C_lo, float)
    C_hi = np.asarray(C_hi, float)
    return np.asarray(rho_inf, float) * (C_hi - C_lo) / (2.0 * np.maximum(C_lo, C_hi))
