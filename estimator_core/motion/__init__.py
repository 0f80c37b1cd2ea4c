"""Reference motions of the end effector: rest-to-rest trajectories, the rigid-model drive
feedforward (section 4.1) and ZV/ZVD input shaping."""

from estimator_core.motion.shaping import Shaper, shaped
from estimator_core.motion.trajectories import (
    Trajectory,
    TrajectoryError,
    default_line,
    feedforward,
)

__all__ = ["Shaper", "Trajectory", "TrajectoryError", "default_line", "feedforward", "shaped"]
