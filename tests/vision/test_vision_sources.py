"""Frame sources: the SITL's UDP protocol and cv2.VideoCapture, newest frame wins."""

from __future__ import annotations

import asyncio
import socket
import struct
import threading
import time

import cv2
import numpy as np
import pytest

from companion.vision.frame import (
    FrameDecodeError,
    FrameSourceError,
    FrameTimeoutError,
    WireFrame,
)
from companion.vision.frame_protocol import (
    CHUNK_BYTES,
    HEADER,
    FrameReassembler,
    pack_frame,
    parse_datagram,
)
from companion.vision.sitl_source import SitlUdpFrameSource
from companion.vision.video_source import VideoCaptureSource

SENSOR = (2592, 1944)


def jpeg(image: np.ndarray, quality: int = 90) -> bytes:
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return buf.tobytes()


def numbered_image(k: int, size=(648, 486), noisy=False) -> np.ndarray:
    rng = np.random.default_rng(k)
    image = (
        rng.integers(0, 255, (size[1], size[0]), np.uint8)
        if noisy
        else np.zeros((size[1], size[0]), np.uint8)
    )
    cv2.putText(image, str(k), (40, 200), cv2.FONT_HERSHEY_SIMPLEX, 5, 255, 12)
    return image


# ---------------------------------------------------------------- protocol, no sockets


def test_header_layout_matches_the_document():
    # Written with the format string of docs/frame-protocol.md, independently of pack_frame.
    data = struct.pack("<4sBBHHHIQI", b"IBVF", 1, 0, 0, 1, 0, 42, 123_456_789, 3) + b"abc"
    header, payload = parse_datagram(data)
    assert HEADER.size == 28
    assert (header.frame_number, header.capture_time_us, payload) == (42, 123_456_789, b"abc")


def test_chunked_frame_reassembles_in_any_order():
    payload = bytes(range(256)) * 600  # 153600 bytes: 3 chunks
    chunks = pack_frame(payload, 5, 77, colour=True)
    assert len(chunks) == 3 and all(len(c) <= CHUNK_BYTES + 28 for c in chunks)
    r = FrameReassembler()
    assert r.feed(chunks[2]) is None and r.feed(chunks[0]) is None
    frame = r.feed(chunks[1])
    assert frame is not None and frame.payload == payload
    assert (frame.frame_number, frame.capture_time_us, frame.colour) == (5, 77, True)
    assert r.feed(chunks[1]) is None  # a duplicate never completes a frame twice


def test_incomplete_frame_is_dropped_when_a_newer_one_arrives():
    r = FrameReassembler()
    old = pack_frame(b"x" * 70_000, 1, 10)
    new = pack_frame(b"y" * 100, 2, 20)
    assert r.feed(old[0]) is None
    frame = r.feed(new[0])
    assert frame is not None and frame.frame_number == 2
    assert r.feed(old[1]) is None  # the rest of the stale frame never shows
    assert r.dropped == 1


def test_bad_datagrams_are_counted_not_raised():
    r = FrameReassembler()
    good = pack_frame(b"z" * 10, 1, 0)[0]
    for bad in (b"short", b"XXXX" + good[4:], good[:4] + b"\x02" + good[5:], good[:28]):
        assert r.feed(bad) is None
    assert r.bad == 4
    assert r.feed(good[:-1]) is None  # a frame whose bytes do not add up is dropped
    assert r.feed(pack_frame(b"z" * 10, 2, 0)[0]) is not None


def test_any_equal_chunk_size_reassembles():
    payload = bytes(range(200)) * 5
    size, chunk = len(payload), 300
    datagrams = [
        struct.pack("<4sBBHHHIQI", b"IBVF", 1, 0, k, 4, 0, 9, 5, size)
        + payload[k * chunk : (k + 1) * chunk]
        for k in range(4)
    ]
    r = FrameReassembler()
    frames = [r.feed(d) for d in reversed(datagrams)]
    assert frames[-1] is not None and frames[-1].payload == payload


def test_sender_restart_is_followed():
    r = FrameReassembler()
    assert r.feed(pack_frame(b"a", 5000, 0)[0]) is not None
    assert r.feed(pack_frame(b"b", 3, 0)[0]) is not None


# ---------------------------------------------------------------- UDP source


def _send(port: int, datagrams: list[bytes]) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        for d in datagrams:
            s.sendto(d, ("127.0.0.1", port))


