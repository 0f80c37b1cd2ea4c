"""The end-effector controller of section 5 (16)-(19) -- rigid feedthrough, PD through D_r, the
bending-mode compensation G_c, high-passes -- with the modal damping beyond the paper, and the
discrete LTI filters it uses."""

from estimator_core.control.controller import Controller, ControllerParameters
from estimator_core.control.filters import HighPassParameters

__all__ = ["Controller", "ControllerParameters", "HighPassParameters"]
