"""Simulators: how time advances, nothing else."""

from visform.sim.continuous import output_times, simulate_continuous

__all__ = ["output_times", "simulate_continuous"]