def test_udp_source_delivers_frames_with_their_capture_time():
    async def run():
        async with SitlUdpFrameSource("127.0.0.1", 0, SENSOR, timeout_s=2.0) as src:
            big = numbered_image(3, noisy=True)
            data = jpeg(big)
            assert len(data) > CHUNK_BYTES  # exercises chunking
            _send(src.port, pack_frame(data, 3, 1_234_567))
            frame = await src.__anext__()
            assert (frame.number, frame.capture_time_us, frame.binning) == (3, 1_234_567, 4)
            assert frame.image.shape == (486, 648)
            assert np.mean(np.abs(frame.image.astype(int) - big)) < 20
            full = numbered_image(4, size=SENSOR)
            _send(src.port, pack_frame(jpeg(full, 70), 4, 1_334_567))
            frame = await src.__anext__()
            assert frame.binning == 1 and frame.number == 4

    asyncio.run(run())


def test_udp_source_drops_stale_frames():
    async def run():
        async with SitlUdpFrameSource("127.0.0.1", 0, SENSOR, timeout_s=2.0) as src:
            for k in range(1, 6):
                _send(src.port, pack_frame(jpeg(numbered_image(k)), k, 100_000 * k))
            await asyncio.sleep(0.2)  # all five arrive before the consumer looks
            frame = await src.__anext__()
            assert frame.number == 5 and frame.capture_time_us == 500_000
            assert src.stale == 4
            with pytest.raises(FrameTimeoutError):
                src.timeout_s = 0.1
                await src.__anext__()
            # still usable after a timeout
            _send(src.port, pack_frame(jpeg(numbered_image(6)), 6, 600_000))
            src.timeout_s = 2.0
            frames = []
            async for f in src:
                frames.append(f.number)
                break
            assert frames == [6]

    asyncio.run(run())


def test_udp_source_rejects_frames_of_the_wrong_size():
    async def run():
        async with SitlUdpFrameSource("127.0.0.1", 0, SENSOR, timeout_s=2.0) as src:
            _send(src.port, pack_frame(jpeg(np.zeros((480, 640), np.uint8)), 1, 0))
            with pytest.raises(FrameSourceError, match="640x480"):
                await src.__anext__()

    asyncio.run(run())


def test_udp_source_can_leave_decoding_to_the_consumer():
    async def run():
        async with SitlUdpFrameSource("127.0.0.1", 0, SENSOR, 2.0, decode=False) as src:
            image = numbered_image(7)
            _send(src.port, pack_frame(jpeg(image), 7, 700_000))
            encoded = await src.__anext__()
            assert isinstance(encoded, WireFrame)
            assert (encoded.number, encoded.capture_time_us) == (7, 700_000)
            frame = encoded.decoded()
            assert (frame.number, frame.capture_time_us, frame.binning) == (7, 700_000, 4)
            assert np.mean(np.abs(frame.image.astype(int) - image)) < 20
            assert frame.decoded() is frame  # a decoded frame decodes to itself
            # Bytes that are no JPEG are the consumer's to count; the source stays usable.
            _send(src.port, pack_frame(b"not a jpeg at all", 8, 800_000))
            with pytest.raises(FrameDecodeError, match="frame 8"):
                (await src.__anext__()).decoded()
            _send(src.port, pack_frame(jpeg(np.zeros((480, 640), np.uint8)), 9, 900_000))
            with pytest.raises(FrameSourceError, match="640x480"):
                (await src.__anext__()).decoded()
            assert src.undecodable == 0

    asyncio.run(run())


def test_raw_frames_are_the_received_rows():
    image = numbered_image(3, noisy=True)
    bgr = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    r = FrameReassembler()
    chunks = pack_frame(image.tobytes(), 3, 300, raw_width=648)
    assert len(chunks) == 6
    encoded = [r.feed(c) for c in chunks][-1]
    assert encoded is not None and encoded.raw_width == 648 and not encoded.colour
    wire = WireFrame(encoded.payload, 3, 300, SENSOR, raw_width=encoded.raw_width)
    frame = wire.decoded()
    assert frame.binning == 4 and np.array_equal(frame.image, image)  # exact: no codec
    # A colour stream decodes to what the consumer asked for, either way.
    as_grey = WireFrame(bgr.tobytes(), 4, 400, SENSOR, raw_width=648, raw_colour=True)
    assert np.array_equal(as_grey.decoded().image, image)
    as_bgr = WireFrame(image.tobytes(), 5, 500, SENSOR, color=True, raw_width=648)
    assert np.array_equal(as_bgr.decoded().image, bgr)
    with pytest.raises(FrameDecodeError, match="not whole rows of 648 px"):
        WireFrame(image.tobytes()[:-1], 6, 600, SENSOR, raw_width=648).decoded()
    with pytest.raises(FrameSourceError, match="640x480"):
        WireFrame(bytes(640 * 480), 7, 700, SENSOR, raw_width=640).decoded()


