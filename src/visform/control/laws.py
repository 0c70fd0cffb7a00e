"""The table of laws: each law's value (:class:`Law`) and what it is and needs (:data:`LAW_INFO`).

Plain Python (no numpy): ``visform compare --help`` names the laws without loading the records' layouts.
:mod:`visform.control.records` re-exports every name here.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum


class Law(IntEnum):
    """The law a follower runs (``controller.law``)."""

    PAPER = 0  # the paper's adaptive PPC-IBVS law (25)-(27)
    SAMPLED = 1  # visform's sampled-data law (S1)-(S6), docs/sampled.md
    IBVS = 2  # classic IBVS with the true h, no funnel: the baseline
    FUNNEL_SD = 3  # sampled-data funnel control (Lanza et al., arXiv 2303.00523), docs/baselines.md
    CBF = 4  # IBVS filtered by a sampled-data CBF keeping the ball in the image (Breeden et al.), docs/baselines.md
    CERTIFIED = 5  # the sampled law with a per-frame worst-case certificate (C1)-(C3), docs/certified.md


@dataclass(frozen=True)
class LawInfo:
    """What a law is and what it needs: the one place every check, builder and command reads it from
    (:data:`LAW_INFO`). The kernels branch on the :class:`Law` values themselves (numba reads no table)."""

    law: Law
    continuous: bool  # has a continuous-time form (continuous_law_k): runs with sim.mode = "continuous"
    filtered: bool  # runs the sampled law's filter (S2)-(S3) and funnel (S1); its estimate of 1/h is the filter's
    needs_true_h: bool  # a baseline given the true h: make_loop_params needs lam_true = 1/h
    needs_limits: bool  # bounds its worst case by the actuator limits: needs finite v_max and omega_max
    certifies: bool  # carries a per-frame certificate (flags), for a declared bound on the leader's speed
    compared: bool  # run by ``visform compare`` without --laws (where the scenario's mode runs it)
    summary: str  # one line: what it is

    @property
    def name(self) -> str:
        """The law's name in scenario files (``controller.law``)."""
        return self.law.name.lower()


LAW_INFO: dict[Law, LawInfo] = {i.law: i for i in (
    LawInfo(Law.PAPER, continuous=True, filtered=False, needs_true_h=False, needs_limits=False, certifies=False,
            compared=True, summary="the paper's adaptive PPC-IBVS law (25)-(27)"),
    LawInfo(Law.SAMPLED, continuous=False, filtered=True, needs_true_h=False, needs_limits=False, certifies=False,
            compared=True, summary="visform's sampled-data law (S1)-(S6)"),
    LawInfo(Law.IBVS, continuous=True, filtered=False, needs_true_h=True, needs_limits=False, certifies=False,
            compared=True, summary="classic IBVS with the true h, no funnel"),
    LawInfo(Law.FUNNEL_SD, continuous=False, filtered=False, needs_true_h=False, needs_limits=False, certifies=False,
            compared=False, summary="sampled-data funnel control (Lanza et al.)"),
    LawInfo(Law.CBF, continuous=True, filtered=False, needs_true_h=True, needs_limits=False, certifies=False,
            compared=False, summary="IBVS filtered by a sampled-data CBF (Breeden et al.)"),
    LawInfo(Law.CERTIFIED, continuous=False, filtered=True, needs_true_h=False, needs_limits=True, certifies=True,
            compared=False, summary="the sampled law with a per-frame worst-case certificate (C1)-(C3)"),
)}
assert tuple(LAW_INFO) == tuple(sorted(Law, key=int)), "one row per law, in value order"


def law_info(law: str | int | Law) -> LawInfo:
    """The row of :data:`LAW_INFO` of a law given by name (``"sampled"``) or value; a clear error on an unknown one."""
    got = [i for i in LAW_INFO.values() if (i.name == law if isinstance(law, str) else i.law == law)]
    if not got:
        raise ValueError(f"law must be one of {', '.join(f'{i.name} ({int(i.law)})' for i in LAW_INFO.values())}, "
                         f"got {law!r}")
    return got[0]


def law_names(**capabilities: bool) -> tuple[str, ...]:
    """The names of the laws (value order) whose :class:`LawInfo` has the given capabilities, e.g.
    ``law_names(continuous=True)``; all of them without any."""
    return tuple(i.name for i in LAW_INFO.values() if all(getattr(i, k) == v for k, v in capabilities.items()))
