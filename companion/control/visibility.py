"""Target points in the *real* image, predicted from the NMPC's state and input (beyond the paper).

The box on s keeps the target inside the virtual image only; the real camera tilts with the
vehicle. Given a predicted state x (s dimensionless, V frame) and input u (h in V, m/s^2):

1. target geometry implied by s: the centroid relative to the camera in V is
   ``(s1 z*, s2 z*, s3 z*)`` (m) and the target is turned by ``s4 - s4*`` from its pose at the
   desired yaw, so point k is at ``c + Rz(s4 - s4*) d_k`` (V, m);
2. attitude implied by h (docs/model.md section 5): the body z axis in V is
   ``R_VC e3 = (g e3 - h) / (T/m)``, i.e. ``sin(phi) = h2/(T/m)`` and ``tan(theta) = h1/(h3 - g)``;
3. the camera frame C (FRD) sees ``p^c = R_VC^T p^v`` and the pixel is
   ``col = cx + f x^c/z^c``, ``row = cy + f y^c/z^c`` (f in px).

The constraint is written without division: ``x^c - a_hi z^c <= 0`` and ``a_lo z^c - x^c <= 0``
with ``a = (edge - c)/f``, same for rows (metres, valid for ``z^c > 0``, i.e. target ahead).
A point that is a disc of radius r is kept whole inside: its image reaches ``f r / z^c`` px
beyond the centre (the tilt's foreshortening neglected), so each row gains ``+ r``.
All functions use ``+ - * /`` and ``ns.sqrt`` so they run on numpy and CasADi alike.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from companion.control.config import VisibilityCamera
from companion.control.model import G


@dataclass(frozen=True)
class ImageGeometry:
    """Precomputed facts: target offsets ``d`` (n, 2) from the centroid in the virtual frame at
    the desired yaw (m), their principal angle ``s4_star`` (rad), the focal length ``f_px``,
    the pixel window ``[lo, hi]`` allowed for columns and rows (margin already applied) and
    the radius (m) of the disc each point is, kept whole inside that window."""

    d: np.ndarray
    s4_star: float
    f_px: float
    centre_px: tuple[float, float]
    col_window: tuple[float, float]
    row_window: tuple[float, float]
    disc_radius_m: float = 0.0

    @property
    def n_points(self) -> int:
        return int(self.d.shape[0])


def image_geometry(
    camera: VisibilityCamera, desired_yaw_rad: float, margin_px: float, discs: bool = False
) -> ImageGeometry:
    """The window ``margin_px`` inside the sensor; with ``discs`` each point's whole disc
    (``camera.disc_radius_m``) must lie in it, else only its centre."""
    pts = np.array([p[:2] for p in camera.target_points_m], dtype=float)
    rel = pts - pts.mean(axis=0)
    c, s = math.cos(desired_yaw_rad), math.sin(desired_yaw_rad)
    # Rz(psi*)^T: NED offsets seen from the virtual frame at the desired yaw.
    d = np.column_stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]])
    mu20 = float(np.sum(d[:, 0] ** 2))
    mu02 = float(np.sum(d[:, 1] ** 2))
    mu11 = float(np.sum(d[:, 0] * d[:, 1]))
    s4_star = 0.5 * math.atan2(2 * mu11, mu20 - mu02)
    w, h = camera.sensor_px
    return ImageGeometry(
        d=d,
        s4_star=s4_star,
        f_px=camera.focal_px,
        centre_px=camera.centre_px,
        col_window=(margin_px, w - margin_px),
        row_window=(margin_px, h - margin_px),
        disc_radius_m=camera.disc_radius_m if discs else 0.0,
    )


def tilt_from_h(u: Any, ns: Any) -> tuple[Any, Any, Any, Any]:
    """(sin phi, cos phi, sin theta, cos theta) of the attitude implied by h = u[0:3] (V)."""
    h1, h2, h3 = u[0], u[1], u[2]
    c = G - h3
    n = ns.sqrt(h1 * h1 + c * c)
    t = ns.sqrt(h1 * h1 + h2 * h2 + c * c)
    return h2 / t, n / t, -h1 / n, c / n


def points_camera(
    x: Any, u: Any, geom: ImageGeometry, z_star: float, ns: Any
) -> list[tuple[Any, Any, Any]]:
    """Target points in the real camera frame C (FRD, m) for state x and input u."""
    sphi, cphi, sth, cth = tilt_from_h(u, ns)
    cx, cy, cz = x[0] * z_star, x[1] * z_star, x[2] * z_star
    ang = x[3] - geom.s4_star
    ca_, sa_ = ns.cos(ang), ns.sin(ang)
    out = []
    for dx, dy in geom.d:
        px = cx + ca_ * dx - sa_ * dy
        py = cy + sa_ * dx + ca_ * dy
        pz = cz
        # p^c = R_VC^T p^v with R_VC = Ry(theta) Rx(phi) (columns of R_VC as rows).
        xc = cth * px - sth * pz
        yc = sth * sphi * px + cphi * py + cth * sphi * pz
        zc = sth * cphi * px - sphi * py + cth * cphi * pz
        out.append((xc, yc, zc))
    return out


def constraint_terms(x: Any, u: Any, geom: ImageGeometry, z_star: float, ns: Any) -> list[Any]:
    """``4 n`` expressions that are <= 0 when every point is inside the allowed pixel window."""
    cx, cy = geom.centre_px
    a_lo = (geom.col_window[0] - cx) / geom.f_px
    a_hi = (geom.col_window[1] - cx) / geom.f_px
    b_lo = (geom.row_window[0] - cy) / geom.f_px
    b_hi = (geom.row_window[1] - cy) / geom.f_px
    r = geom.disc_radius_m
    terms = []
    for xc, yc, zc in points_camera(x, u, geom, z_star, ns):
        terms += [xc + r - a_hi * zc, a_lo * zc - xc + r, yc + r - b_hi * zc, b_lo * zc - yc + r]
    return terms


def aggregated_terms(
    x: Any, u: Any, geom: ImageGeometry, z_star: float, ns: Any, beta: float
) -> list[Any]:
    """Four smooth constraints (one per image edge), each a log-sum-exp over the points of
    ``(edge term) / z^c`` (normalized image units, 1 px = 1/f): an upper bound of the largest
    term by at most ``log(n)/beta``, so keeping it <= 0 is conservative by at most
    ``f log(n) / beta`` px. Fewer, smoother rows than :func:`constraint_terms`, whose many
    near-parallel rows made the active-set QP cycle."""
    cx, cy = geom.centre_px
    a_lo = (geom.col_window[0] - cx) / geom.f_px
    a_hi = (geom.col_window[1] - cx) / geom.f_px
    b_lo = (geom.row_window[0] - cy) / geom.f_px
    b_hi = (geom.row_window[1] - cy) / geom.f_px
    edges: list[list[Any]] = [[], [], [], []]
    for xc, yc, zc in points_camera(x, u, geom, z_star, ns):
        a, b, rn = xc / zc, yc / zc, geom.disc_radius_m / zc
        edges[0].append(a + rn - a_hi)
        edges[1].append(a_lo - a + rn)
        edges[2].append(b + rn - b_hi)
        edges[3].append(b_lo - b + rn)
    out = []
    for terms in edges:
        # Shifted by the largest term so that exp never overflows (far outside the image, or
        # at a wild SQP iterate, exp(beta t) was inf); the value and every derivative are
        # those of the plain log-sum-exp.
        top = terms[0]
        for t in terms[1:]:
            top = ns.fmax(top, t)
        acc = 0
        for t in terms:
            acc = acc + ns.exp(beta * (t - top))
        out.append(top + ns.log(acc) / beta)
    return out


def pixels(x: np.ndarray, u: np.ndarray, geom: ImageGeometry, z_star: float) -> np.ndarray:
    """(n, 2) pixel (col, row) of every target point for state x (7,) and input u (4,)."""
    cx, cy = geom.centre_px
    pts = points_camera(x, u, geom, z_star, np)
    return np.array([(cx + geom.f_px * a / c, cy + geom.f_px * b / c) for a, b, c in pts])


def outside_px(pix: np.ndarray, sensor_px: tuple[int, int]) -> float:
    """How far (px) the worst point lies outside the sensor; negative = inside by that much."""
    w, h = sensor_px
    return float(np.max(np.concatenate([-pix[:, 0], pix[:, 0] - w, -pix[:, 1], pix[:, 1] - h])))
