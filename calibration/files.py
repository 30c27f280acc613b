"""The calibration file: camera intrinsics, the camera-to-arm transform, how and when it was
measured, and its residuals (TOML).

    format = 1

    [intrinsics]            # pixels; source: "realsense", "config" or "sim"
    source = "sim"
    width = 1280
    height = 720
    fx = 915.0
    fy = 915.0
    cx = 640.0
    cy = 360.0

    [camera_to_arm]         # p_arm = rotation @ p_camera + translation (metres)
    rotation = [[1.0, 0.0, 0.0], [0.0, 0.34, 0.94], [0.0, -0.94, 0.34]]
    translation = [0.0, -0.05, 0.15]

    [measurement]
    date = "2025-06-01T10:00:00+00:00"   # ISO 8601 (a TOML date-time is accepted too)
    method = "marker-sphere-kabsch"
    backend = "sim:murano:1"
    poses = 16              # poses visited
    poses_used = 15         # poses the fit kept (the others were outliers)
    marker_diameter = 0.04  # m
    marker_offset = [0.0, 0.0, 0.08]  # m, from the tool point (tool frame)

    [residuals]             # metres, over the poses used
    rms = 0.0004
    worst = 0.0009
    worst_pose = 7          # index of the worst pose among those visited
    tolerance = 0.002       # the tolerance the result was accepted under

:func:`load_calibration` rejects a malformed or implausible file with one
:class:`CalibrationError` naming the file, the key and the problem, in the style of
:class:`harvester.config.ConfigError` (it is one): a missing or unknown key, a wrong type,
a rotation that is not orthonormal or has determinant -1, a non-positive focal length, a
principal point outside the image, negative residuals, ...
"""

from __future__ import annotations

import datetime as dt
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from harvester.config import ConfigError, read_toml
from harvester.geometry import Transform
from harvester.hardware import CameraIntrinsics

FORMAT = 1
METHOD = "marker-sphere-kabsch"
ORTHONORMAL_TOL = 1e-6  # |R R^T - I| and |det R - 1| allowed (the file holds 17 digits)
MAX_TRANSLATION = 3.0  # m: a camera farther from the arm's base than this is a typo


class CalibrationError(ConfigError):
    """A calibration file that cannot be used: ``file: key: problem``."""


@dataclass(frozen=True)
class Measurement:
    """When and how the extrinsics were measured."""

    date: str
    method: str = METHOD
    backend: str = ""
    poses: int = 0
    poses_used: int = 0
    marker_diameter: float = 0.04
    marker_offset: tuple[float, float, float] = (0.0, 0.0, 0.08)


@dataclass(frozen=True)
class Residuals:
    """The fit's residuals [m] over the poses used."""

    rms: float
    worst: float
    worst_pose: int
    tolerance: float


@dataclass(frozen=True, eq=False)
class Calibration:
    """A whole calibration: intrinsics (and where they came from), extrinsics, provenance."""

    intrinsics: CameraIntrinsics
    intrinsics_source: str
    camera_to_arm: Transform
    measurement: Measurement
    residuals: Residuals


# --------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------


def _num(v: float) -> str:
    return repr(float(v))


def _vec(v: Any) -> str:
    return "[" + ", ".join(_num(x) for x in v) + "]"