def test_raw_flag_without_a_width_is_a_bad_datagram():
    data = struct.pack("<4sBBHHHIQI", b"IBVF", 1, 0x02, 0, 1, 0, 1, 0, 3) + b"abc"
    r = FrameReassembler()
    assert r.feed(data) is None and r.bad == 1


def test_udp_source_delivers_raw_frames():
    async def run():
        async with SitlUdpFrameSource("127.0.0.1", 0, SENSOR, timeout_s=2.0) as src:
            image = numbered_image(9, noisy=True)
            _send(src.port, pack_frame(image.tobytes(), 9, 900_000, raw_width=648))
            frame = await src.__anext__()
            assert (frame.number, frame.capture_time_us, frame.binning) == (9, 900_000, 4)
            assert np.array_equal(frame.image, image)

    asyncio.run(run())


def test_udp_source_that_cannot_bind_names_the_address():
    async def run():
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
            taken.bind(("127.0.0.1", 0))
            port = taken.getsockname()[1]
            src = SitlUdpFrameSource("127.0.0.1", port, SENSOR)
            with pytest.raises(FrameSourceError, match=f"udp://127.0.0.1:{port}"):
                await src.open()

    asyncio.run(run())


def test_close_ends_a_waiting_iteration():
    async def run():
        src = SitlUdpFrameSource("127.0.0.1", 0, SENSOR, timeout_s=5.0)
        await src.open()

        async def consume():
            return [f async for f in src]

        task = asyncio.create_task(consume())
        await asyncio.sleep(0.05)
        await src.close()
        assert await asyncio.wait_for(task, 1.0) == []

    asyncio.run(run())


# ---------------------------------------------------------------- VideoCapture source


def _write_video(path, count, size=(648, 486), fps=25.0):
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, size)
    assert writer.isOpened()
    for k in range(count):
        writer.write(cv2.cvtColor(numbered_image(k, size), cv2.COLOR_GRAY2BGR))
    writer.release()


def test_video_file_replay(tmp_path):
    path = tmp_path / "flight.avi"
    _write_video(path, 12)
    clock = iter(range(1_000_000, 10_000_000, 1000))

    async def run():
        src = VideoCaptureSource(
            str(path), lambda: next(clock), SENSOR, timeout_s=2.0, capture_latency_s=0.0005
        )
        async with src:
            frames = [f async for f in src]
        return frames, src

    frames, src = asyncio.run(run())
    numbers = [f.number for f in frames]
    assert numbers and numbers == sorted(numbers) and numbers[-1] == 12
    assert all(f.binning == 4 and f.image.ndim == 2 for f in frames)
    stamps = [f.capture_time_us for f in frames]
    assert stamps == sorted(stamps) and stamps[0] % 1000 == 500  # clock minus latency
    assert src.grabbed == 12 and len(frames) + src.stale == 12


@pytest.mark.parametrize("timestamps", ["stream", "arrival"])
def test_video_frames_are_stamped_from_their_pts(tmp_path, timestamps):
    # Frame k of a 25 fps file, "exposed" at t0 + 40k ms, reaches read() 30..90 ms later, in
    # order; the first and every 7th take the fastest path (the 30 ms floor) unless held up.
    # From the file's PTS the stamps keep the exposure times; on arrival they carry the jitter.
    path = tmp_path / "flight.avi"
    count, floor_us = 40, 30_000
    _write_video(path, count)
    rng = np.random.default_rng(3)
    exposed = 7_000_000 + 40_000 * np.arange(count)
    late = np.where(np.arange(count) % 7 == 0, 0, rng.integers(1_000, 60_000, count))
    arrival = np.maximum.accumulate(exposed + floor_us + late)  # in order, as streams deliver
    late = arrival - exposed - floor_us
    arrivals = iter([*arrival.tolist(), 10**9, 10**9])

    async def run():
        src = VideoCaptureSource(
            str(path), lambda: next(arrivals), SENSOR, timeout_s=2.0,
            capture_latency_s=floor_us / 1e6, realtime=False, timestamps=timestamps,
        )  # fmt: skip
        async with src:
            return [f async for f in src], src

    frames, src = asyncio.run(run())
    assert len(frames) >= 2 and src.grabbed == count
    err = np.array([f.capture_time_us - exposed[f.number - 1] for f in frames])
    if timestamps == "stream":
        assert src.stream_clock is not None and not src.stream_clock.gave_up
        assert np.all(err == 0)
    else:
        assert src.stream_clock is None and np.ptp(err) > 10_000
        assert np.array_equal(err, late[[f.number - 1 for f in frames]])


