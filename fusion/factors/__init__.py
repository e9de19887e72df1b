"""gtsam factors for the offline smoother: dynamics between steps, learned measurements, the pads'
torque ratio and its offset, priors, zero velocity."""

from fusion.factors.pivot import (
                                  dynamics_factor,
                                  measurement_factor,
                                  offset_factor,
                                  prior_factor,
                                  torque_factor,
                                  zero_velocity_factor,
)

__all__ = ["dynamics_factor", "measurement_factor", "offset_factor", "prior_factor", "torque_factor",
           "zero_velocity_factor"]
