"""The numerical core of flexrig: the model, the estimator and the controller of the paper.

Subpackages, each importable on its own (this file imports nothing, so the numba-free modules
``params`` and ``tunables`` load without numba):

* :mod:`estimator_core.model` -- the rig's equations: beam elements and modes, the DAE (1),
  rigid kinematics, linear analyses, the points of the links for drawing;
* :mod:`estimator_core.estimation` -- the estimator of Fig. 2: unscented transform, actuator
  filters (14)-(15), DAE UKF (4)-(13), and a filterpy build of the same for checking;
* :mod:`estimator_core.control` -- the end-effector controller (16)-(19) with its LTI filters;
* :mod:`estimator_core.motion` -- reference trajectories, the rigid feedforward, input shaping;
* top level: ``params`` (rig parameters), ``tunables`` (names, bounds and units of what a user
  may tune), ``linalg`` (small dense kernels), ``_jit`` (the numba switch and cache).
"""
