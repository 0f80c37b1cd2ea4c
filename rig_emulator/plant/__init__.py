"""The emulated rig: truth kernels, sensors and the emulator block."""

from rig_emulator.plant.emulator import EmulatorConfig, RigEmulator, rest_command
from rig_emulator.plant.sensors import SensorParameters

__all__ = ["EmulatorConfig", "RigEmulator", "SensorParameters", "rest_command"]
