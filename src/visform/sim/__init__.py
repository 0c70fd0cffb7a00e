"""Simulators: how time advances, nothing else."""

from visform.sim.continuous import output_times, simulate_continuous

__all__ = ["output_times", "simulate_continuous"]


def simulate(scenario, progress=None):
    """Run a validated :class:`visform.scenario.Scenario` in the mode its ``[sim]`` table names."""
    cfg = scenario.spec.sim
    if cfg.mode == "continuous":
        return simulate_continuous(
            scenario.formation, scenario.poses0, scenario.lam_hat0, scenario.spec.duration,
            output_rate_hz=cfg.output_rate_hz, method=cfg.method, rtol=cfg.rtol, atol=cfg.atol,
            name=scenario.name, progress=progress,
        )
    raise ValueError(f"unknown sim.mode {cfg.mode!r}")


__all__ += ["simulate"]
