"""Exceptions of the vehicle link; every one names what failed."""

from __future__ import annotations


class LinkError(RuntimeError):
    """Base of every error the vehicle link raises."""


class LinkConfigError(LinkError):
    """The link cannot be opened as configured (bad URL, unsupported baud, unreadable key)."""


class ProfileMismatchError(LinkConfigError):
    """The vehicle found does not fit the profile (e.g. its autopilot and ``link.backend``):
    a profile error found at connect, so ``companion run`` exits 2 as for a bad profile."""


class LinkClosedError(LinkError):
    """The link was used after ``close()`` (or before ``connect()``)."""


class ConnectTimeoutError(LinkError):
    """No HEARTBEAT from the configured autopilot within the connect timeout."""


class CommandTimeoutError(LinkError):
    """A COMMAND_LONG got no COMMAND_ACK after every retry."""

    def __init__(self, command: int, name: str, attempts: int, timeout_s: float) -> None:
        super().__init__(
            f"command {name} ({command}) got no COMMAND_ACK after {attempts} attempt(s)"
            f" of {timeout_s:g} s each"
        )
        self.command = command
        self.name = name
        self.attempts = attempts


class CommandRejectedError(LinkError):
    """A command was acknowledged with a result other than MAV_RESULT_ACCEPTED."""

    def __init__(self, command: int, name: str, result: int, result_name: str) -> None:
        super().__init__(f"command {name} ({command}) rejected: {result_name} ({result})")
        self.command = command
        self.name = name
        self.result = result


class NoSetpointError(LinkError):
    """OFFBOARD was requested before any setpoint was given to stream."""


class ModeTimeoutError(LinkError):
    """The autopilot accepted a mode change but its HEARTBEAT did not show it in time."""
