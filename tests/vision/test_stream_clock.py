"""Capture times from stream PTS: the min filter of arrival - PTS, drift, restarts, no PTS."""

from __future__ import annotations

import numpy as np
import pytest

from companion.vision.stream_clock import JUMP_US, PROBE_FRAMES, WINDOW_US, StreamClock

FLOOR_US = 80_000  # the stream's minimum latency, exposure to read()
RATE_HZ = 30.0
SETTLE = int(3 * RATE_HZ)  # frames until a window holds one within 1 ms of the floor


def latencies(rng: np.random.Generator, n: int) -> np.ndarray:
    """Latency (us): 1 frame in 10 within 1 ms of the floor, most 10..80 ms above, some 300 ms."""
    u = rng.random(n)
    near = rng.uniform(0, 1_000, n)
    usual = rng.uniform(10_000, 80_000, n)
    stalled = rng.uniform(200_000, 300_000, n)
    return FLOOR_US + np.where(u < 0.1, near, np.where(u < 0.97, usual, stalled))


def flight(seconds: float, seed: int = 1, drift_ppm: float = 0.0, offset_s: float = 1234.5):
    """True capture (autopilot us), PTS (camera us) and arrival (autopilot us) per frame."""
    rng = np.random.default_rng(seed)
    n = int(seconds * RATE_HZ)
    capture = 5_000_000 + np.arange(n) * 1e6 / RATE_HZ
    pts = (capture - capture[0]) * (1 + drift_ppm * 1e-6) + offset_s * 1e6
    # A stream delivers in order: a late frame holds back those behind it.
    arrival = np.maximum.accumulate(capture + latencies(rng, n))
    return capture.round().astype(int), pts.round().astype(int), arrival.round().astype(int)


def stamp_all(clock: StreamClock, pts, arrival):
    stamps = [clock.stamp(int(p), int(a)) for p, a in zip(pts, arrival, strict=True)]
    return np.array([s.capture_us for s in stamps]), [s.note for s in stamps if s.note]


def test_errors_follow_the_latency_floor_not_the_jitter():
    capture, pts, arrival = flight(60.0)
    est, notes = stamp_all(StreamClock(FLOOR_US), pts, arrival)
    err = (est - capture)[SETTLE:]  # by then the window holds a near-floor frame
    assert notes == []
    assert err.min() >= 0  # the fastest frame is never faster than the floor
    assert err.max() <= 1_000  # within the near-floor band of 1 ms
    # Stamping on arrival minus the best fixed latency carries the jitter: tens of ms.
    arr = arrival - capture
    arrival_err = arr - np.median(arr)
    assert np.ptp(arrival_err) > 100_000 and np.percentile(np.abs(arrival_err), 90) > 20_000
    # Before the window has seen a fast frame, the estimate is no worse than arrival stamping.
    early = est[:SETTLE] - capture[:SETTLE]
    assert np.all(early <= arr[:SETTLE] - FLOOR_US)


@pytest.mark.parametrize("floor_error_us", [-20_000, 15_000])
def test_a_wrong_floor_shifts_every_stamp_by_its_error(floor_error_us):
    capture, pts, arrival = flight(40.0, seed=2)
    est, _ = stamp_all(StreamClock(FLOOR_US + floor_error_us), pts, arrival)
    err = (est - capture)[SETTLE:] + floor_error_us
    assert err.min() >= 0 and err.max() <= 1_000


@pytest.mark.parametrize("drift_ppm", [-200.0, 200.0])
def test_a_drifting_camera_clock_is_followed(drift_ppm):
    # 200 ppm over 5 min moves the offset by 60 ms; the window holds the error to r W = 4 ms
    # (late when the camera clock runs fast, early when slow).
    capture, pts, arrival = flight(300.0, seed=3, drift_ppm=drift_ppm)
    est, notes = stamp_all(StreamClock(FLOOR_US), pts, arrival)
    err = (est - capture)[SETTLE:]
    assert notes == []
    bound = abs(drift_ppm) * 1e-6 * WINDOW_US + 1_000
    assert np.abs(err).max() <= bound
    # A fixed offset learnt at the start would be 60 ms off by the end: the window moved.
    assert abs(drift_ppm) * 1e-6 * (capture[-1] - capture[0]) > 10 * bound


def test_a_stream_restart_resets_the_offset_once_and_is_reported():
    capture, pts, arrival = flight(60.0, seed=4)
    half = len(pts) // 2
    pts[half:] = pts[half:] - pts[half] + 100_000  # the camera restarted its clock
    clock = StreamClock(FLOOR_US)
    est, notes = stamp_all(clock, pts, arrival)
    assert clock.resets == 1 and len(notes) == 1 and "PTS went back" in notes[0]
    err = est - capture
    # Right after the restart the window is new: no better, and no worse, than on arrival.
    assert np.all(err[half:] <= arrival[half:] - capture[half:] - FLOOR_US)
    assert err[half:].min() >= 0
    settled = err[half + SETTLE :]
    assert settled.max() <= 1_000


