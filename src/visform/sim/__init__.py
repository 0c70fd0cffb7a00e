"""Simulators: how time advances, nothing else.

:mod:`visform.sim.continuous` integrates the closed loop in continuous time; :mod:`visform.sim.frames` runs it at
camera rate (compiled, :mod:`visform.sim.engine`, or frame by frame on any plant, :mod:`visform.sim.plant`, with any
measurement source, :mod:`visform.sim.sources`). :mod:`visform.sim.scenarios` runs a scenario in the mode it names;
its functions are re-exported here.
"""

from visform.sim.continuous import output_times, simulate_continuous
from visform.sim.scenarios import batch_key, measurement_model, run_generator, scene_source, simulate, simulate_batch

__all__ = ["batch_key", "measurement_model", "output_times", "run_generator", "scene_source", "simulate",
           "simulate_batch", "simulate_continuous"]