def _str(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


def calibration_to_toml(cal: Calibration) -> str:
    """The file's text; :func:`calibration_from_mapping` of it gives ``cal`` back exactly."""
    k, m, r = cal.intrinsics, cal.measurement, cal.residuals
    rot = cal.camera_to_arm.rotation
    return "\n".join([
        "# camera calibration (harvester calibrate extrinsics); units: pixels, metres",
        f"format = {FORMAT}",
        "",
        "[intrinsics]",
        f"source = {_str(cal.intrinsics_source)}",
        f"width = {int(k.width)}",
        f"height = {int(k.height)}",
        f"fx = {_num(k.fx)}",
        f"fy = {_num(k.fy)}",
        f"cx = {_num(k.cx)}",
        f"cy = {_num(k.cy)}",
        "",
        "[camera_to_arm]  # p_arm = rotation @ p_camera + translation",
        "rotation = [" + ", ".join(_vec(row) for row in rot) + "]",
        f"translation = {_vec(cal.camera_to_arm.translation)}",
        "",
        "[measurement]",
        f"date = {_str(m.date)}",
        f"method = {_str(m.method)}",
        f"backend = {_str(m.backend)}",
        f"poses = {int(m.poses)}",
        f"poses_used = {int(m.poses_used)}",
        f"marker_diameter = {_num(m.marker_diameter)}",
        f"marker_offset = {_vec(m.marker_offset)}",
        "",
        "[residuals]  # metres, over the poses used",
        f"rms = {_num(r.rms)}",
        f"worst = {_num(r.worst)}",
        f"worst_pose = {int(r.worst_pose)}",
        f"tolerance = {_num(r.tolerance)}",
        "",
    ])


def save_calibration(cal: Calibration, path: str | Path) -> Path:
    """Write ``cal`` to ``path`` (checked by loading it back first); the path."""
    text = calibration_to_toml(cal)
    calibration_from_mapping(tomllib.loads(text), str(path))  # never write what we reject
    p = Path(path)
    if p.parent and not p.parent.exists():
        p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    tmp.replace(p)
    return p


# --------------------------------------------------------------------------------------
# Reading
# --------------------------------------------------------------------------------------


def _describe(value: Any) -> str:
    return f"{type(value).__name__} {value!r}"


class _Reader:
    """Typed access to one table of the file; every problem names ``file: key``."""

    def __init__(self, source: str, data: Any, table: str) -> None:
        self.source = source
        self.table = table
        if not isinstance(data, dict):
            raise CalibrationError(source, table or None,
                                   f"expected a table [{table}], got {_describe(data)}")
        self.data = data
        self.used: set[str] = set()

    def fail(self, key: str, problem: str) -> CalibrationError:
        return CalibrationError(self.source, f"{self.table}.{key}" if self.table else key,
                                problem)

    def get(self, key: str, default: Any = ...) -> Any:
        self.used.add(key)
        if key not in self.data:
            if default is ...:
                raise self.fail(key, "missing")
            return default
        return self.data[key]

    def number(self, key: str, default: Any = ...) -> float:
        v = self.get(key, default)
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise self.fail(key, f"expected a number, got {_describe(v)}")
        if not math.isfinite(v):
            raise self.fail(key, f"expected a finite number, got {v!r}")
        return float(v)

    def integer(self, key: str, default: Any = ...) -> int:
        v = self.get(key, default)
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.fail(key, f"expected an integer, got {_describe(v)}")
        return v

    def string(self, key: str, default: Any = ...) -> str:
        v = self.get(key, default)
        if not isinstance(v, str):
            raise self.fail(key, f"expected a string, got {_describe(v)}")
        return v

    def vector(self, key: str, n: int, default: Any = ...) -> tuple[float, ...]:
        v = self.get(key, default)
        if not isinstance(v, list) or len(v) != n:
            raise self.fail(key, f"expected an array of {n} numbers, got {_describe(v)}")
        out = []
        for i, x in enumerate(v):
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
                raise self.fail(key, f"element {i}: expected a finite number, got {_describe(x)}")
            out.append(float(x))
        return tuple(out)

    def done(self) -> None:
        extra = sorted(set(self.data) - self.used)
        if extra:
            raise self.fail(extra[0], "unknown key")


def _intrinsics(r: _Reader) -> tuple[CameraIntrinsics, str]:
    source = r.string("source")
    if source not in ("realsense", "config", "sim"):
        raise r.fail("source", f"must be one of realsense, config, sim (got {source!r})")
    w, h = r.integer("width"), r.integer("height")
    for key, v in (("width", w), ("height", h)):
        if not 1 <= v <= 20000:
            raise r.fail(key, f"must be a positive image size in pixels (got {v})")
    fx, fy = r.number("fx"), r.number("fy")
    for key, v in (("fx", fx), ("fy", fy)):
        if not v > 0:
            raise r.fail(key, f"focal length must be > 0 (got {v!r})")
        if v > 100 * max(w, h):
            raise r.fail(key, f"implausible focal length {v!r} px for a {w}x{h} image")
    cx, cy = r.number("cx"), r.number("cy")
    if not 0 <= cx <= w:
        raise r.fail("cx", f"principal point must lie inside the image [0, {w}] (got {cx!r})")
    if not 0 <= cy <= h:
        raise r.fail("cy", f"principal point must lie inside the image [0, {h}] (got {cy!r})")
    r.done()
    return CameraIntrinsics(w, h, fx, fy, cx, cy), source


def _extrinsics(r: _Reader) -> Transform:
    rows = r.get("rotation")
    if not isinstance(rows, list) or len(rows) != 3 or not all(
        isinstance(row, list) and len(row) == 3 for row in rows
    ):
        raise r.fail("rotation", f"expected a 3x3 array of numbers, got {_describe(rows)}")
    for i, row in enumerate(rows):
        for j, x in enumerate(row):
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
                raise r.fail("rotation", f"element [{i}][{j}]: expected a finite number, got "
                                         f"{_describe(x)}")
    rot = np.array(rows, dtype=float)
    err = float(np.max(np.abs(rot @ rot.T - np.eye(3))))
    if err > ORTHONORMAL_TOL:
        raise r.fail("rotation", f"not orthonormal (|R R^T - I| = {err:.2e}, tolerance "
                                 f"{ORTHONORMAL_TOL:.0e})")
    det = float(np.linalg.det(rot))
    if abs(det - 1.0) > ORTHONORMAL_TOL:
        raise r.fail("rotation", f"determinant must be +1 (a rotation, not a reflection), "
                                 f"got {det:.6f}")
    t = np.array(r.vector("translation", 3))
    if np.linalg.norm(t) > MAX_TRANSLATION:
        raise r.fail("translation", f"implausible: the camera is {np.linalg.norm(t):.2f} m "
                                    f"from the arm's origin (more than {MAX_TRANSLATION} m)")
    r.done()
    # re-orthonormalise the last bits away so Transform's own check cannot trip
    u, _, vt = np.linalg.svd(rot)
    return Transform.from_rotation_translation(u @ vt, t)


def _date(r: _Reader) -> str:
    v = r.get("date")
    if isinstance(v, (dt.datetime, dt.date)):
        return v.isoformat()
    if not isinstance(v, str):
        raise r.fail("date", f"expected an ISO 8601 date, got {_describe(v)}")
    try:
        dt.datetime.fromisoformat(v)
    except ValueError:
        raise r.fail("date", f"not an ISO 8601 date: {v!r}") from None
    return v


def _measurement(r: _Reader) -> Measurement:
    date = _date(r)
    method = r.string("method")
    backend = r.string("backend", "")
    poses, used = r.integer("poses"), r.integer("poses_used")
    if poses < 3:
        raise r.fail("poses", f"a rigid fit needs at least 3 poses (got {poses})")
    if not 3 <= used <= poses:
        raise r.fail("poses_used", f"must be between 3 and poses ({poses}) (got {used})")
    d = r.number("marker_diameter")
    if not 0 < d < 0.5:
        raise r.fail("marker_diameter", f"must be in (0, 0.5) m (got {d!r})")
    off = r.vector("marker_offset", 3)
    if max(abs(x) for x in off) > 0.5:
        raise r.fail("marker_offset", f"implausible offset {list(off)} m (|element| > 0.5)")
    r.done()
    return Measurement(date, method, backend, poses, used, d, off)  # type: ignore[arg-type]


def _residuals(r: _Reader, poses: int) -> Residuals:
    rms, worst = r.number("rms"), r.number("worst")
    for key, v in (("rms", rms), ("worst", worst)):
        if v < 0:
            raise r.fail(key, f"must be >= 0 (got {v!r})")
    if worst < rms * (1 - 1e-9):
        raise r.fail("worst", f"cannot be below rms ({worst!r} < {rms!r})")
    idx = r.integer("worst_pose")
    if not 0 <= idx < poses:
        raise r.fail("worst_pose", f"must be a pose index in [0, {poses - 1}] (got {idx})")
    tol = r.number("tolerance")
    if not tol > 0:
        raise r.fail("tolerance", f"must be > 0 (got {tol!r})")
    if rms > tol:
        raise r.fail("rms", f"{rms * 1000:.2f} mm exceeds the tolerance {tol * 1000:.2f} mm")
    r.done()
    return Residuals(rms, worst, idx, tol)


def calibration_from_mapping(data: dict[str, Any], source: str = "<calibration>") -> Calibration:
    """A :class:`Calibration` from parsed TOML, validating everything."""
    top = _Reader(source, data, "")
    fmt = top.get("format")
    if isinstance(fmt, bool) or not isinstance(fmt, int):
        raise CalibrationError(source, "format", f"expected an integer, got {_describe(fmt)}")
    if fmt != FORMAT:
        raise CalibrationError(source, "format", f"unsupported format {fmt} (this is {FORMAT})")
    k, src = _intrinsics(_Reader(source, top.get("intrinsics"), "intrinsics"))
    tf = _extrinsics(_Reader(source, top.get("camera_to_arm"), "camera_to_arm"))
    m = _measurement(_Reader(source, top.get("measurement"), "measurement"))
    res = _residuals(_Reader(source, top.get("residuals"), "residuals"), m.poses)
    top.done()
    return Calibration(k, src, tf, m, res)


def load_calibration(path: str | Path) -> Calibration:
    """The calibration in the TOML file at ``path``; :class:`CalibrationError` if it is
    unreadable (not a regular file, larger than 1 MiB), malformed (deep nesting, an
    integer out of range included: :func:`harvester.config.read_toml`) or implausible."""
    return calibration_from_mapping(read_toml(path, CalibrationError), str(path))


def check_intrinsics(cal: Calibration, actual: CameraIntrinsics, source: str = "") -> None:
    """Refuse a calibration made for another image size than the camera delivers."""
    k = cal.intrinsics
    if (k.width, k.height) != (actual.width, actual.height):
        raise CalibrationError(
            source or "<calibration>", "intrinsics.width",
            f"the file is for {k.width}x{k.height} images, the camera gives "
            f"{actual.width}x{actual.height}",
        )
