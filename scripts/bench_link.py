#!/usr/bin/env python3
"""The companion's MAVLink link: receive cost, command round trip, setpoint stream, clock.

1. In process: the cost of one received telemetry message (parse, filter, decode, attitude
   history), with and without the .tlog.
2. Against the real SITL process over UDP, at 1x and 5x real time: COMMAND_ACK round trip,
   the setpoint stream's rate and largest gap on the AUTOPILOT's clock, the time from
   ``set_setpoint`` to the datagram leaving the socket, the autopilot-clock estimate's error
   at each message's arrival, and the event loop's lag while all of it runs.

Last line: JSON with the keys of the table.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

from pymavlink.dialects.v20 import common as mavlink  # noqa: E402
from sitl_process import PROFILE, running_sitl  # noqa: E402

from companion.link import (  # noqa: E402
    MavlinkLink,
    SentSetpoint,
    VelocitySetpoint,
    load_link_config,
    with_instance,
)
from companion.link.setpoints import quat_from_euler  # noqa: E402
from companion.vision.attitude import AttitudeHistory  # noqa: E402


def receive_cost(n: int, tlog: bool) -> float:
    """Microseconds of CPU per received message, a 5x-SITL-like mix, one message a datagram."""
    with tempfile.TemporaryDirectory() as tmp:
        cfg = load_link_config(PROFILE)
        if tlog:
            cfg = dataclasses.replace(cfg, tlog_path=str(Path(tmp) / "bench.tlog"))
        link = MavlinkLink(cfg, attitude_sinks=[AttitudeHistory()])
        ap = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        q = quat_from_euler(0.01, -0.02, -0.174)
        datagrams = []
        for k in range(n):
            t_ms = 1000 + 4 * k
            if k % 3 == 0:
                msg = ap.local_position_ned_encode(t_ms, 0, 0, -3, 0.1, 0, 0)
            elif k % 3 == 1:
                msg = ap.attitude_quaternion_encode(t_ms, *q, 0, 0, 0)
            else:
                msg = ap.attitude_encode(t_ms + 1, 0.01, -0.02, -0.174, 0, 0, 0)
            datagrams.append(msg.pack(ap))
        addr = ("127.0.0.1", 14580)
        t0 = time.process_time()
        for k, data in enumerate(datagrams):
            link._received(data, addr)
            if k % 2000 == 0:
                link.clock.estimate(time.monotonic())  # the fit is refreshed as in a run
        cpu = time.process_time() - t0
        if link._tlog is not None:
            link._tlog.close()
        assert link.state.counters.messages == n
        return cpu / n * 1e6


async def against_sitl(sitl, sim_seconds: float, commands: int) -> dict[str, float]:
    cfg = with_instance(load_link_config(PROFILE), sitl.instance)
    link = MavlinkLink(cfg)
    clock_err_ms: list[float] = []
    original = link._decoder.handle

    def predict_then_handle(msg, local_s):
        if msg.get_type() == "ATTITUDE_QUATERNION" and link.clock.rate_known:
            est = link.autopilot_time_us(local_s)
            if est is not None:
                clock_err_ms.append((est - msg.time_boot_ms * 1000) / 1000.0)
        original(msg, local_s)

    link._decoder.handle = predict_then_handle
    lags_ms: list[float] = []

    async def probe() -> None:
        while True:
            t = time.monotonic()
            await asyncio.sleep(0.001)
            lags_ms.append((time.monotonic() - t - 0.001) * 1e3)

    sent: list[SentSetpoint] = []
    link.add_setpoint_listener(sent.append)
    probe_task = asyncio.create_task(probe())
    try:
        await link.connect()
        await link.wait_healthy(10.0)
        rtt_ms = []
        for _ in range(commands):
            t = time.monotonic()
            await link.set_message_interval(mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 5.0)
            rtt_ms.append((time.monotonic() - t) * 1e3)
        clock_err_ms.clear()
        lags_ms.clear()
        latency_us = []
        link.set_setpoint(VelocitySetpoint((0.0, 0.0, 0.0)))
        start = link.autopilot_time_us()
        k = 0
        while link.autopilot_time_us() - start < sim_seconds * 1e6:
            await link.sleep_autopilot(0.1)  # a new command every NMPC period
            k += 1
            t = time.monotonic()
            link.set_setpoint(VelocitySetpoint((0.0, 0.0, 0.001 * (k % 2))))
            latency_us.append((link.last_sent.local_s - t) * 1e6)
        link.stop_streaming()
    finally:
        probe_task.cancel()
        await link.close()
    gaps = np.diff([s.autopilot_us for s in sent]) / 1000.0
    span_s = (sent[-1].autopilot_us - sent[0].autopilot_us) / 1e6
    err = np.abs(np.array(clock_err_ms))
    return {
        "command_rtt_ms_p50": statistics.median(rtt_ms),
        "command_rtt_ms_max": max(rtt_ms),
        "setpoint_rate_hz_ap": (len(sent) - 1) / span_s,
        "setpoint_gap_ms_ap_max": float(gaps.max()),
        "setpoint_send_latency_us_p50": float(np.percentile(latency_us, 50)),
        "setpoint_send_latency_us_p99": float(np.percentile(latency_us, 99)),
        "clock_abs_err_ms_ap_p50": float(np.percentile(err, 50)),
        "clock_abs_err_ms_ap_p95": float(np.percentile(err, 95)),
        "loop_lag_ms_p99": float(np.percentile(lags_ms, 99)),
        "rate_estimate": link.clock.rate,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--messages", type=int, default=30000)
    ap.add_argument("--sim-seconds", type=float, default=5.0)
    ap.add_argument("--commands", type=int, default=30)
    args = ap.parse_args()

    recv = receive_cost(args.messages, tlog=False)
    recv_tlog = receive_cost(args.messages, tlog=True)
    runs = {}
    for speed in (1.0, 5.0):
        with running_sitl("--no-camera", scenario="paper", speed=speed) as sitl:
            runs[speed] = asyncio.run(against_sitl(sitl, args.sim_seconds, args.commands))

    print("receive cost per telemetry message (CPU, in process)")
    print(f"  parse + filter + decode + attitude history   {recv:8.1f} us")
    print(f"  ... with the .tlog written                    {recv_tlog:8.1f} us")
    print()
    keys = list(runs[1.0])
    print(f"{'against the SITL over UDP':<34}{'1x':>12}{'5x':>12}")
    for key in keys:
        print(f"  {key:<32}{runs[1.0][key]:>12.3f}{runs[5.0][key]:>12.3f}")
    out = {"recv_us_per_msg": recv, "recv_us_per_msg_tlog": recv_tlog}
    for speed, tag in ((1.0, "1x"), (5.0, "5x")):
        out.update({f"{k}_{tag}": round(v, 4) for k, v in runs[speed].items()})
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
