"""Prescribed-performance funnel and error transformation, eqs. (16)-(22), J and delta.

Everything acts per image coordinate ``k`` (p and q), batch-first: arrays end in
an axis of length 2 or broadcast against one.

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

import numpy as np
from numpy.typing import ArrayLike

from visform.geometry import Array

TRANSFORMS = ("paper", "centered")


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


def performance(t: ArrayLike, rho_inf: ArrayLike, C_lo: ArrayLike, C_hi: ArrayLike, decay: ArrayLike) -> Array:
    """Performance function rho_k(t), eq. (17): ``(1 - r) e^{-l t} + r``, ``r = rho_inf/max(C_lo, C_hi)``."""
    r = rho_floor(rho_inf, C_lo, C_hi)
    return (1.0 - r) * np.exp(-np.asarray(decay, float) * np.asarray(t, float)[..., None]) + r


def performance_rate(t: ArrayLike, rho_inf: ArrayLike, C_lo: ArrayLike, C_hi: ArrayLike, decay: ArrayLike) -> Array:
    """``d rho_k / dt`` of eq. (17)."""
    r = rho_floor(rho_inf, C_lo, C_hi)
    l = np.asarray(decay, float)
    t = np.asarray(t, float)
    return -l * (1.0 - r) * np.exp(-l * t[..., None])


def bounds(rho: ArrayLike, C_lo: ArrayLike, C_hi: ArrayLike) -> tuple[Array, Array]:
    """The funnel on the image error, eq. (16): ``(-C_lo rho, C_hi rho)``."""
    rho = np.asarray(rho, float)
    return -np.asarray(C_lo) * rho, np.asarray(C_hi) * rho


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
    z = np.asarray(eps, float) + offset
    sig = 0.5 * (1.0 + np.tanh(0.5 * z))  # e^z / (e^z + 1)
    return sig * (np.asarray(C_hi) + np.asarray(C_lo)) - np.asarray(C_lo)


def inverse_transform(xi: ArrayLike, C_lo: ArrayLike, C_hi: ArrayLike, offset: ArrayLike = 0.0) -> Array:
    """Transformed error ``eps = ln((xi + C_lo)/(C_hi - xi)) - offset``, eq. (22).

    Defined only for ``-C_lo < xi < C_hi``; callers clamp first (see control.ppc).
    """
    xi = np.asarray(xi, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.log((xi + C_lo) / (C_hi - xi)) - offset


def jacobian(xi: ArrayLike, rho: ArrayLike, C_lo: ArrayLike, C_hi: ArrayLike) -> Array:
    """``J_k = d eps_k / d e_k = (C_hi + C_lo) / ((xi + C_lo)(C_hi - xi) rho)`` (corrected, NOTES.md 2).

    The paper prints ``C_hi - C_lo`` in the numerator; differentiating (22) gives
    the sum, which is positive everywhere inside the funnel.
    """
    xi = np.asarray(xi, float)
    return (np.asarray(C_hi) + C_lo) / ((xi + C_lo) * (C_hi - xi) * rho)


def delta(xi: ArrayLike, rho_rate: ArrayLike) -> Array:
    """``delta_k = -rho'_k xi_k`` of eq. (24), so that ``eps' = J (e' + delta)``."""
    return -np.asarray(rho_rate, float) * np.asarray(xi, float)


def steady_state_bias(rho_inf: ArrayLike, C_lo: ArrayLike, C_hi: ArrayLike) -> Array:
    """Image error left by ``eps = 0`` once ``rho = rho_inf / max C`` with the paper's (21).

    ``e = T(0) rho_inf / max(C_lo, C_hi) = rho_inf (C_hi - C_lo) / (2 max(C_lo, C_hi))``.
    """
    C_lo = np.asarray(C_lo, float)
    C_hi = np.asarray(C_hi, float)
    return np.asarray(rho_inf, float) * (C_hi - C_lo) / (2.0 * np.maximum(C_lo, C_hi))


def per_side_bounds(
    t: ArrayLike, rho_inf: ArrayLike, C_lo: ArrayLike, C_hi: ArrayLike, decay: ArrayLike
) -> tuple[Array, Array]:
    """visform's per-side funnel (docs/sampled.md, eq. (S1)), in image-error units.

    ``lower = -((C_lo - rho_inf) e^{-l t} + rho_inf)``, ``upper = (C_hi - rho_inf) e^{-l t} + rho_inf``:
    each side starts at its own distance to the image edge, as (16)-(19), decays at
    the same rate l, and ends at ``rho_inf`` (not at ``C rho_inf / max C``, which is
    below a pixel on the side nearer the edge).
    """
    rho_inf = np.asarray(rho_inf, float)
    decay_t = np.exp(-np.asarray(decay, float) * np.asarray(t, float)[..., None])
    lo = (np.asarray(C_lo) - rho_inf) * decay_t + rho_inf
    hi = (np.asarray(C_hi) - rho_inf) * decay_t + rho_inf
    return -lo, hi
