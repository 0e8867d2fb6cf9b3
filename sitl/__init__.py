"""Bundled Python SITL: a PX4-like quadrotor with a camera, over MAVLink/UDP."""
