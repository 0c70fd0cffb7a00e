"""Control laws: the paper's adaptive PPC-IBVS law (25)-(27), visform's sampled-data law, the
IBVS baseline, and the per-frame loop around them (one scalar kernel per follower).

The names below are imported on first use (PEP 562): ``visform.control.records`` (law names, the
records' layouts) is then importable without the compiled kernels (``visform --help`` needs no numba).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from visform.control.follower import Follower, FollowerInfo
    from visform.control.ppc import Diagnostics, LawOutput, make_params, ppc_law, project_lam_hat
    from visform.control.records import PARAMS, Law, OnLost

__all__ = ["PARAMS", "Diagnostics", "Follower", "FollowerInfo", "Law", "LawOutput", "OnLost", "make_params",
           "ppc_law", "project_lam_hat"]


def __getattr__(name: str) -> Any:
    """The package's names, each imported from its module when first asked for."""
    if name in ("Follower", "FollowerInfo"):
        from visform.control import follower as mod
    elif name in ("Diagnostics", "LawOutput", "make_params", "ppc_law", "project_lam_hat"):
        from visform.control import ppc as mod
    elif name in ("PARAMS", "Law", "OnLost"):
        from visform.control import records as mod
    else:
        raise AttributeError(f"module 'visform.control' has no attribute {name!r}")
    return getattr(mod, name)
