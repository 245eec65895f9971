"""The ``dynamixel`` plant plugin: Leo on seven XM430-W210 servos over Protocol 2.0 (see docs/hardware.md)."""

from mpmlctl_plugins.plants.dynamixel.config import DynamixelConfig, ServoConfig, Servos
from mpmlctl_plugins.plants.dynamixel.hw import ServoInfo, check, scan
from mpmlctl_plugins.plants.dynamixel.plant import DynamixelPlant

__all__ = ["DynamixelConfig", "DynamixelPlant", "ServoConfig", "ServoInfo", "Servos", "check", "scan"]
