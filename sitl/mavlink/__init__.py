"""The SITL's MAVLink endpoint: UDP links, telemetry streams, commands, parameters, signing."""
