"""SITL camera: projection conventions, rendering accuracy, the UDP frame stream, MPEG-TS.

About 650 lines: one file per module under test, covering the camera from its projection to
the frames on the wire."""

from __future__ import annotations

import dataclasses
import math
import socket
import threading
import time

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sitl.camera.camera import SimCamera
from sitl.camera.clock import FrameClock
from sitl.camera.info import camera_facts
from sitl.camera.pinhole import (
    inside_image,
    intrinsics,
    project_points,
    quaternion_from_euler,
    rotation_body_to_ned,
)
from sitl.camera.protocol import (
    HEADER,
    MAX_DATAGRAM,
    Frame,
    FrameAssembler,
    encode_frame_datagrams,
    parse_datagram,
)
from sitl.camera.render import DISC_GREY, CameraRenderer, RenderedFrame
from sitl.camera.stream import FrameStreamer, MpegTsStreamer, encode_jpeg, writer_url
from sitl.camera.texture import GROUND_MAX, GROUND_MIN, make_ground_texture
from sitl.config import CameraConfig, TargetConfig

TARGET = TargetConfig()
POINTS = np.asarray(TARGET.points_m, dtype=float)
QUIET = CameraConfig(noise_std=0.0)

# (position NED m, roll, pitch, yaw rad): nadir, the paper's start, tilts up to 0.3 rad.
POSES = [
    ((0.0, 0.0, -1.0), 0.0, 0.0, 0.0),
    ((-1.0, -0.6, -3.0), 0.0, 0.0, -0.174),
    ((-0.3, 0.35, -1.5), 0.3, 0.0, 0.7),
    ((-0.3, 0.25, -2.0), -0.2, 0.3, -2.5),
    ((-0.34, -0.22, -1.0), 0.25, -0.3, 3.0),
]


def Rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def Ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def Rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def receiver():
    """A UDP socket bound to an ephemeral port on loopback, with a 2 s read timeout."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 * 1024 * 1024)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(2.0)
    yield sock
    sock.close()


def receive_frames(sock: socket.socket, count: int) -> list:
    """Reassemble ``count`` frames from ``sock`` (raises socket.timeout if they never come)."""
    assembler = FrameAssembler()
    frames = []
    while len(frames) < count:
        frame = assembler.add(sock.recv(65536))
        if frame is not None:
            frames.append(frame)
    return frames


def nothing_pending(sock: socket.socket) -> bool:
    sock.setblocking(False)
    try:
        sock.recv(65536)
    except BlockingIOError:
        return True
    finally:
        sock.settimeout(2.0)
    return False


# ---------------------------------------------------------------- projection conventions


def test_intrinsics_follow_the_binning() -> None:
    fx, cx, cy, w, h = intrinsics(CameraConfig(binning=4))
    assert (w, h) == (648, 486)
    assert fx == pytest.approx(500.0)
    assert (cx, cy) == (323.5, 242.5)
    fx1, cx1, cy1, w1, h1 = intrinsics(CameraConfig(binning=1, principal_point_px=(1300.0, 970)))
    assert (w1, h1, fx1, cx1, cy1) == (2592, 1944, pytest.approx(2000.0), 1300.0, 970.0)


@pytest.mark.parametrize(("roll", "pitch", "yaw"), [(0.3, -0.2, 1.0), (-0.1, 0.25, -2.9)])
def test_quaternion_is_zyx_euler(roll: float, pitch: float, yaw: float) -> None:
    R = rotation_body_to_ned(quaternion_from_euler(roll, pitch, yaw))
    np.testing.assert_allclose(R, Rz(yaw) @ Ry(pitch) @ Rx(roll), atol=1e-12)


def test_nadir_projection_is_the_pinhole_formula() -> None:
    px, depth = project_points(POINTS, (0.0, 0.0, -1.0), (1.0, 0.0, 0.0, 0.0), QUIET)
    # u along camera x (= north at zero yaw) -> columns; n along y (east) -> rows.
    expected = np.column_stack([323.5 + 500.0 * POINTS[:, 0], 242.5 + 500.0 * POINTS[:, 1]])
    np.testing.assert_allclose(px, expected, atol=1e-9)
    np.testing.assert_allclose(depth, 1.0)


def features(points_px: np.ndarray, cam: CameraConfig, roll: float, pitch: float) -> np.ndarray:
    """docs/model.md section 3 moments (s1..s4) of pixel points seen with the given roll/pitch."""
    fx, cx, cy, _, _ = intrinsics(cam)
    rays = np.column_stack(
        [(points_px[:, 0] - cx) / fx, (points_px[:, 1] - cy) / fx, np.ones(len(points_px))]
    )
    v = rays @ (Ry(pitch) @ Rx(roll)).T  # rays in the virtual camera V
    uv, nv = v[:, 0] / v[:, 2], v[:, 1] / v[:, 2]  # normalized (lambda = 1)
    ug, ng = uv.mean(), nv.mean()
    mu20, mu02 = ((uv - ug) ** 2).sum(), ((nv - ng) ** 2).sum()
    mu11 = ((uv - ug) * (nv - ng)).sum()
    s3 = math.sqrt(0.41 / (mu20 + mu02))  # a* = 0.41 normalized at the desired pose
    return np.array([s3 * ug, s3 * ng, s3, 0.5 * math.atan2(2 * mu11, mu20 - mu02)])


@pytest.mark.parametrize(("roll", "pitch"), [(0.0, 0.0), (0.2, -0.15), (-0.3, 0.3)])
def test_projection_reproduces_the_papers_s0(roll: float, pitch: float) -> None:
    """docs/model.md section 3: pose (-1, -0.6, -3), yaw -0.174 gives
    s = (0.881, 0.764, 3, 0.174), whatever the tilt."""
    q = quaternion_from_euler(roll, pitch, -0.174)
    px, _ = project_points(POINTS, (-1.0, -0.6, -3.0), q, QUIET)
    np.testing.assert_allclose(
        features(px, QUIET, roll, pitch), [0.881, 0.764, 3.0, 0.174], atol=1e-3
    )


angles = st.floats(-0.6, 0.6)


@settings(max_examples=60, deadline=None)
@given(
    north=st.floats(-2, 2),
    east=st.floats(-2, 2),
    height=st.floats(0.3, 10),
    roll=angles,
    pitch=angles,
    yaw=st.floats(-math.pi, math.pi),
    binning=st.sampled_from([1, 2, 4]),
)
def test_pixel_rays_lead_back_to_the_points(north, east, height, roll, pitch, yaw, binning):
    """The ray through each projected pixel, from the camera, hits the ground at the point."""
    cam = dataclasses.replace(QUIET, binning=binning)
    position = np.array([north, east, -height])
    q = quaternion_from_euler(roll, pitch, yaw)
    px, depth = project_points(POINTS, position, q, cam)
    fx, cx, cy, _, _ = intrinsics(cam)
    R = Rz(yaw) @ Ry(pitch) @ Rx(roll)
    for k in np.flatnonzero(depth > 0):
        ray = R @ np.array([(px[k, 0] - cx) / fx, (px[k, 1] - cy) / fx, 1.0])
        hit = position + ray * depth[k]
        np.testing.assert_allclose(hit, POINTS[k], atol=1e-9)


def test_points_behind_or_outside_are_flagged() -> None:
    # Upside down: everything is behind the camera.
    px, depth = project_points(POINTS, (0, 0, -1), quaternion_from_euler(math.pi, 0, 0), QUIET)
    assert (depth < 0).all() and np.isnan(px).all()
    assert not inside_image(px, depth, QUIET).any()
    # 1.5 m north of the target at 1 m height: the image spans +-0.65 m north, so all are out.
    px, depth = project_points(POINTS, (1.5, 0.0, -1.0), (1, 0, 0, 0), QUIET)
    assert not inside_image(px, depth, QUIET).any()
    # Shifted so that only the points with x = +0.25 leave the image's +col edge.
    px, depth = project_points(POINTS, (-0.45, 0.0, -1.0), (1, 0, 0, 0), QUIET)
    np.testing.assert_array_equal(inside_image(px, depth, QUIET), POINTS[:, 0] < 0)


# ---------------------------------------------------------------- rendering


def window(points_px: np.ndarray, k: int, radius_px: float, shape: tuple[int, ...]):
    """Row and column slices of a square window around point k, or None at the image edge."""
    half = math.ceil(radius_px) + 4
    c, r = round(points_px[k, 0]), round(points_px[k, 1])
    if c - half < 0 or r - half < 0 or c + half >= shape[1] or r + half >= shape[0]:
        return None
    return slice(r - half, r + half + 1), slice(c - half, c + half + 1)


def weighted_centroid(weights: np.ndarray, rows: slice, cols: slice) -> np.ndarray:
    ys, xs = np.mgrid[rows, cols]
    return np.array([(weights * xs).sum(), (weights * ys).sum()]) / weights.sum()


def disc_radius_px(cam: CameraConfig, pose) -> np.ndarray:
    position, roll, pitch, yaw = pose
    _, depth = project_points(POINTS, position, quaternion_from_euler(roll, pitch, yaw), cam)
    return intrinsics(cam)[0] * TARGET.disc_radius_m / depth


@pytest.mark.parametrize("binning", [4, 1])
@pytest.mark.parametrize("pose", POSES)
def test_noise_free_disc_centroids_match_projection(binning: int, pose) -> None:
    """Coverage recovered against the target-free background; centroid within 0.05 px."""
    position, roll, pitch, yaw = pose
    cam = dataclasses.replace(QUIET, binning=binning)
    renderer = CameraRenderer(cam, TARGET)
    q = quaternion_from_euler(roll, pitch, yaw)
    frame = renderer.render(0.0, position, q)
    renderer.set_hidden(True)
    background = renderer.render(0.0, position, q).image.astype(float)
    coverage = (frame.image - background) / (DISC_GREY - background)
    expected, _ = project_points(POINTS, position, q, cam)
    np.testing.assert_allclose(frame.points_px, expected)
    radius = disc_radius_px(cam, pose)
    checked = 0
    for k in range(len(POINTS)):
        win = window(frame.points_px, k, radius[k], frame.image.shape)
        if win is None:
            continue
        centroid = weighted_centroid(coverage[win], *win)
        assert np.hypot(*(centroid - frame.points_px[k])) < 0.05
        # The blob's area is the disc's: the coverage function is anti-aliased, not binary.
        assert coverage[win].sum() == pytest.approx(math.pi * radius[k] ** 2, rel=0.02)
        checked += 1
    assert checked >= 3


def ring_median_centroid(image: np.ndarray, centre: np.ndarray, radius: float) -> np.ndarray:
    """Intensity above the median of a ring around the blob (what a real detector does)."""
    half = math.ceil(radius) + 4
    c, r = round(centre[0]), round(centre[1])
    rows, cols = slice(r - half, r + half + 1), slice(c - half, c + half + 1)
    ys, xs = np.mgrid[rows, cols]
    d = np.hypot(xs - centre[0], ys - centre[1])
    patch = image[rows, cols].astype(float)
    level = np.median(patch[(d > radius + 2) & (d <= radius + 4)])
    weights = np.where(d <= radius + 1.5, np.maximum(patch - level, 0.0), 0.0)
    return weighted_centroid(weights, rows, cols)


@pytest.mark.parametrize("through_jpeg", [False, True])
@pytest.mark.parametrize("binning", [4, 1])
def test_noisy_disc_centroids_match_projection_loosely(binning: int, through_jpeg: bool) -> None:
    """Noise of 2 grey levels, texture under the disc, optionally the JPEG the companion gets:
    centroids above a ring-median background within 0.1 px (measured: about 0.05)."""
    cam = dataclasses.replace(QUIET, binning=binning, noise_std=2.0)
    renderer = CameraRenderer(cam, TARGET)
    errors = []
    for pose in POSES:
        position, roll, pitch, yaw = pose
        frame = renderer.render(0.0, position, quaternion_from_euler(roll, pitch, yaw))
        if through_jpeg:
            jpeg = encode_jpeg(frame.image, cam.jpeg_quality)
            image = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_GRAYSCALE)
            frame = dataclasses.replace(frame, image=image)
        radius = disc_radius_px(cam, pose)
        for k in range(len(POINTS)):
            if window(frame.points_px, k, radius[k], frame.image.shape) is not None:
                centre = ring_median_centroid(frame.image, frame.points_px[k], radius[k])
                errors.append(np.hypot(*(centre - frame.points_px[k])))
    assert len(errors) >= 15
    assert max(errors) < 0.1


def test_blurred_disc_keeps_its_centroid() -> None:
    cam = dataclasses.replace(QUIET, blur_sigma_px=1.5, ground_texture=False)
    position, q = (-0.3, 0.35, -1.5), quaternion_from_euler(0.3, 0.0, 0.7)
    frame = CameraRenderer(cam, TARGET).render(0.0, position, q)
    sharp = CameraRenderer(dataclasses.replace(cam, blur_sigma_px=0.0), TARGET).render(
        0.0, position, q
    )

    def edge_pixels(image: np.ndarray) -> int:
        return int(((image > 100) & (image < 220)).sum())

    assert edge_pixels(frame.image) > 2 * edge_pixels(sharp.image)  # the edges are soft
    radius = disc_radius_px(cam, POSES[2])
    weights = frame.image.astype(float) - frame.image.min()
    for k in range(len(POINTS)):
        win = window(frame.points_px, k, radius[k] + 4, frame.image.shape)
        centroid = weighted_centroid(weights[win], *win)
        assert np.hypot(*(centroid - frame.points_px[k])) < 0.05


def test_noise_has_the_configured_std_and_changes_every_frame() -> None:
    pose = ((0.0, 0.0, -2.0), quaternion_from_euler(0.1, 0.1, 0.3))
    clean = CameraRenderer(QUIET, TARGET).render(0.0, *pose).image.astype(float)
    noisy = CameraRenderer(dataclasses.replace(QUIET, noise_std=3.0), TARGET)
    first = noisy.render(0.0, *pose).image - clean
    second = noisy.render(0.1, *pose).image - clean
    assert first.std() == pytest.approx(3.0, rel=0.05)
    assert abs(first.mean()) < 0.1
    assert np.mean(first != second) > 0.5  # fresh noise, not a fixed pattern
    again = CameraRenderer(dataclasses.replace(QUIET, noise_std=3.0), TARGET)
    np.testing.assert_array_equal(again.render(0.0, *pose).image - clean, first)  # seeded


def test_hidden_target_is_not_drawn_but_still_projected() -> None:
    target = dataclasses.replace(TARGET, hidden_from_s=5.0, hidden_for_s=2.0)
    renderer = CameraRenderer(QUIET, target)
    pose = ((0.0, 0.0, -1.0), (1.0, 0.0, 0.0, 0.0))
    shown = renderer.render(4.9, *pose)
    hidden = renderer.render(5.0, *pose)
    back = renderer.render(7.0, *pose)
    assert shown.visible and back.visible and not hidden.visible
    assert shown.image.max() == DISC_GREY and hidden.image.max() <= GROUND_MAX
    assert hidden.in_image.all()
    np.testing.assert_allclose(hidden.points_px, shown.points_px)
    renderer.set_hidden(True)
    assert not renderer.render(8.0, *pose).visible
    renderer.set_hidden(False)
    assert renderer.render(8.0, *pose).visible


def test_points_outside_the_image_are_flagged_and_not_drawn() -> None:
    renderer = CameraRenderer(dataclasses.replace(QUIET, ground_texture=False), TARGET)
    frame = renderer.render(0.0, (-0.45, 0.0, -1.0), (1.0, 0.0, 0.0, 0.0))
    np.testing.assert_array_equal(frame.in_image, POINTS[:, 0] < 0)
    assert not frame.visible
    bright = frame.image > 200
    count, _ = cv2.connectedComponents(bright.astype(np.uint8))
    assert count - 1 == 2  # two discs inside; the two outside leave no partial blob


def test_ground_is_fixed_to_the_world() -> None:
    """Moving north by 20 pixel footprints shifts the image by 20 columns, nothing else."""
    renderer = CameraRenderer(QUIET, dataclasses.replace(TARGET, points_m=((50.0, 50.0, 0.0),)))
    q = (1.0, 0.0, 0.0, 0.0)
    a = renderer.render(0.0, (3.0, 1.0, -1.0), q).image
    b = renderer.render(0.0, (3.0 + 20 / 500.0, 1.0, -1.0), q).image
    assert a.std() > 3  # textured
    np.testing.assert_allclose(a[:, 20:].astype(int), b[:, :-20].astype(int), atol=1)
    assert np.abs(a.astype(int) - b.astype(int)).mean() > 1


def test_texture_is_seeded_cluttered_and_darker_than_the_discs() -> None:
    tex = make_ground_texture(2).levels[0]
    assert tex is make_ground_texture(2).levels[0]
    assert tex.min() >= GROUND_MIN and tex.max() <= GROUND_MAX < DISC_GREY
    assert not np.array_equal(tex[:256, :256], make_ground_texture(3).levels[0][:256, :256])
    # Tileable: the wrap-around step is no larger than an ordinary neighbour step.
    seam = np.abs(tex[:, 0].astype(int) - tex[:, -1].astype(int)).mean()
    inner = np.abs(np.diff(tex.astype(int), axis=1)).mean()
    assert seam < 3 * inner


def test_landed_and_sky_frames_are_defined() -> None:
    renderer = CameraRenderer(QUIET, TARGET)
    landed = renderer.render(0.0, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0))
    assert landed.image.std() == 0 and not landed.visible
    # Pitched up by 80 degrees: part of the view is above the horizon.
    tilted = renderer.render(0.0, (0.0, 0.0, -1.0), quaternion_from_euler(0.0, 1.4, 0.0))
    assert tilted.image.shape == (486, 648) and (tilted.image == 180).mean() > 0.1


# ---------------------------------------------------------------- the UDP frame stream


def test_datagrams_round_trip_and_fit_in_udp() -> None:
    jpeg = bytes(range(256)) * 500  # 128000 bytes: three chunks
    datagrams = encode_frame_datagrams(7, 123_456_789, jpeg, colour=True)
    assert len(datagrams) == 3 and all(len(d) <= MAX_DATAGRAM for d in datagrams)
    chunks = [parse_datagram(d) for d in datagrams]
    assert [c.chunk_index for c in chunks] == [0, 1, 2]
    assert {
        (c.frame_number, c.capture_time_us, c.chunk_count, c.payload_size, c.colour) for c in chunks
    } == {(7, 123_456_789, 3, len(jpeg), True)}
    assert HEADER.size == 28 and datagrams[0][:4] == b"IBVF"
    assembler = FrameAssembler()
    assert assembler.add(datagrams[2]) is None and assembler.add(datagrams[0]) is None
    frame = assembler.add(datagrams[1])
    assert frame is not None and frame.payload == jpeg and frame.colour
    small = encode_frame_datagrams(8, 1, b"\xff\xd8tiny")
    assert len(small) == 1 and len(small[0]) == 28 + 6
    with pytest.raises(ValueError):
        encode_frame_datagrams(0, 0, jpeg, chunk_size=MAX_DATAGRAM)


def quiet_frame(t: float, renderer: CameraRenderer) -> RenderedFrame:
    return renderer.render(t, (-1.0, -0.6, -3.0), quaternion_from_euler(0.0, 0.0, -0.174))


def test_frames_arrive_with_numbers_timestamps_and_latency(receiver: socket.socket) -> None:
    cam = dataclasses.replace(QUIET, frame_port=receiver.getsockname()[1] - 3, latency_s=0.05)
    renderer = CameraRenderer(cam, TARGET)
    streamer = FrameStreamer(cam, port_offset=3)
    try:
        rendered = []
        for k in range(3):
            t = 12.0 + 0.1 * k
            rendered.append(quiet_frame(t, renderer))
            streamer.submit(t, rendered[-1])
        assert streamer.poll(12.049) == 0  # latency runs in sim time
        assert nothing_pending(receiver)
        assert streamer.poll(12.05) == 1
        assert streamer.poll(12.30) == 2
        frames = receive_frames(receiver, 3)
    finally:
        streamer.close()
    assert [f.frame_number for f in frames] == [0, 1, 2]
    # The timestamp is the capture time, not the send time.
    assert [f.capture_time_us for f in frames] == [12_000_000, 12_100_000, 12_200_000]
    assert streamer.frames_sent == 3 and streamer.frames_dropped == 0
    for frame, original in zip(frames, rendered, strict=True):
        image = cv2.imdecode(np.frombuffer(frame.payload, np.uint8), cv2.IMREAD_UNCHANGED)
        assert image.shape == (486, 648) and not frame.colour
        assert np.abs(image.astype(int) - original.image).mean() < 2.0


def stream_one(cam: CameraConfig, receiver: socket.socket, t: float, frame: RenderedFrame) -> Frame:
    """Send one frame captured at ``t`` through a FrameStreamer of ``cam``; the frame received."""
    streamer = FrameStreamer(cam)
    try:
        streamer.submit(t, frame)
        assert streamer.poll(t) == 1
        (received,) = receive_frames(receiver, 1)
    finally:
        streamer.close()
    return received


def test_large_frame_is_chunked_and_reassembles(receiver: socket.socket) -> None:
    cam = CameraConfig(binning=1, noise_std=2.0, frame_port=receiver.getsockname()[1])
    frame = CameraRenderer(cam, TARGET).render(0.5, (0.0, 0.0, -1.0), (1.0, 0.0, 0.0, 0.0))
    jpeg = encode_jpeg(frame.image, cam.jpeg_quality)
    assert len(jpeg) > 3 * 60_000
    received = stream_one(cam, receiver, 0.5, frame)
    assert received.payload == jpeg and received.capture_time_us == 500_000
    decoded = cv2.imdecode(np.frombuffer(received.payload, np.uint8), cv2.IMREAD_GRAYSCALE)
    assert decoded.shape == (1944, 2592)


def test_a_lost_chunk_drops_only_that_frame(receiver: socket.socket) -> None:
    cam = CameraConfig(binning=1, noise_std=2.0)
    renderer = CameraRenderer(cam, TARGET)
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    destination = receiver.getsockname()
    jpegs = []
    try:
        for number in range(3):
            image = renderer.render(0.1 * number, (0.0, 0.0, -1.0), (1, 0, 0, 0)).image
            jpegs.append(encode_jpeg(image, cam.jpeg_quality))
            datagrams = encode_frame_datagrams(number, 100_000 * number, jpegs[-1])
            assert len(datagrams) > 2
            for index, datagram in enumerate(datagrams):
                if not (number == 1 and index == 1):  # lose chunk 1 of frame 1
                    sender.sendto(datagram, destination)
        assembler = FrameAssembler()
        frames = []
        while len(frames) < 2:
            frame = assembler.add(receiver.recv(65536))
            if frame is not None:
                frames.append(frame)
    finally:
        sender.close()
    assert [f.frame_number for f in frames] == [0, 2]
    assert [f.payload for f in frames] == [jpegs[0], jpegs[2]]
    assert assembler.frames_dropped == 1


def test_seeded_drops_leave_gaps_in_frame_numbers(receiver: socket.socket) -> None:
    cam = dataclasses.replace(
        QUIET, ground_texture=False, drop_probability=0.3, frame_port=receiver.getsockname()[1]
    )
    renderer = CameraRenderer(cam, TARGET)
    streamer = FrameStreamer(cam)
    try:
        for k in range(40):
            streamer.submit(0.1 * k, quiet_frame(0.1 * k, renderer))
            streamer.poll(0.1 * k)
        frames = receive_frames(receiver, streamer.frames_sent)
    finally:
        streamer.close()
    numbers = [f.frame_number for f in frames]
    assert streamer.frames_sent + streamer.frames_dropped == 40
    assert 4 <= streamer.frames_dropped <= 20
    assert numbers == sorted(numbers) and len(set(numbers)) == len(numbers) == streamer.frames_sent
    assert [f.capture_time_us for f in frames] == [100_000 * n for n in numbers]


@pytest.mark.parametrize("colour", [False, True])
def test_raw_frames_carry_the_exact_image_row_by_row(receiver: socket.socket, colour: bool) -> None:
    cam = dataclasses.replace(
        QUIET, encoding="raw", colour=colour, frame_port=receiver.getsockname()[1]
    )
    rendered = quiet_frame(1.0, CameraRenderer(cam, TARGET))
    frame = stream_one(cam, receiver, 1.0, rendered)
    channels = 3 if colour else 1
    assert frame.raw_width == 648 and frame.colour == colour
    assert len(frame.payload) == 648 * 486 * channels  # 6 or 16 chunks
    image = np.frombuffer(frame.payload, np.uint8).reshape((486, 648, channels))
    assert all(np.array_equal(image[:, :, c], rendered.image) for c in range(channels))


def test_raw_payload_must_be_whole_rows() -> None:
    with pytest.raises(ValueError, match="whole rows"):
        encode_frame_datagrams(0, 0, bytes(649), raw_width=648)
    (datagram,) = encode_frame_datagrams(0, 0, bytes(2 * 648), raw_width=648)
    chunk = parse_datagram(datagram)
    assert chunk.raw_width == 648 and datagram[5] == 0x02  # flags: raw, grey
    assert parse_datagram(encode_frame_datagrams(0, 0, b"\xff\xd8")[0]).raw_width == 0


def test_colour_frames_are_flagged_bgr(receiver: socket.socket) -> None:
    cam = dataclasses.replace(QUIET, colour=True, frame_port=receiver.getsockname()[1])
    frame = stream_one(cam, receiver, 1.0, quiet_frame(1.0, CameraRenderer(cam, TARGET)))
    image = cv2.imdecode(np.frombuffer(frame.payload, np.uint8), cv2.IMREAD_UNCHANGED)
    assert frame.colour and image.shape == (486, 648, 3)


# ---------------------------------------------------------------- MPEG-TS and camera facts


def test_mpegts_stream_reaches_a_videocapture() -> None:
    """~30 frames through cv2.VideoWriter (FFmpeg, mp4v in MPEG-TS) into cv2.VideoCapture."""
    url = f"udp://127.0.0.1:{free_udp_port()}"
    received: list[np.ndarray] = []
    wanted = 20
    opened = threading.Event()

    def read() -> None:
        params = [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, 15000, cv2.CAP_PROP_READ_TIMEOUT_MSEC, 5000]
        cap = cv2.VideoCapture(url, cv2.CAP_FFMPEG, params)
        opened.set()
        while cap.isOpened() and len(received) < wanted:
            ok, image = cap.read()
            if not ok:
                break
            received.append(image)
        cap.release()

    renderer = CameraRenderer(dataclasses.replace(QUIET, ground_texture=False), TARGET)
    # The writer opens first: OpenCV's FFmpeg backend opens readers and writers under one
    # process-wide lock, and a reader's open waits for data, so the other order deadlocks
    # (until the open timeout) inside one process. The SITL and companion are two processes.
    writer = MpegTsStreamer(url, 30.0, (648, 486))
    assert writer.url.endswith("fmt=.ts") and "pkt_size=1316" in writer.url
    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    positions = []
    deadline = time.monotonic() + 20.0
    try:
        # Keep writing until the reader has what it needs: it joins the stream late.
        while reader.is_alive() and time.monotonic() < deadline:
            north = -0.3 + 0.005 * (writer.frames_written % 100)
            frame = renderer.render(0.0, (north, 0.0, -1.0), (1.0, 0.0, 0.0, 0.0))
            positions.append(frame.points_px)
            writer.write(frame.image)
            time.sleep(1 / 30)
    finally:
        writer.close()
    reader.join(10.0)
    assert opened.is_set() and len(received) >= wanted
    assert writer.frames_written >= wanted
    image = (
        cv2.cvtColor(received[-1], cv2.COLOR_BGR2GRAY) if received[-1].ndim == 3 else received[-1]
    )
    assert image.shape == (486, 648)
    # The last frame read shows four discs where some written frame had them.
    _, _, _, centroids = cv2.connectedComponentsWithStats((image > 170).astype(np.uint8))
    blobs = centroids[1:]
    assert len(blobs) == 4
    best = min(np.abs(np.sort(blobs, axis=0) - np.sort(p, axis=0)).max() for p in positions)
    assert best < 1.0


def test_mpegts_writer_reports_a_bad_url() -> None:
    with pytest.raises(RuntimeError, match="cannot open"):
        MpegTsStreamer("/nonexistent-dir/out.ts", 10.0, (64, 48))
    assert writer_url("udp://127.0.0.1:5700") == "udp://127.0.0.1:5700?pkt_size=1316&fmt=.ts"


def test_camera_facts_for_camera_information() -> None:
    cam = CameraConfig(binning=4, frame_rate_hz=20.0, mpegts_url="udp://127.0.0.1:5700")
    facts = camera_facts(cam, port_offset=2)
    assert facts.resolution == (648, 486)
    assert facts.focal_length_mm == pytest.approx(2.8)
    assert facts.sensor_size_mm == pytest.approx((3.6288, 2.7216))
    assert facts.frame_rate_hz == 20.0
    assert facts.uris == ["ibvf+udp://127.0.0.1:5602", "udp://127.0.0.1:5702"]
    assert [s.type for s in facts.streams] == [1, 3]
    assert facts.streams[0].hfov_deg == pytest.approx(math.degrees(2 * math.atan(324 / 500)))
    assert camera_facts(CameraConfig(), 0).uris == ["ibvf+udp://127.0.0.1:5600"]


def test_frame_clock_keeps_the_rate_without_drift() -> None:
    clock = FrameClock(30.0)
    dt = 1 / 250
    captures = [c for k in range(2500) if (c := clock.due(k * dt)) is not None]
    assert len(captures) == 300  # 10 s at 30 Hz
    np.testing.assert_allclose(np.diff(captures), 1 / 30, atol=1e-12)
    assert captures[-1] == pytest.approx(299 / 30)
    coarse = FrameClock(10.0)
    assert coarse.due(0.0) == 0.0 and coarse.due(0.05) is None
    assert coarse.due(0.35) == pytest.approx(0.3)  # 0.1 and 0.2 were never exposed
    assert coarse.next_capture_time == pytest.approx(0.4)


def test_sim_camera_renders_at_the_frame_rate_and_streams(receiver: socket.socket) -> None:
    cam = dataclasses.replace(
        QUIET, frame_rate_hz=20.0, latency_s=0.03, frame_port=receiver.getsockname()[1]
    )
    camera = SimCamera(cam, TARGET)
    rendered = []
    try:
        for k in range(251):  # 1 s of 250 Hz physics, hovering over the target
            t = k / 250
            frame = camera.step(t, (0.0, 0.0, -1.0), (1.0, 0.0, 0.0, 0.0))
            if frame is not None:
                rendered.append((t, frame))
        pending = camera.streamer.pending
        frames = receive_frames(receiver, camera.streamer.frames_sent)
    finally:
        camera.close()
    assert len(rendered) == 21 and all(f.visible for _, f in rendered)
    # Sent are the frames whose capture + 30 ms latency is before t = 1 s.
    assert camera.streamer.frames_sent == 20 and pending == 1
    assert [f.capture_time_us for f in frames] == [round(t * 1e6) for t, _ in rendered[:20]]


def test_streamer_resolves_its_destination_once_and_checks_the_port() -> None:
    streamer = FrameStreamer(dataclasses.replace(QUIET, frame_host="localhost"), port_offset=7)
    try:
        assert streamer.destination == ("127.0.0.1", 5607)
    finally:
        streamer.close()
    with pytest.raises(ValueError, match="not a port"):
        FrameStreamer(dataclasses.replace(QUIET, frame_port=65530), port_offset=10)
