"""The desired pose the servo converges to (profile section ``desired``), and taught poses.

A taught pose is the file ``companion teach`` writes: a* and the features s* measured while
the vehicle was held at the pose the operator wants (see :mod:`companion.teach`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from pathlib import Path

import yaml

from companion.schema import ProfileError, positive, yaml_problem


@dataclass(frozen=True)
class DesiredConfig:
    """Desired camera pose above the target.

    ``height_m`` is z* (m above the target plane), ``yaw_rad`` the desired yaw in NED.
    ``a_star_m2`` is the moment a* (m^2, metric image plane) at the desired pose; null means
    it is computed from the target geometry, a number means it was measured there.
    ``taught_file``: a file written by ``companion teach`` (relative paths are relative to the
    profile); its a* and s4* replace the values computed from the target geometry, and its
    (s1*, s2*) are what the servo converges to (:func:`desired_features`). Give at
    most one of ``a_star_m2`` and ``taught_file``.
    """

    height_m: float = field(default=1.0, metadata=positive())
    yaw_rad: float = 0.0
    a_star_m2: float | None = field(default=None, metadata=positive())
    taught_file: str | None = None

    def __post_init__(self) -> None:
        if self.a_star_m2 is not None and self.taught_file is not None:
            raise ProfileError("taught_file", "give at most one of it and a_star_m2")

    def resolved(self, profile_dir: Path) -> DesiredConfig:
        """A copy whose ``taught_file`` is absolute (relative to ``profile_dir``)."""
        if self.taught_file is None:
            return self
        path = Path(self.taught_file).expanduser()
        if not path.is_absolute():
            path = (profile_dir / path).resolve()
        return replace(self, taught_file=str(path))


@dataclass(frozen=True)
class TaughtPose:
    """What ``companion teach`` measured at the taught pose.

    ``a_star_m2`` a* (m^2, virtual image plane); ``s_star`` (s1, s2, s3, s4) there with s4 raw
    (rad, not offset: the feature model subtracts it so that s4* = 0); ``frames`` averaged.
    """

    a_star_m2: float
    s_star: tuple[float, float, float, float]
    frames: int


def load_taught(path: str | Path) -> TaughtPose:
    """Read a taught-pose file (YAML or JSON); ProfileError naming ``desired.taught_file``."""
    key = "desired.taught_file"
    try:
        doc = yaml.safe_load(Path(path).read_text())
    except OSError as exc:
        raise ProfileError(
            key, f"cannot read {path}: {exc.strerror} (run `companion teach`)"
        ) from None
    except yaml.YAMLError as exc:
        raise ProfileError(key, f"{path} is not valid YAML/JSON: {yaml_problem(exc)}") from None
    try:
        a_star = float(doc["a_star_m2"])
        s_star = tuple(float(v) for v in doc["s_star"])
        frames = int(doc["frames"])
    except (TypeError, KeyError, ValueError) as exc:
        raise ProfileError(key, f"{path}: needs a_star_m2, s_star (4) and frames: {exc}") from None
    if len(s_star) != 4 or not all(math.isfinite(v) for v in s_star):
        raise ProfileError(key, f"{path}: s_star must be 4 finite numbers")
    if not (math.isfinite(a_star) and a_star > 0) or frames < 1:
        raise ProfileError(key, f"{path}: a_star_m2 must be > 0 and frames >= 1")
    return TaughtPose(a_star, s_star, frames)  # type: ignore[arg-type]


def desired_features(desired: DesiredConfig) -> tuple[float, float, float, float]:
    """s* the servo converges to: (0, 0, 1, 0) over the target's centre, or, with a taught
    pose, its measured (s1*, s2*) with s3* = 1 (a* was measured there) and s4* = 0 (its s4 is
    the offset the feature model subtracts)."""
    if desired.taught_file is None:
        return (0.0, 0.0, 1.0, 0.0)
    s_star = load_taught(desired.taught_file).s_star
    return (s_star[0], s_star[1], 1.0, 0.0)