def test_video_file_in_real_time_paces_frames(tmp_path):
    path = tmp_path / "flight.avi"
    _write_video(path, 6, fps=20.0)

    async def run():
        loop = asyncio.get_running_loop()
        src = VideoCaptureSource(str(path), lambda: 0, SENSOR, realtime=True)
        async with src:
            t0 = loop.time()
            frames = [f async for f in src]
            return frames, loop.time() - t0

    frames, elapsed = asyncio.run(run())
    assert len(frames) >= 5  # paced: the consumer keeps up, few or no frames dropped
    assert elapsed > 0.2


@pytest.mark.parametrize(
    ("uri", "why"),
    [
        ("/nonexistent/flight.mp4", "no such file"),
        ("/dev/video97", "no such device"),
        ("97", "no such device"),
    ],
)
def test_source_that_cannot_open_says_which_and_why(uri, why):
    async def run():
        await VideoCaptureSource(uri, lambda: 0, SENSOR, open_timeout_s=2.0).open()

    with pytest.raises(FrameSourceError) as err:
        asyncio.run(run())
    assert uri in str(err.value) and why in str(err.value)


def test_undecodable_file_says_so(tmp_path):
    path = tmp_path / "junk.mp4"
    path.write_bytes(b"not a video" * 100)

    async def run():
        await VideoCaptureSource(str(path), lambda: 0, SENSOR, open_timeout_s=2.0).open()

    with pytest.raises(FrameSourceError, match="cannot decode"):
        asyncio.run(run())


def test_profile_builds_the_named_source():
    from dataclasses import replace

    from companion.vision.config import CameraModel, SourceConfig, VisionConfig
    from companion.vision.sources import make_frame_source

    camera = CameraModel(focal_length_m=2.8e-3, sensor_px=SENSOR, pixel_size_m=1.4e-6, binning=4)
    sitl = make_frame_source(VisionConfig(), camera, lambda: 0)
    assert isinstance(sitl, SitlUdpFrameSource) and sitl.name == "udp://127.0.0.1:5600"
    video = make_frame_source(
        replace(VisionConfig(), source=SourceConfig(kind="video", uri="rtsp://cam/live")),
        camera,
        lambda: 0,
    )
    assert isinstance(video, VideoCaptureSource) and video.kind == "stream"


def test_profile_names_the_timestamps_key_it_refuses():
    from companion.schema import ProfileError, build
    from companion.vision.config import SourceConfig

    src = build(SourceConfig, {"kind": "video", "uri": "0"}, "vision.source")
    assert src.timestamps == "stream"
    with pytest.raises(ProfileError) as err:
        build(SourceConfig, {"kind": "video", "uri": "0", "timestamps": "pts"}, "vision.source")
    assert err.value.key == "vision.source.timestamps" and "'arrival'" in err.value.reason


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_udp_mpegts_stream(tmp_path):
    # The SITL's optional MPEG-TS output (and many cameras) as cv2.VideoCapture sees it.
    url = f"udp://127.0.0.1:{_free_udp_port()}"
    stop = threading.Event()

    def write() -> None:
        fourcc = cv2.VideoWriter_fourcc(*"mp4v")
        out = cv2.VideoWriter(
            url + "?pkt_size=1316&fmt=.ts", cv2.CAP_FFMPEG, fourcc, 20.0, (648, 486)
        )
        k = 0
        while not stop.is_set() and k < 200:
            out.write(cv2.cvtColor(numbered_image(k), cv2.COLOR_GRAY2BGR))
            k += 1
            time.sleep(0.05)
        out.release()

    writer = threading.Thread(target=write)
    writer.start()

    async def run():
        src = VideoCaptureSource(
            url, lambda: time.monotonic_ns() // 1000, SENSOR, timeout_s=3.0, open_timeout_s=5.0
        )
        frames = []
        async with src:
            async for f in src:
                frames.append(f)
                if len(frames) == 5:
                    break
        return frames

    try:
        frames = asyncio.run(run())
    finally:
        stop.set()
        writer.join()
    assert [f.number for f in frames] == sorted(f.number for f in frames)
    assert all(f.binning == 4 and f.image.shape == (486, 648) for f in frames)


def test_unreachable_stream_says_so():
    async def run():
        src = VideoCaptureSource("rtsp://127.0.0.1:1/live", lambda: 0, SENSOR, open_timeout_s=2.0)
        await src.open()

    with pytest.raises(FrameSourceError, match=r"rtsp://127.0.0.1:1/live.*could not open"):
        asyncio.run(run())
