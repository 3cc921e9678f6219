"""The inexplicit prior: motor image directions, the rule-based basic controller, calibration."""

from ipk_jax.priors.basic import basic_action
from ipk_jax.priors.calibration import Calibration, calibrate, direction_table

__all__ = ["Calibration", "basic_action", "calibrate", "direction_table"]
