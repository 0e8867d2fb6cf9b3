"""Paper-style figures of one flight (Fig. 3 and 4 of the paper) from its flight log, headless.

:func:`write_plots` reads a companion flight log (``companion/flight_log.py``: SITL or
hardware) and writes PNGs: the target points' paths in the image with initial, final and
desired markers, the vehicle's 3-D path (NED positions from ``x y z`` columns of the log, or of
a SITL truth log), s(t), v(t) (m/s, V), u(t) (h m/s^2 in V, yaw rate rad/s) and the desired
attitude implied by u next to the measured one. The desired image points are the target
projected through the profile's camera at the desired pose; without a profile they are left
out and the figure says so.
"""

from __future__ import annotations

import contextlib
import csv
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import matplotlib

matplotlib.use("Agg")  # headless: no display on a companion computer or in CI
import matplotlib.pyplot as plt
import numpy as np
from scipy.optimize import linear_sum_assignment

from companion.control.setpoints import roll_pitch
from companion.vision.camera import camera_to_body, intrinsics
from companion.vision.config import CameraModel
from companion.vision.geometry import rot_z
from companion.vision.moments import desired_camera_position

DPI = 110
BOUND_STYLES = (("tab:red", "--"), ("tab:purple", "-."))  # the controller's, a judged one


@dataclass(frozen=True)
class PlotContext:
    """What the figures need from a profile (all optional in :func:`write_plots`).

    ``target_points_m`` (N, 3) NED (m); ``desired_height_m`` z* (m); ``desired_yaw_rad``;
    ``camera`` the camera model (its binning is the flight log's pixel grid); ``x_max`` (7)
    and ``u_max`` (4) the controller's state and input bounds drawn as dashed lines;
    ``v_judged`` (3, m/s, V) a velocity bound the flight is judged against, drawn beside the
    controller's own when they differ (the SITL profile plans within 0.45 m/s, its flights
    are judged against the paper's 0.5).
    """

    target_points_m: tuple[tuple[float, float, float], ...]
    desired_height_m: float
    desired_yaw_rad: float
    camera: CameraModel
    x_max: tuple[float, ...] | None = None
    u_max: tuple[float, ...] | None = None
    v_judged: tuple[float, ...] | None = None


@dataclass(frozen=True)
class WrittenPlot:
    """One PNG written: its path, title and the (x, y[, z]) labels of each of its axes, top to
    bottom (stacked panels share the x axis, labelled on the bottom one only), and the
    entries of each axis's legend."""

    path: Path
    title: str
    labels: tuple[tuple[str, ...], ...]
    legends: tuple[tuple[str, ...], ...] = ()


def context_from_profile(path: str | Path) -> PlotContext:
    """The :class:`PlotContext` of a companion profile (camera, target, desired, bounds)."""
    from companion.control.config import load_control_profile
    from companion.vision.config import load_vision_profile

    camera, target, _, desired = load_vision_profile(path)
    try:
        control, _ = load_control_profile(path)
        x_max, u_max = tuple(control.bounds.x_max), tuple(control.bounds.u_max)
    except Exception:  # a log can be plotted with a profile lacking the control section
        x_max = u_max = None
    return PlotContext(
        tuple(tuple(p) for p in target.points_m),  # type: ignore[misc]
        desired.height_m,
        desired.yaw_rad,
        camera,
        x_max,
        u_max,
    )


def desired_image_points(ctx: PlotContext) -> np.ndarray:
    """(N, 2) pixels (col, row) at ``ctx.camera.binning`` where the target points appear at
    the desired pose (zero roll and pitch, so the real and virtual cameras coincide)."""
    pts = np.asarray(ctx.target_points_m, dtype=float)
    cam = desired_camera_position(pts, ctx.desired_height_m)
    rel_v = (pts - cam) @ rot_z(ctx.desired_yaw_rad)  # NED -> V (row-wise Rz^T)
    R_BC = camera_to_body(ctx.camera)
    rays_c = rel_v @ R_BC  # V = body at zero roll/pitch; row-wise R_BC^T: body -> camera
    intr = intrinsics(ctx.camera, ctx.camera.binning)
    dist = intr.distortion if intr.distortion is not None else np.zeros(4)
    px, _ = cv2.projectPoints(rays_c.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), intr.matrix, dist)
    return px.reshape(-1, 2)


