"""Control laws: the paper's adaptive PPC-IBVS law (25)-(27) and the robot-loop wrapper."""

from visform.control.follower import Follower
from visform.control.ppc import Diagnostics, LawOutput, LawParams, make_params, ppc_law, project_lam_hat

__all__ = ["Diagnostics", "Follower", "LawOutput", "LawParams", "make_params", "ppc_law", "project_lam_hat"]
