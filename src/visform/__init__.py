"""visform: vision-only leader-follower formation control with prescribed performance.

The chain of the paper, one module a step: :mod:`visform.geometry` (1)-(5),
:mod:`visform.camera` (6)-(14), :mod:`visform.funnel` (16)-(22),
:mod:`visform.control` (25)-(27), :mod:`visform.formation`, :mod:`visform.sim`,
:mod:`visform.scenario`, :mod:`visform.results`, :mod:`visform.cli`.
"""

from visform.camera import Camera
from visform.control import Follower

__version__ = "0.1.0"
__all__ = ["Camera", "Follower", "__version__"]