def read_log(path: str | Path) -> list[dict[str, str]]:
    """Rows of a CSV log as dicts of strings (empty string = no value)."""
    with Path(path).open(newline="") as f:
        return list(csv.DictReader(f))


def column(rows: Sequence[dict[str, str]], name: str) -> np.ndarray:
    """Column ``name`` as floats, NaN where empty or absent."""
    out = np.full(len(rows), np.nan)
    for i, r in enumerate(rows):
        v = r.get(name)
        if v:
            with contextlib.suppress(ValueError):
                out[i] = float(v)
    return out


def parse_points(text: str) -> np.ndarray:
    """The log's ``points`` cell "c:r;c:r..." -> (N, 2) pixels; (0, 2) when empty."""
    if not text:
        return np.zeros((0, 2))
    return np.array([[float(v) for v in p.split(":")] for p in text.split(";")])


def point_tracks(frames: Sequence[np.ndarray]) -> np.ndarray:
    """(F, N, 2) tracks of unlabelled detections: each frame's points are matched to the
    previous frame's by minimum total distance (the detector does not label points). Frames
    with another count than the first are skipped."""
    frames = [f for f in frames if len(f)]
    if not frames:
        return np.zeros((0, 0, 2))
    n = len(frames[0])
    tracks = [frames[0]]
    for f in frames[1:]:
        if len(f) != n:
            continue
        prev = tracks[-1]
        cost = np.linalg.norm(prev[:, None, :] - f[None, :, :], axis=2)
        rows, cols = linear_sum_assignment(cost)
        tracks.append(f[cols[np.argsort(rows)]])
    return np.array(tracks)


class _Writer:
    def __init__(self, out_dir: Path) -> None:
        out_dir.mkdir(parents=True, exist_ok=True)
        self.out_dir = out_dir
        self.written: list[WrittenPlot] = []

    def save(self, fig: plt.Figure, name: str, title: str) -> None:
        labels = []
        legends = []
        for ax in fig.axes:
            legend = ax.get_legend()
            legends.append(tuple(t.get_text() for t in legend.get_texts()) if legend else ())
            xyz = [ax.get_xlabel(), ax.get_ylabel()]
            if hasattr(ax, "get_zlabel"):
                xyz.append(ax.get_zlabel())
            labels.append(tuple(xyz))
        path = self.out_dir / name
        fig.suptitle(title)
        fig.tight_layout()
        fig.savefig(path, dpi=DPI)
        plt.close(fig)
        self.written.append(WrittenPlot(path, title, tuple(labels), tuple(legends)))


def _draw_tracks(ax: plt.Axes, tracks: np.ndarray, ctx: PlotContext | None) -> None:
    if tracks.size:
        for k in range(tracks.shape[1]):
            ax.plot(tracks[:, k, 0], tracks[:, k, 1], "-", lw=1, color="0.4")
        ax.plot(*tracks[0].T, "o", color="tab:blue", ms=6, label="initial")
        ax.plot(*tracks[-1].T, "s", color="tab:red", ms=7, mfc="none", label="final")
    else:
        ax.text(0.5, 0.5, "no detected points in this log", ha="center", transform=ax.transAxes)
    if ctx is not None:
        d = desired_image_points(ctx)
        ax.plot(*d.T, "*", color="tab:green", ms=12, label="desired")
        width, height = intrinsics(ctx.camera, ctx.camera.binning).size
        ax.plot([0, width, width, 0, 0], [0, 0, height, height, 0], "k-", lw=0.8, label="image")
        ax.set_aspect("equal")
    else:
        ax.text(0.02, 0.02, "desired points: pass --profile", transform=ax.transAxes, fontsize=8)
    ax.invert_yaxis()  # rows grow downwards, as in the image
    ax.set_xlabel("column (px)")
    ax.set_ylabel("row (px)")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="best", fontsize=7)