def test_a_pts_jump_resets_but_a_gap_in_the_stream_does_not():
    capture, pts, arrival = flight(30.0, seed=5)
    k = len(pts) // 3
    pts[k:] += 10_000_000  # the camera clock jumps 10 s ahead
    gap = JUMP_US + 500_000  # later 2.5 s of frames are lost: both clocks move on together
    capture[2 * k :] += gap
    pts[2 * k :] += gap
    arrival[2 * k :] += gap
    clock = StreamClock(FLOOR_US)
    est, notes = stamp_all(clock, pts, arrival)
    assert clock.resets == 1 and "PTS advanced 10.0" in notes[0]
    assert np.abs(est - capture)[2 * k :].max() <= 1_000  # the gap kept the learnt offset


def test_a_backlog_later_than_the_jump_limit_resets_then_settles():
    capture, pts, arrival = flight(30.0, seed=6)
    k, backlog = len(pts) // 2, int(2.5 * RATE_HZ)
    arrival[k : k + backlog] = arrival[k + backlog]  # a stalled link delivers 2.5 s at once
    clock = StreamClock(FLOOR_US)
    est, notes = stamp_all(clock, pts, arrival)
    assert clock.resets == 1 and "PTS advanced 0.0" in notes[0]
    err = est - capture
    assert np.all(err[k:] <= arrival[k:] - capture[k:] - FLOOR_US)  # no worse than on arrival
    assert err[k + backlog + SETTLE :].max() <= 1_000


def test_the_autopilot_clock_going_back_resets():
    capture, pts, arrival = flight(10.0, seed=7)
    k = len(pts) // 2
    reboot = arrival[k] - 1_000_000  # the autopilot rebooted: its clock restarts near 0
    arrival[k:] -= reboot
    capture[k:] -= reboot
    clock = StreamClock(FLOOR_US)
    est, notes = stamp_all(clock, pts, arrival)
    assert clock.resets == 1 and "autopilot clock went back" in notes[0]
    err = est - capture
    assert err[k:].min() >= 0 and err[k + SETTLE :].max() <= 1_000


def test_small_steps_back_of_the_clock_estimate_are_not_restarts():
    capture, pts, arrival = flight(20.0, seed=11)
    wobble = np.random.default_rng(12).integers(-20_000, 0, len(arrival))
    wobble[: len(wobble) // 2] = 0  # the estimate of the autopilot clock steps back <= 20 ms
    clock = StreamClock(FLOOR_US)
    est, notes = stamp_all(clock, pts, arrival + wobble)
    assert notes == [] and clock.resets == 0
    err = est - capture
    assert err[SETTLE:].min() >= -20_000 and err[SETTLE:].max() <= 1_000


@pytest.mark.parametrize("pts", [0, None, -1])
def test_a_stream_without_pts_falls_back_to_arrival_with_one_note(pts):
    _, _, arrival = flight(10.0, seed=8)
    clock = StreamClock(FLOOR_US)
    stamps = [clock.stamp(pts, int(a)) for a in arrival]
    notes = [s.note for s in stamps if s.note]
    assert len(notes) == 1 and "no usable PTS" in notes[0] and "arrival" in notes[0]
    assert clock.gave_up and not any(s.from_pts for s in stamps[PROBE_FRAMES:])
    assert [s.capture_us for s in stamps] == [int(a) - FLOOR_US for a in arrival]


def test_pts_that_stop_increasing_mid_stream_fall_back():
    _, pts, arrival = flight(10.0, seed=9)
    k = len(pts) // 2
    pts[k:] = pts[k]  # the stream keeps repeating one PTS
    clock = StreamClock(FLOOR_US)
    stamps = [clock.stamp(int(p), int(a)) for p, a in zip(pts, arrival, strict=True)]
    assert all(s.from_pts for s in stamps[1 : k + 1])
    assert not any(s.from_pts for s in stamps[k + 1 :])
    assert [s.note for s in stamps if s.note] == [stamps[k + PROBE_FRAMES].note]
    assert clock.gave_up and clock.resets == 0


def test_pts_resetting_over_and_over_are_given_up():
    _, _, arrival = flight(5.0, seed=10)
    clock = StreamClock(FLOOR_US)
    pts = np.where(np.arange(len(arrival)) % 2 == 0, 5_000_000, 1_000_000) + np.arange(len(arrival))
    stamps = [clock.stamp(int(p), int(a)) for p, a in zip(pts, arrival, strict=True)]
    notes = [s.note for s in stamps if s.note]
    assert clock.gave_up and "restarted" in notes[-1]
    assert len(notes) <= 7  # a few resets, then one giving up: the log is not flooded
    assert not any(s.from_pts for s in stamps[len(notes) + 2 :])
