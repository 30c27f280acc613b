"""The guided extrinsic calibration routine and its check, on any backend's devices.

The gripper holds the marker ball (``[calibration] marker_diameter``, its centre at
``marker_offset`` from the tool point, tool frame). The arm moves it through poses spread
over a box of tool points in front of the plants (``volume_min`` .. ``volume_max``: a
Halton sequence, unreachable points skipped, visited in nearest-neighbour order), with the
project's motion stack (:class:`ScaraKinematics`, :class:`TrajectoryPlanner`,
:class:`TrajectoryExecutor`, straight jerk-limited moves as ``states.actions.move_through``
makes them). At each pose, after ``settle_s``, it reads the joints (the marker's position
in the arm frame follows from the kinematics) and takes a frame (the marker's centre in the
camera frame: :func:`calibration.marker.locate_marker`). A frame without a usable marker is
skipped and reported. :func:`calibration.fit.fit_rigid_robust` then fits the
camera-to-arm transform to the pairs, leaving out outlier poses, and the residual RMS and
the worst pose are reported; the result is accepted only when the RMS is within
``tolerance``.

:func:`run_check` moves the marker to fresh poses (other points of the sequence) and
compares where a given transform predicts it (measured centre mapped to the arm frame)
with where the kinematics put it.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from calibration.files import Calibration, Measurement, Residuals
from calibration.fit import RigidFit, fit_rigid_robust
from calibration.marker import MarkerNotFound, locate_marker
from harvester.config import CalibrationConfig, Config
from harvester.geometry import Transform
from harvester.hardware import Devices, HardwareError
from harvester.motion import ScaraKinematics, TrajectoryExecutor, TrajectoryPlanner
from harvester.motion.scara import UnreachableError

#: The routines' ``progress`` callback: called once per pose, as it is done, with a line
#: saying what was seen there (``... pose 3/16: ...``), so a caller can count the poses.
Progress = Callable[[str], None]


class CalibrationFailed(RuntimeError):
    """The routine could not produce a calibration (too few poses seen, a move that
    failed); the message says why."""


# --------------------------------------------------------------------------------------
# Poses (pure)
# --------------------------------------------------------------------------------------


def _halton(index: int, base: int) -> float:
    f, r = 1.0, 0.0
    i = index
    while i > 0:
        f /= base
        r += f * (i % base)
        i //= base
    return r


def plan_poses(kinematics: ScaraKinematics, n: int, lo: np.ndarray, hi: np.ndarray,
               start: int = 1, first: np.ndarray | None = None) -> np.ndarray:
    """``(n, 3)`` reachable tool points spread over the box ``[lo, hi]`` (Halton points
    ``start``, ``start + 1``, ... in bases 2, 3, 5; unreachable ones skipped), ordered
    nearest-neighbour from ``first`` (default: the first point)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    pts: list[np.ndarray] = []
    i = start
    while len(pts) < n:
        if i > start + 100 * n:
            raise CalibrationFailed(
                f"only {len(pts)} of {n} poses in the calibration volume are reachable")
        u = np.array([_halton(i, b) for b in (2, 3, 5)])
        p = lo + u * (hi - lo)
        i += 1
        try:
            kinematics.ik(p)
        except UnreachableError:
            continue
        pts.append(p)
    todo = list(range(n))
    here = pts[0] if first is None else np.asarray(first, float)
    order = []
    while todo:
        j = min(todo, key=lambda k: float(np.linalg.norm(pts[k] - here)))
        order.append(j)
        todo.remove(j)
        here = pts[j]
    return np.array([pts[j] for j in order])


def marker_in_arm(kinematics: ScaraKinematics, q: np.ndarray,
                  offset: tuple[float, float, float]) -> np.ndarray:
    """The marker centre in the arm frame for joints ``q``: the tool point plus the offset
    turned by the tool's yaw ``q1 + q2``."""
    q = np.asarray(q, float)
    yaw = float(q[0] + q[1])
    c, s = np.cos(yaw), np.sin(yaw)
    o = np.asarray(offset, float)
    return kinematics.fk(q) + np.array([c * o[0] - s * o[1], s * o[0] + c * o[1], o[2]])


