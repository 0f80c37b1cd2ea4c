"""The estimator of Fig. 2: unscented-transform primitives, the actuator filters (14)-(15), the
DAE UKF in local minimal coordinates (4)-(13), the block that chains them, and a filterpy build
of the same algorithm that the tests hold it against."""

from estimator_core.estimation.actuator_filter import ActuatorFilterParameters, ActuatorFilters
from estimator_core.estimation.dae_ukf import DaeUkfParameters
from estimator_core.estimation.estimator import Estimator, EstimatorParameters

__all__ = ["ActuatorFilterParameters", "ActuatorFilters", "DaeUkfParameters", "Estimator",
           "EstimatorParameters"]
