"""The simulated vehicle: rigid-body quadrotor, rotors, disturbances, wind, sensor noise and
the autopilot's estimator."""

from sitl.vehicle.disturbance import Disturbance, make_disturbance
from sitl.vehicle.estimator import Estimator, GaussMarkov
from sitl.vehicle.quadrotor import G, Quadrotor
from sitl.vehicle.sensors import Estimate, Sensors
from sitl.vehicle.wind import Wind, make_wind

__all__ = [
    "Disturbance",
    "Estimate",
    "Estimator",
    "G",
    "GaussMarkov",
    "Quadrotor",
    "Sensors",
    "Wind",
    "make_disturbance",
    "make_wind",
]
