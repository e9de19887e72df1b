"""gtsam factors for the offline smoother: dynamics between steps, learned measurements, priors,
zero velocity."""

from fusion.factors.pivot import dynamics_factor, measurement_factor, prior_factor, zero_velocity_factor

__all__ = ["dynamics_factor", "measurement_factor", "prior_factor", "zero_velocity_factor"]