# --------------------------------------------------------------------------------------
# Results
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class PoseObservation:
    """One pose: the commanded tool point, the measured joints, the marker from the
    kinematics (arm frame) and from the camera (camera frame; None when not found, with
    ``problem`` saying why)."""

    index: int
    tool: np.ndarray
    joints: np.ndarray
    marker_arm: np.ndarray
    marker_camera: np.ndarray | None
    problem: str | None = None


@dataclass(frozen=True, eq=False)
class ExtrinsicResult:
    """The routine's result: the fitted transform, the fit, every pose's observation."""

    transform: Transform
    fit: RigidFit
    observations: tuple[PoseObservation, ...]
    seen: tuple[int, ...]  # indices (into observations) of the poses with a marker
    tolerance: float

    @property
    def rms(self) -> float:
        return self.fit.rms

    @property
    def worst(self) -> float:
        return self.fit.worst

    @property
    def worst_pose(self) -> int:
        """Index (into observations) of the worst pose among those used."""
        return self.seen[self.fit.worst_index]

    @property
    def poses_used(self) -> int:
        return self.fit.n_inliers

    @property
    def outlier_poses(self) -> tuple[int, ...]:
        return tuple(self.seen[i] for i in np.flatnonzero(~self.fit.inliers))

    @property
    def missed_poses(self) -> tuple[int, ...]:
        return tuple(o.index for o in self.observations if o.marker_camera is None)

    @property
    def accepted(self) -> bool:
        return self.rms <= self.tolerance

    def calibration(self, devices: Devices, config: Config,
                    date: str | None = None) -> Calibration:
        """The calibration file's content for this result."""
        k = devices.camera.intrinsics
        c = config.calibration
        source = "sim" if devices.simulated else (
            "realsense" if "realsense" in type(devices.camera).__name__.lower() else "config")
        when = date or dt.datetime.now(dt.UTC).replace(microsecond=0).isoformat()
        return Calibration(
            intrinsics=k,
            intrinsics_source=source,
            camera_to_arm=self.transform,
            measurement=Measurement(when, backend=devices.name, poses=len(self.observations),
                                    poses_used=self.poses_used,
                                    marker_diameter=c.marker_diameter,
                                    marker_offset=tuple(c.marker_offset)),  # type: ignore
            residuals=Residuals(self.rms, self.worst, self.worst_pose, self.tolerance),
        )


