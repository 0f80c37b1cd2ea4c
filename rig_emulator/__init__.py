"""The emulated rig and the loops around it.

* :mod:`rig_emulator.plant` -- the rig itself: truth integration (RK4 with sled servos), the
  encoders and strain gauges, the emulator block ``step(command) -> (measurement, truth)``;
* :mod:`rig_emulator.loop` -- runs over the plant: the closed loop of Fig. 6 wired in one place
  (plant -> actuator filters -> DAE UKF -> controller), open-loop feedforward runs, the
  stability map. The real-time process around it is ``server.loop``.
"""
