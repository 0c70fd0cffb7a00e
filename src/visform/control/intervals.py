"""Interval arithmetic for the certified law's enclosures (docs/certified.md, section 2, "Floating point"): the
outward widening of every computed bound and the ranges of products, squares and quotients of intervals, one place
for (C1)-(C3), (L1)-(L4) and (V1)-(V3)."""

from __future__ import annotations

import math

from visform.jit import kernel

ROUND_REL, ROUND_ABS = 1e-9, 1e-13  # outward rounding of every bound (outward_k)


@kernel
def outward_k(x: float) -> float:
    """The margin by which a computed bound of size ``|x|`` is widened outward (docs/certified.md, section 2,
    "Floating point"): ``ROUND_ABS + ROUND_REL |x|``, far above the rounding of the few dozen operations behind it."""
    return ROUND_ABS + ROUND_REL * abs(x)


@kernel
def sq_range_k(lo: float, hi: float) -> tuple[float, float]:
    """The range of ``x^2`` for ``x`` in ``[lo, hi]``."""
    a, b = lo * lo, hi * hi
    return (0.0 if lo <= 0.0 <= hi else min(a, b)), max(a, b)


@kernel
def prod_range_k(alo: float, ahi: float, blo: float, bhi: float) -> tuple[float, float]:
    """The range of ``x y`` for ``x`` between ``alo`` and ``ahi``, ``y`` between ``blo`` and ``bhi`` (either order)."""
    c1, c2, c3, c4 = alo * blo, alo * bhi, ahi * blo, ahi * bhi
    return min(min(c1, c2), min(c3, c4)), max(max(c1, c2), max(c3, c4))


@kernel
def div_range_k(alo: float, ahi: float, blo: float, bhi: float) -> tuple[float, float]:
    """The range of ``x / y`` for ``x`` in ``[alo, ahi]`` and ``y`` in ``[blo, bhi]``, which must not contain 0
    (else the whole line), widened outward."""
    if not (blo > 0.0 or bhi < 0.0):
        return -math.inf, math.inf
    lo, hi = prod_range_k(alo, ahi, 1.0 / bhi, 1.0 / blo)
    return lo - outward_k(lo), hi + outward_k(hi)