@dataclass(frozen=True, eq=False)
class CheckResult:
    """``run_check``: per pose, the marker where the kinematics put it (``expected``),
    where the camera and the transform put it (``measured``, NaN when not found) and the
    distance between them (``errors``, NaN when not found)."""

    observations: tuple[PoseObservation, ...]
    expected: np.ndarray
    measured: np.ndarray
    errors: np.ndarray
    tolerance: float

    @property
    def found(self) -> int:
        return int(np.count_nonzero(np.isfinite(self.errors)))

    @property
    def rms(self) -> float:
        e = self.errors[np.isfinite(self.errors)]
        return float(np.sqrt(np.mean(e * e))) if len(e) else float("nan")

    @property
    def worst(self) -> float:
        e = self.errors[np.isfinite(self.errors)]
        return float(e.max()) if len(e) else float("nan")

    @property
    def passed(self) -> bool:
        return self.found >= max(1, len(self.errors) // 2) and self.rms <= self.tolerance


# --------------------------------------------------------------------------------------
# The routine
# --------------------------------------------------------------------------------------


class _Mover:
    """Straight jerk-limited moves of the tool point, as the harvest cycle makes them."""

    def __init__(self, devices: Devices, config: Config) -> None:
        self.devices = devices
        self.kin = ScaraKinematics.from_config(config.arm)
        self.planner = TrajectoryPlanner.from_config(config.motion, self.kin)
        self.executor = TrajectoryExecutor(devices.arm, config.motion, clock=devices.clock,
                                           sleep=devices.sleep)

    def ready(self) -> None:
        arm = self.devices.arm
        state = arm.read_state()
        if state.fault or state.estop:
            raise CalibrationFailed(f"the arm is not ready: {state.fault or 'e-stop engaged'}")
        if not state.enabled:
            arm.enable()
        if not state.homed:
            arm.home()

    def joints(self) -> np.ndarray:
        return np.asarray(self.devices.arm.read_state().position, dtype=float)

    def move_to(self, point: np.ndarray) -> None:
        start = self.kin.fk(self.joints())
        path = np.vstack([start, np.asarray(point, float).reshape(1, 3)])
        if np.linalg.norm(path[1] - path[0]) < 1e-6:
            return
        trajectory = self.planner.plan(path)
        result = self.executor.execute(trajectory)
        if not result.completed:
            raise CalibrationFailed(
                f"the move to {np.round(point, 4).tolist()} stopped: "
                f"{result.source.value} {result.reason or ''}".strip())


def _observe(mover: _Mover, devices: Devices, c: CalibrationConfig, tools: np.ndarray,
             progress: Progress | None, what: str) -> list[PoseObservation]:
    obs: list[PoseObservation] = []
    for i, tool in enumerate(tools):
        mover.move_to(tool)
        devices.sleep(c.settle_s)
        q = mover.joints()
        marker = marker_in_arm(mover.kin, q, c.marker_offset)
        cam: np.ndarray | None = None
        problem = None
        try:
            frame = devices.camera.capture()
            cam = locate_marker(frame, c.marker_diameter, seed=i).centre
        except (MarkerNotFound, HardwareError) as exc:
            problem = f"{type(exc).__name__}: {exc}" if isinstance(exc, HardwareError) \
                else str(exc)
        obs.append(PoseObservation(i, np.asarray(tool, float), q, marker, cam, problem))
        if progress is not None:
            seen = "marker not found: " + problem if problem else (
                "marker at " + ", ".join(f"{1000 * v:.1f}" for v in cam) + " mm (camera)")
            progress(f"{what} pose {i + 1}/{len(tools)}: tool at "
                     + ", ".join(f"{1000 * v:.0f}" for v in tool) + f" mm; {seen}")
    return obs


def run_extrinsics(devices: Devices, config: Config, *, progress: Progress | None = None,
                   poses: np.ndarray | None = None) -> ExtrinsicResult:
    """Run the extrinsic routine (the marker must be mounted); the result, accepted or
    not (see :attr:`ExtrinsicResult.accepted`). ``poses`` overrides the planned tool
    points. Raises :class:`CalibrationFailed` when fewer than 4 poses agree."""
    c = config.calibration
    mover = _Mover(devices, config)
    mover.ready()
    tools = poses if poses is not None else plan_poses(
        mover.kin, c.poses, np.array(c.volume_min), np.array(c.volume_max),
        first=mover.kin.fk(mover.joints()))
    obs = _observe(mover, devices, c, np.asarray(tools, float), progress, "calibration")
    seen = tuple(o.index for o in obs if o.marker_camera is not None)
    if len(seen) < 4:
        raise CalibrationFailed(f"the marker was found in only {len(seen)} of {len(obs)} "
                                "poses (need 4)")
    src = np.array([obs[i].marker_camera for i in seen])
    dst = np.array([obs[i].marker_arm for i in seen])
    try:
        fit = fit_rigid_robust(src, dst, threshold=c.outlier_threshold, min_inliers=4)
    except ValueError as exc:
        raise CalibrationFailed(str(exc)) from None
    return ExtrinsicResult(fit.transform, fit, tuple(obs), seen, c.tolerance)


def run_check(devices: Devices, config: Config, camera_to_arm: Transform, *,
              progress: Progress | None = None, poses: np.ndarray | None = None
              ) -> CheckResult:
    """Move the marker to ``check_poses`` fresh poses and compare the marker position the
    transform gives with the one the kinematics give."""
    c = config.calibration
    mover = _Mover(devices, config)
    mover.ready()
    tools = poses if poses is not None else plan_poses(
        mover.kin, c.check_poses, np.array(c.volume_min), np.array(c.volume_max),
        start=1000, first=mover.kin.fk(mover.joints()))
    obs = _observe(mover, devices, c, np.asarray(tools, float), progress, "check")
    expected = np.array([o.marker_arm for o in obs])
    measured = np.array([camera_to_arm.apply(o.marker_camera) if o.marker_camera is not None
                         else np.full(3, np.nan) for o in obs])
    errors = np.linalg.norm(measured - expected, axis=1)
    return CheckResult(tuple(obs), expected, measured, errors, c.tolerance)
