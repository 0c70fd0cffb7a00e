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
    if cfg.mode == "sampled":
        import numpy as np

        from visform.sim.sampled import MeasurementModel, simulate_sampled

        m = scenario.spec.measurement
        return simulate_sampled(
            scenario.formation, scenario.loop_params(), scenario.poses0, scenario.spec.duration,
            frame_rate_hz=cfg.frame_rate_hz, output_rate_hz=cfg.output_rate_hz,
            measurement=MeasurementModel(m.noise_px, m.quantize, m.dropout_prob, m.dropout_burst_frames,
                                         m.source, m.ball_radius, m.image_noise, m.blur_px),
            rng=np.random.default_rng(cfg.seed), name=scenario.name, progress=progress,
        )
    raise ValueError(f"unknown sim.mode {cfg.mode!r}")


__all__ += ["simulate"]
