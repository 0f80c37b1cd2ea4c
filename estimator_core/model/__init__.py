"""The rig's equations: the long link's beam elements and modal basis, the equations of motion
(1) in floating-frame coordinates (:mod:`.dynamics`), the rigid-equivalent kinematics, the linear
analyses at a pose and the points of the links for drawing."""

from estimator_core.model.analysis import drives_locked_modes, rest_state
from estimator_core.model.kinematics import (
    KinematicsError,
    forward_kinematics,
    inverse_kinematics,
    rigid_angles,
)
from estimator_core.model.modes import MAX_MODES, MODE_FAMILIES, ModalBasis, modal_basis

__all__ = ["MAX_MODES", "MODE_FAMILIES", "KinematicsError", "ModalBasis", "drives_locked_modes",
           "forward_kinematics", "inverse_kinematics", "modal_basis", "rest_state",
           "rigid_angles"]