def _image_points(w: _Writer, rows: list[dict[str, str]], ctx: PlotContext | None) -> None:
    # The real image, as detected: de-rotating into the virtual camera would need the
    # attitude at each frame's capture time, which the log does not hold (only at the tick).
    tracks = point_tracks([parse_points(r.get("points", "")) for r in rows])
    fig, ax = plt.subplots(figsize=(6.4, 5.0))
    _draw_tracks(ax, tracks, ctx)
    w.save(fig, "image_points.png", "Target points in the image (real camera)")


def _positions(
    rows: list[dict[str, str]], truth: list[dict[str, str]] | None, t0: float, t1: float
) -> tuple[np.ndarray, str] | None:
    """(M, 3) NED positions over [t0, t1] and where they came from, or None."""
    if truth:
        t = column(truth, "t")
        sel = (t >= t0) & (t <= t1)
        xyz = np.stack([column(truth, c)[sel] for c in "xyz"], axis=1)
        return xyz, "ground truth (SITL)"
    if rows and all(c in rows[0] for c in "xyz"):
        xyz = np.stack([column(rows, c) for c in "xyz"], axis=1)
        xyz = xyz[np.all(np.isfinite(xyz), axis=1)]
        if len(xyz):
            return xyz, "autopilot estimate (LOCAL_POSITION_NED)"
    return None


def _path_3d(
    w: _Writer,
    rows: list[dict[str, str]],
    truth: list[dict[str, str]] | None,
    span: tuple[float, float],
    ctx: PlotContext | None,
) -> None:
    fig = plt.figure(figsize=(6.4, 5.4))
    ax = fig.add_subplot(projection="3d")
    ax.set_xlabel("north (m)")
    ax.set_ylabel("east (m)")
    ax.set_zlabel("height (m)")
    found = _positions(rows, truth, *span)
    source = "no position"
    if found is not None and len(found[0]):
        xyz, source = found
        ax.plot(xyz[:, 0], xyz[:, 1], -xyz[:, 2], lw=1.5, label="path")
        ax.scatter(*xyz[0, :2], -xyz[0, 2], color="tab:blue", label="start")
        ax.scatter(*xyz[-1, :2], -xyz[-1, 2], color="tab:red", marker="s", label="end")
    else:
        ax.text2D(
            0.05,
            0.5,
            "no vehicle position in this log:\nthe path needs x y z (NED) columns\n"
            "(LOCAL_POSITION_NED) or --truth",
            transform=ax.transAxes,
        )
    if ctx is not None:
        pts = np.asarray(ctx.target_points_m, dtype=float)
        goal = desired_camera_position(pts, ctx.desired_height_m)
        ax.scatter(*goal[:2], -goal[2], color="tab:green", marker="*", s=120, label="desired")
        ax.scatter(pts[:, 0], pts[:, 1], -pts[:, 2], color="k", marker="x", label="target")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="best", fontsize=8)
    w.save(fig, "path_3d.png", f"Vehicle path ({source})")


def _series(
    w: _Writer,
    t: np.ndarray,
    rows: list[dict[str, str]],
    name: str,
    title: str,
    panels: Sequence[tuple[str, str, float | None, Sequence[tuple[float | None, str]]]],
) -> None:
    """One stacked subplot per (column, label, reference, bounds): each bound (value, label)
    drawn at +-value, labelled in a legend when there are several."""
    fig, axes = plt.subplots(len(panels), 1, figsize=(6.4, 1.5 + 1.3 * len(panels)), sharex=True)
    for ax, (col, label, ref, bounds) in zip(np.atleast_1d(axes), panels, strict=True):
        ax.plot(t, column(rows, col), lw=1.3)
        if ref is not None:
            ax.axhline(ref, color="tab:green", ls=":", lw=1)
        drawn = [(v, what) for v, what in bounds if v is not None]
        for (bound, what), (colour, style) in zip(drawn, BOUND_STYLES, strict=False):
            ax.axhline(bound, color=colour, ls=style, lw=0.8, label=what)
            ax.axhline(-bound, color=colour, ls=style, lw=0.8)
        if len(drawn) > 1:
            ax.legend(loc="best", fontsize=7)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    np.atleast_1d(axes)[-1].set_xlabel("time since servo start (s)")
    w.save(fig, name, title)


