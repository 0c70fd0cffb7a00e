"""The plants of the sampled loop: what moves the robots between frames (``[sim] plant``).

A :class:`Plant` holds every robot's command over one piece of a frame at a time (the pieces of
:class:`visform.sim.frames.Schedule`) and gives the robots' poses after it:

- :class:`KinematicPlant` (``plant = "kinematic"``, the default): every robot on its exact unicycle arc (1),
  each follower's velocity loop a member of its ``[limits]`` velocity loop (gain, dead time, first-order lag;
  ``[sim] velocity_loop_member``; :func:`visform.sim.engine.lagged_move_k`): the arithmetic of the compiled loop
  :func:`visform.sim.engine.run_k`, so a run through either gives the same numbers;
- :class:`visform.sim.mujoco_plant.MujocoPlant` (``plant = "mujoco"``): MuJoCo's physics of two-wheeled robots.

Which camera measures them is a separate choice (``[measurement] source``, :mod:`visform.sim.sources`).
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from visform.geometry import Array
from visform.sim import engine

PLANTS = ("kinematic", "mujoco")


class Plant(Protocol):
    """What the frame loop asks of a plant."""

    def poses(self) -> Array:
        """(N, 3) every robot's ``x, y, theta`` now (the caller does not modify it)."""
        ...

    def heading(self) -> Array:
        """(N, 2) the cosine and sine of every robot's heading now (as the plant carries them)."""
        ...

    def advance(self, u: Array, dt: float) -> None:
        """Every robot for ``dt`` s with its command ``u`` (N, 2) held (one piece of a frame)."""

    def state(self) -> dict:
        """The plant's own state beyond the poses (the velocity loops', MuJoCo's), for inspection."""
        ...


class KinematicPlant:
    """Unicycles (1) behind velocity loops: :func:`visform.sim.engine.lagged_move_k` on the records'
    ``plant_loop`` (``prm`` (F,) the followers' controller records, ``fol`` (F,) their robot indices), from ``poses0``
    (N, 3) at rest, with the compiled loop's start (the heading's cosine and sine carried along the arcs)."""

    def __init__(self, prm: np.ndarray, fol: Array, poses0: Array):
        self.prm = np.ascontiguousarray(prm)
        self.fol = np.asarray(fol, np.int64)
        n = len(poses0)
        self._poses = np.array(poses0, float)
        self._heading = np.empty((n, 2))
        engine.set_heading_k(self._poses, self._heading)
        self._trig = np.zeros((n, 3))
        self._trig[:, 2] = 1.0  # the half turn h = 0: sin 0, cos 0
        self._velocity = np.zeros((n, 2))  # the velocity loops' outputs (the followers')
        self._scratch = np.zeros((n, 2))
        self._delay = np.empty((n, engine.N_DELAY))  # the dead times' state (engine.lagged_move_k)
        for i in range(n):
            engine.reset_delay_k(self._delay, i)

    def poses(self) -> Array:
        return self._poses

    def heading(self) -> Array:
        return self._heading

    def advance(self, u: Array, dt: float) -> None:
        engine.lagged_move_k(self.prm, self.fol, self._poses, self._heading, self._trig, u, self._velocity,
                             self._scratch, self._delay, dt)

    def state(self) -> dict:
        """The followers' velocity-loop outputs ``velocity`` (N, 2) (the commands themselves without a lag)."""
        return {"velocity": self._velocity.copy()}


def plant_kind(plant: str | None, source: str) -> str:
    """The plant a run uses: ``plant`` when given, else the one ``source`` has always meant (MuJoCo's physics
    with ``source = "mujoco"``, an old scenario's meaning; the kinematic plant otherwise)."""
    if plant is None:
        return "mujoco" if source == "mujoco" else "kinematic"
    if plant not in PLANTS:
        raise ValueError(f"sim.plant: {plant!r} is not one of {', '.join(PLANTS)}")
    return plant


def make_plant(kind: str, formation, prm: np.ndarray | None, poses0: Array, ball_radius: float, scene=None) -> Plant:
    """The plant ``kind`` (:data:`PLANTS`) of a run of ``formation`` from ``poses0`` (``prm``: the runs' loop
    parameters, which the kinematic plant integrates with; MuJoCo's does without)."""
    if kind == "kinematic":
        if prm is None:
            raise ValueError("the kinematic plant needs the loop parameters (prm)")
        return KinematicPlant(prm, formation.followers, poses0)
    if kind == "mujoco":
        from visform.sim.mujoco_plant import MujocoPlant  # the optional extra, imported when asked for

        return MujocoPlant(formation, poses0, ball_radius, scene=scene)
    raise ValueError(f"sim.plant: {kind!r} is not one of {', '.join(PLANTS)}")
