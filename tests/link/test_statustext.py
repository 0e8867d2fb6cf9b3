"""STATUSTEXT longer than 50 bytes: sent in MAVLink 2 chunks (``id``, ``chunk_seq``), whole.

A receiver written here from MAVLink's rule (chunks of one ``id`` in ``chunk_seq`` order, the
text ends at the first chunk shorter than 50 bytes, bytes joined before decoding) reads what
the pymavlink link sends over real UDP; the companion's own decoder reads the same.
"""

from __future__ import annotations

import asyncio
import dataclasses
import socket
import time

import pytest
from mavclient import reassemble_statustexts as reassemble
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mavlink

from companion.daemon import transition_statustext
from companion.link import LinkConfig, MavlinkLink
from companion.link.clock import AutopilotClock
from companion.link.gcs import ascii_only, statustext_bytes, statustext_messages
from companion.link.modes import Px4Modes
from companion.link.state import TelemetryDecoder, VehicleState
from companion.supervisor.machine import State

CUT_TEXT = "IBVS: disengaged by the GCS: holding and handing back"  # was cut at 50


def test_the_daemon_sends_the_whole_reason():
    severity, text = transition_statustext(State.STOPPING, CUT_TEXT[len("IBVS: ") :])
    assert text == CUT_TEXT and len(text.encode()) > 50
    assert severity == mavlink.MAV_SEVERITY_INFO
    assert transition_statustext(State.LINK_LOST, "x")[0] == mavlink.MAV_SEVERITY_WARNING


def test_chunks_survive_a_utf8_character_cut_in_two():
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    text = "IBVS: yaw err: " + "é" * 30 + " over 0.5° after 12 s"  # 2-byte characters
    msgs = statustext_messages(mav, mavlink.MAV_SEVERITY_WARNING, text)
    raw = [bytes(m._text_raw).split(b"\x00", 1)[0] for m in msgs]
    assert all(len(r) == 50 for r in raw[:-1]) and len(raw[-1]) < 50
    assert any(r[-1:] == b"\xc3" for r in raw[:-1])  # a character straddles two chunks
    parsed = [mavlink.MAVLink(None).parse_buffer(m.pack(mav))[0] for m in msgs]
    assert reassemble(parsed) == [text]
    state = VehicleState()
    dec = TelemetryDecoder(state, AutopilotClock(), Px4Modes())
    ap = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    for m in statustext_messages(ap, mavlink.MAV_SEVERITY_WARNING, text):
        dec.handle(mavlink.MAVLink(None).parse_buffer(m.pack(ap))[0], 1.0)
    assert [t.text for t in state.statustexts] == [text]
    assert statustext_bytes(parsed[0]) == raw[0]
    assert ascii_only("0.5° é") == "0.5? ?"


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_the_pymavlink_link_sends_long_texts_a_listener_reassembles():
    port = _free_udp_port()
    listener = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", dialect="common")
    cfg = dataclasses.replace(LinkConfig(), url=f"udpout://127.0.0.1:{port}", timesync_rate_hz=0)
    texts = [CUT_TEXT, "IBVS: short", "IBVS: " + "x" * 94, "IBVS: 0.5° " * 9]

    async def send() -> None:
        link = MavlinkLink(cfg)
        await link.open()
        try:
            for text in texts:
                link.send_statustext(mavlink.MAV_SEVERITY_NOTICE, text)
            await asyncio.sleep(0.1)
        finally:
            await link.close()

    asyncio.run(asyncio.wait_for(send(), 10.0))
    got = []
    deadline = time.monotonic() + 3.0
    while time.monotonic() < deadline:
        msg = listener.recv_match(type="STATUSTEXT", blocking=True, timeout=0.2)
        if msg is None:
            if len(reassemble(got)) >= len(texts):
                break
            continue
        assert (msg.get_srcSystem(), msg.get_srcComponent()) == (1, 191)
        assert msg.severity == mavlink.MAV_SEVERITY_NOTICE
        got.append(msg)
    listener.close()
    assert reassemble(got) == texts
    assert len({m.id for m in got if m.id}) == 3  # one id per chunked text


@pytest.mark.parametrize("n", [49, 50, 51, 100, 101])
def test_chunk_boundaries(n: int):
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=191)
    text = "a" * n
    msgs = statustext_messages(mav, 6, text)
    assert len(msgs) == (1 if n <= 50 else n // 50 + 1)  # 50 bytes fit one, unchunked
    parsed = [mavlink.MAVLink(None).parse_buffer(m.pack(mav))[0] for m in msgs]
    assert reassemble(parsed) == [text]
    assert [m.chunk_seq for m in msgs] == list(range(len(msgs)))
