"""COMMAND_LONG and PARAM exchanges of the pymavlink link: sending, retrying, matching answers.

:class:`CommandExchange` is one part of :class:`~companion.link.mavlink_link.MavlinkLink`: it
sends COMMAND_LONG and PARAM_REQUEST_READ/PARAM_SET and resolves the futures waiting on their
COMMAND_ACK and PARAM_VALUE (which ``MavlinkLink``'s receive path hands it), and it answers the
COMMAND_LONGs addressed to the companion itself.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Callable
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

from companion.link.base import TelemetryWaits
from companion.link.common import command_name, message_interval_us, result_name
from companion.link.errors import CommandRejectedError, CommandTimeoutError
from companion.link.interface import CommandHandler

log = logging.getLogger("companion.link")

ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
IN_PROGRESS = mavlink.MAV_RESULT_IN_PROGRESS
MAX_IN_PROGRESS_WAITS = 10  # IN_PROGRESS ACKs extend a command's wait at most this many times


class CommandExchange(TelemetryWaits):
    """Commands, their ACKs and parameters over ``_tx``/``_send`` (set by ``MavlinkLink``)."""

    _tx: Any
    _send: Callable[[Any], None]
    _command_handler: CommandHandler | None
    _acks: dict[int, list[asyncio.Future[int]]]
    _command_locks: dict[int, asyncio.Lock]
    _param_waits: dict[str, list[asyncio.Future[float]]]

    def set_command_handler(self, handler: CommandHandler) -> bool:
        self._command_handler = handler
        return True

    def _command_for_us(self, msg: Any) -> bool:
        """COMMAND_LONG addressed to this companion (from any system: a GCS's come forwarded by
        the autopilot): answered with the handler's result, or UNSUPPORTED without one."""
        if msg.get_type() != "COMMAND_LONG":
            return False
        if (msg.target_system, msg.target_component) != (
            self.cfg.source_system,
            self.cfg.own_component,
        ):
            return False
        params = (
            msg.param1,
            msg.param2,
            msg.param3,
            msg.param4,
            msg.param5,
            msg.param6,
            msg.param7,
        )
        handler = self._command_handler
        try:
            result = (
                handler(int(msg.command), params) if handler else mavlink.MAV_RESULT_UNSUPPORTED
            )
        except Exception:  # a handler bug must not take the link down
            log.exception("command %d handler failed", msg.command)
            result = mavlink.MAV_RESULT_FAILED
        self._send(
            self._tx.command_ack_encode(
                msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
            )
        )
        return True

    def _on_ack(self, msg: Any) -> None:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        if ts not in (0, self.cfg.source_system) or tc not in (0, self.cfg.own_component):
            return  # an ACK for another client's command
        for fut in self._acks.pop(int(msg.command), []):
            if not fut.done():
                fut.set_result(int(msg.result))

    def _on_param_value(self, msg: Any) -> None:
        name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
        for fut in self._param_waits.pop(name.split("\x00", 1)[0], []):
            if not fut.done():
                fut.set_result(float(msg.param_value))

    async def command(
        self,
        command: int,
        *params: float,
        timeout: float | None = None,  # noqa: ASYNC109 (per attempt, not for the whole call)
        retries: int | None = None,
    ) -> int:
        """COMMAND_LONG to the autopilot; the MAV_RESULT of its COMMAND_ACK.

        Each attempt waits ``timeout`` local s (config default) for the ACK matching the
        command id; a retry re-sends with ``confirmation`` incremented. IN_PROGRESS ACKs
        extend the wait. Raises :class:`CommandTimeoutError` naming the command.
        """
        if len(params) > 7:
            raise ValueError(f"COMMAND_LONG has 7 parameters, got {len(params)}")
        timeout = self.cfg.command_timeout_s if timeout is None else timeout
        retries = self.cfg.command_retries if retries is None else retries
        p = [float(v) for v in params] + [0.0] * (7 - len(params))
        loop = asyncio.get_running_loop()
        async with self._command_locks[command]:  # ACKs carry no sequence: one at a time per id
            attempts = 0
            for confirmation in range(retries + 1):
                attempts += 1
                self._send(
                    self._tx.command_long_encode(
                        self.cfg.target_system,
                        self.cfg.target_component,
                        command,
                        confirmation & 0xFF,
                        *p,
                    )
                )
                for _ in range(MAX_IN_PROGRESS_WAITS):
                    fut: asyncio.Future[int] = loop.create_future()
                    self._acks[command].append(fut)
                    try:
                        async with asyncio.timeout(timeout):
                            result = await fut
                    except TimeoutError:
                        break
                    finally:
                        with contextlib.suppress(ValueError):
                            self._acks[command].remove(fut)
                    if result != IN_PROGRESS:
                        return result
        raise CommandTimeoutError(command, command_name(command), attempts, timeout)

    async def _command_ok(self, command: int, *params: float) -> None:
        result = await self.command(command, *params)
        if result != ACCEPTED:
            raise CommandRejectedError(command, command_name(command), result, result_name(result))

    async def get_param(self, name: str) -> float:
        """PARAM_REQUEST_READ; the value of the PARAM_VALUE answer (TimeoutError if none)."""
        return await self._param_exchange(
            name,
            lambda: self._tx.param_request_read_encode(
                self.cfg.target_system, self.cfg.target_component, name.encode(), -1
            ),
        )

    async def set_param(self, name: str, value: float, int32: bool = False) -> float:
        """PARAM_SET (ArduPilot's float encoding); the value the autopilot answers it holds."""
        kind = mavlink.MAV_PARAM_TYPE_INT32 if int32 else mavlink.MAV_PARAM_TYPE_REAL32
        return await self._param_exchange(
            name,
            lambda: self._tx.param_set_encode(
                self.cfg.target_system, self.cfg.target_component, name.encode(), value, kind
            ),
        )

    async def _param_exchange(self, name: str, encode: Callable[[], Any]) -> float:
        loop = asyncio.get_running_loop()
        for _ in range(self.cfg.command_retries + 1):
            fut: asyncio.Future[float] = loop.create_future()
            self._param_waits[name].append(fut)
            self._send(encode())
            try:
                async with asyncio.timeout(self.cfg.command_timeout_s):
                    return await fut
            except TimeoutError:
                continue
            finally:
                with contextlib.suppress(ValueError):
                    self._param_waits[name].remove(fut)
        raise TimeoutError(f"no PARAM_VALUE for {name}")

    async def request_message(self, msg_id: int) -> int:
        """MAV_CMD_REQUEST_MESSAGE: the autopilot sends ``msg_id`` once; returns MAV_RESULT."""
        return await self.command(mavlink.MAV_CMD_REQUEST_MESSAGE, float(msg_id))

    async def set_message_interval(self, msg_id: int, rate_hz: float) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL at ``rate_hz`` (autopilot clock; 0 stops the stream)."""
        interval_us = message_interval_us(rate_hz)
        return await self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, float(msg_id), interval_us)