def _velocity_bounds(
    controller: float | None, judged: float | None
) -> list[tuple[float | None, str]]:
    """The controller's velocity bound and, when it differs, the one the flight is judged
    against, each labelled with its value."""
    if judged is None or judged == controller:
        return [(controller, "bound")]
    mine = f"controller bound {controller:g}" if controller is not None else ""
    return [(controller, mine), (judged, f"judged bound {judged:g}")]


def _attitude(w: _Writer, t: np.ndarray, rows: list[dict[str, str]]) -> None:
    h = np.stack([column(rows, f"u{i}") for i in (1, 2, 3)], axis=1)
    desired = np.full((len(rows), 2), np.nan)
    for i, hi in enumerate(h):
        if np.all(np.isfinite(hi)):
            desired[i] = roll_pitch(hi)
    fig, axes = plt.subplots(3, 1, figsize=(6.4, 5.4), sharex=True)
    for k, (ax, col) in enumerate(zip(axes[:2], ("roll", "pitch"), strict=True)):
        ax.plot(t, np.degrees(column(rows, col)), lw=1.3, label="measured")
        ax.plot(t, np.degrees(desired[:, k]), "--", lw=1.3, label="desired (from h)")
        ax.set_ylabel(f"{col} (deg)")
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    axes[2].plot(t, column(rows, "u4"), lw=1.3, label="desired yaw rate")
    axes[2].set_ylabel("yaw rate (rad/s)")
    axes[2].grid(alpha=0.3)
    axes[2].set_xlabel("time since servo start (s)")
    w.save(fig, "attitude.png", "Desired attitude (implied by h) and measured attitude")


def write_plots(
    flight_csv: str | Path,
    out_dir: str | Path,
    truth_csv: str | Path | None = None,
    context: PlotContext | None = None,
) -> list[WrittenPlot]:
    """Write the figures of one flight into ``out_dir``; returns what was written.

    Only the rows where the NMPC produced an input (``u1`` set) are plotted, on the time since
    the first of them. Raises ValueError if the log has no such row.
    """
    rows_all = read_log(flight_csv)
    rows = [r for r in rows_all if r.get("u1")]
    if not rows:
        raise ValueError(f"{flight_csv}: no row with an NMPC input (the vehicle never servoed)")
    truth = read_log(truth_csv) if truth_csv is not None else None
    t_abs = column(rows, "t")
    t = t_abs - t_abs[0]
    w = _Writer(Path(out_dir))
    _image_points(w, rows, context)
    _path_3d(w, rows, truth, (float(t_abs[0]), float(t_abs[-1])), context)
    xm = context.x_max if context is not None and context.x_max is not None else (None,) * 7
    um = context.u_max if context is not None and context.u_max is not None else (None,) * 4
    vj = context.v_judged if context is not None and context.v_judged is not None else (None,) * 3
    s_ref = (0.0, 0.0, 1.0, 0.0)
    _series(
        w,
        t,
        rows,
        "features.png",
        "Image features s(t)",
        [
            (f"s{i + 1}", lab, s_ref[i], [(xm[i], "bound")])
            for i, lab in enumerate(("s1", "s2", "s3", "s4 (rad)"))
        ],
    )
    _series(
        w,
        t,
        rows,
        "velocity.png",
        "Velocity in V",
        [
            (c, f"{c} (m/s)", 0.0, _velocity_bounds(xm[4 + i], vj[i]))
            for i, c in enumerate(("vx", "vy", "vz"))
        ],
    )
    _series(
        w,
        t,
        rows,
        "inputs.png",
        "NMPC input u(t)",
        [
            (f"u{i + 1}", lab, None, [(um[i], "bound")])
            for i, lab in enumerate(("h1 (m/s²)", "h2 (m/s²)", "h3 (m/s²)", "yaw rate (rad/s)"))
        ],
    )
    _attitude(w, t, rows)
    return w.written


def summary_lines(written: Sequence[WrittenPlot]) -> list[str]:
    """Readable lines naming each written figure."""
    return [f"{p.path}  {p.title}" for p in written]
