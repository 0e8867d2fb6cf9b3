"""``companion features``: detect the target in one image and print s (a bench check).

    companion features --profile P IMAGE [--roll R --pitch P] [--annotate OUT]

Angles in rad (the attitude the image was taken with; yaw does not enter s). The image's
binning is its size relative to the profile's sensor. Prints the detected points (pixels)
and, as the last line, ``{"points_px": [[col, row], ...], "s": [s1, s2, s3, s4], ...}``
(``s`` is null and ``reason`` set when the target is not found). ``a_m2`` is the moment a of
this view: taken at the desired pose it is the measured a* for the profile's ``desired``.
Exit status: 0 found, 1 not found, 2 bad arguments, profile or image.
"""

from __future__ import annotations

import argparse
import json
import sys

import cv2

from companion.schema import ProfileError
from companion.vision.annotate import annotate
from companion.vision.camera import binning_of
from companion.vision.config import load_vision_profile
from companion.vision.detector import PointDetector
from companion.vision.geometry import rot_x, rot_y
from companion.vision.moments import image_moments, moments_features, wrap_s4
from companion.vision.pipeline import make_feature_model, virtual_points


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="companion features",
        description="Detect the target in one image and print its feature vector s.",
    )
    p.add_argument("--profile", required=True, help="YAML profile (camera, target, vision)")
    p.add_argument("image", help="image file (greyscale or colour)")
    p.add_argument("--roll", type=float, default=0.0, help="roll of the camera's vehicle, rad")
    p.add_argument("--pitch", type=float, default=0.0, help="pitch of the camera's vehicle, rad")
    p.add_argument("--annotate", metavar="OUT", help="write the image with the detection drawn")
    return p


def main(argv: list[str]) -> int:
    """Run ``companion features``; returns the exit status."""
    try:
        args = _parser().parse_args(argv)
    except SystemExit as exc:  # argparse exits 2 on bad arguments, 0 on --help
        return int(exc.code or 0)
    try:
        camera, target, vision, desired = load_vision_profile(args.profile)
    except ProfileError as exc:
        print(f"companion features: {args.profile}: {exc}", file=sys.stderr)
        return 2
    color = vision.detector.polarity == "color"
    image = cv2.imread(args.image, cv2.IMREAD_COLOR if color else cv2.IMREAD_GRAYSCALE)
    if image is None:
        print(f"companion features: cannot read image '{args.image}'", file=sys.stderr)
        return 2
    try:
        binning = binning_of(image.shape, camera.sensor_px)
    except ValueError as exc:
        print(f"companion features: {args.image}: {exc}", file=sys.stderr)
        return 2

    model = make_feature_model(camera, target, desired)
    detector = PointDetector(vision.detector, camera, len(target.points_m))
    detection = detector.detect(image)
    result: dict[str, object] = {"points_px": None, "s": None}
    s = None
    if detection.ok and detection.points_px is not None:
        R_VB = rot_y(args.pitch) @ rot_x(args.roll)
        try:
            pv = virtual_points(detection.points_px, model.intrinsics(binning), R_VB, model.R_BC)
            s = moments_features(pv, model.lambda_m, model.a_star_m2)
        except ValueError as exc:
            result["reason"] = "degenerate"
            result["detail"] = str(exc)
        else:
            s[3] = wrap_s4(s[3] - model.s4_offset_rad)
            _, _, mu20, mu02, _ = image_moments(pv)
            result["a_m2"] = mu20 + mu02
        result["points_px"] = [
            [round(float(c), 4), round(float(r), 4)] for c, r in detection.points_px
        ]
        print(f"{args.image}: {image.shape[1]}x{image.shape[0]} px, binning {binning}")
        print(f"{'#':>3} {'col':>10} {'row':>10} {'area':>8}")
        areas = detection.areas_px if detection.areas_px is not None else []
        for k, ((c, r), a) in enumerate(zip(detection.points_px, areas, strict=True)):
            print(f"{k:>3} {c:>10.3f} {r:>10.3f} {a:>8.0f}")
    else:
        reason = detection.reason.value if detection.reason else "unknown"
        result["reason"] = reason
        result["detail"] = detection.detail
        print(f"{args.image}: target not found: {reason}: {detection.detail}", file=sys.stderr)
    if s is not None:
        result["s"] = [float(v) for v in s]
        print("s = (" + ", ".join(f"{v:.6f}" for v in s) + ")")
    if args.annotate:
        note = "" if s is not None else f"not found: {result.get('reason')}"
        if not cv2.imwrite(args.annotate, annotate(image, detection.points_px, s, note)):
            print(f"companion features: cannot write '{args.annotate}'", file=sys.stderr)
            return 2
    print(json.dumps(result))
    return 0 if s is not None else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
