"""visform: vision-only leader-follower formation control with prescribed performance.

The chain of the paper, one module a step: :mod:`visform.geometry` (1)-(5),
:mod:`visform.camera` (6)-(14), :mod:`visform.funnel` (16)-(22),
:mod:`visform.control` (25)-(27), :mod:`visform.formation`, :mod:`visform.sim`,
:mod:`visform.scenario`, :mod:`visform.results`, :mod:`visform.cli`.

``visform.Camera`` and ``visform.Follower`` are imported on first use: importing the package (as
``visform --help`` does) loads neither numba nor numpy.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from visform.camera import Camera
    from visform.control import Follower

__version__ = "0.1.0"
__all__ = ["Camera", "Follower", "__version__"]


def __getattr__(name: str) -> Any:
    """``Camera`` and ``Follower``, imported when first asked for (PEP 562)."""
    if name == "Camera":
        from visform.camera import Camera

        return Camera
    if name == "Follower":
        from visform.control import Follower

        return Follower
    raise AttributeError(f"module 'visform' has no attribute {name!r}")
