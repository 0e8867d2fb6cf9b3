"""The simulated vehicle: rigid-body quadrotor, rotors, disturbances and sensor noise."""

from sitl.vehicle.disturbance import Disturbance, make_disturbance
from sitl.vehicle.quadrotor import G, Quadrotor
from sitl.vehicle.sensors import Estimate, Sensors

__all__ = ["Disturbance", "Estimate", "G", "Quadrotor", "Sensors", "make_disturbance"]
