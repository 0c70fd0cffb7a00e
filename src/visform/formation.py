"""A formation: a tree (forest) of leader-follower pairs, and the motion of its driven robots.

Robots are indexed 0..N-1; every robot has at most one leader. Robots without
a leader are *driven* by a piecewise-constant velocity profile; every other robot
is a *follower* and runs the law on the image of its leader's ball. The per-follower
law parameters are one record per follower (:data:`visform.control.records.PARAMS`, an array (F,)).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import ArrayLike

from visform.camera import Camera, feature
from visform.geometry import Array, relative_pose


@dataclass(frozen=True)
class VelocityProfile:
    """Piecewise-constant ``(v, omega)``: ``values[i]`` applies from ``times[i]`` on (``times[0] = 0``)."""

    times: Array  # (K,)
    values: Array  # (K, 2)

    @classmethod
    def constant(cls, v: float, omega: float) -> VelocityProfile:
        return cls(np.array([0.0]), np.array([[float(v), float(omega)]]))

    def at(self, t: ArrayLike) -> Array:
        """``(v, omega)`` at times ``t`` (...,) -> (..., 2)."""
        i = np.searchsorted(self.times, np.asarray(t, float), side="right") - 1
        return self.values[np.clip(i, 0, len(self.times) - 1)]

    def breakpoints(self) -> Array:
        """Times where the command jumps (the integrator restarts there)."""
        return self.times[1:]

    def speed_jump(self, span: float) -> float:
        """The largest sum of the jumps of ``v`` within any closed interval of length ``span`` (m/s): how far the
        stepped speed can change in that time (the certified law's ``leader_jump``, docs/certified.md 2a)."""
        dv = np.abs(np.diff(self.values[:, 0]))
        t = self.times[1:]
        return max((float(dv[(t >= a) & (t <= a + span)].sum()) for a in t), default=0.0)

    def largest_turn_rate(self) -> float:
        """The largest ``|omega|`` of the profile (rad/s)."""
        return float(np.abs(self.values[:, 1]).max(initial=0.0))


@dataclass(frozen=True)
class Formation:
    """The tree of pairs with everything the simulator needs to know about it."""

    names: tuple[str, ...]
    leader: Array  # (N,) int, -1 for driven robots
    camera: Camera
    params: np.recarray  # visform.control.records.PARAMS records, batched over followers (F,)
    height: Array  # (F,) true h of each pair, known to the simulator only
    profiles: tuple[VelocityProfile, ...]  # one per driven robot, in order of `driven`

    def __post_init__(self) -> None:
        leader = np.asarray(self.leader, int)
        n = len(self.names)
        if leader.shape != (n,) or ((leader < -1) | (leader >= n)).any():
            raise ValueError("leader must hold, per robot, the index of its leader or -1")
        # every chain of leaders must end at a driven robot (a forest: no cycles)
        for i in range(n):
            seen, j = set(), i
            while j >= 0:
                if j in seen:
                    raise ValueError(f"robot {self.names[i]!r} is on a cycle of leaders")
                seen.add(j)
                j = int(leader[j])

    @cached_property
    def followers(self) -> Array:
        """Indices of the robots that have a leader (F,)."""
        return np.flatnonzero(np.asarray(self.leader) >= 0)

    @cached_property
    def leaders_of_followers(self) -> Array:
        """Index of each follower's leader (F,)."""
        return np.asarray(self.leader)[self.followers]

    @cached_property
    def driven(self) -> Array:
        """Indices of the robots without a leader (R,)."""
        return np.flatnonzero(np.asarray(self.leader) < 0)

    @property
    def follower_names(self) -> list[str]:
        return [self.names[i] for i in self.followers]

    @property
    def pair_names(self) -> list[str]:
        """``"R1-R2"`` (leader-follower) for each follower."""
        pairs = zip(self.followers, self.leaders_of_followers, strict=True)
        return [f"{self.names[j]}-{self.names[i]}" for i, j in pairs]

    def driven_velocity(self, t: ArrayLike) -> Array:
        """``(v, omega)`` of the driven robots at time t, (R, 2); at times t (...,): (..., R, 2)."""
        if not self.profiles:
            return np.zeros(np.shape(t) + (0, 2))
        return np.stack([p.at(t) for p in self.profiles], axis=-2)

    def breakpoints(self, duration: float) -> Array:
        """Sorted times in ``(0, duration)`` where a driven robot's command jumps."""
        b = [p.breakpoints() for p in self.profiles]
        b = np.unique(np.concatenate(b)) if b else np.zeros(0)
        return b[(b > 0) & (b < duration)]

    def observe(self, poses: ArrayLike) -> tuple[Array, Array]:
        """True relative pose (..., F, 3) of each follower's leader and the ball's feature (..., F, 2).

        ``poses`` is (..., N, 3): eqs. (2), (4), (10), (13).
        """
        poses = np.asarray(poses, float)
        rel = relative_pose(poses[..., self.leaders_of_followers, :], poses[..., self.followers, :])
        return rel, feature(rel, self.height)
