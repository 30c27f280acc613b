"""``harvester calibrate extrinsics|check``: the guided camera-to-arm calibration.

    harvester calibrate extrinsics [--backend sim] [--seed N] [--cultivar C] [--out FILE]
    harvester calibrate check [--calibration FILE] [--backend sim] [--seed N]

Progress goes to stderr, the result to stdout. ``extrinsics`` writes the calibration file
only when the residual RMS is within ``[calibration] tolerance`` (exit status 1
otherwise); ``check`` exits 1 when the RMS of the fresh poses exceeds it. On the ``sim``
backend the marker is mounted on the simulated gripper first (``SimRobot.mount_marker``);
on a real robot the operator mounts it before starting.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable

import numpy as np

from harvester.app.cli.options import add_config, add_cultivar, add_seed, output_file
from harvester.app.progress import Progress
from harvester.config import Config
from harvester.errors import DataError
from harvester.hardware import Devices


def _progress(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def _pose_bar(poses: int, desc: str) -> tuple[Progress, Callable[[str], None]]:
    """A progress bar over the routine's ``poses``, and the routine's ``progress``
    callback (one line per pose, shown above the bar)."""
    bar = Progress(poses, desc, "poses")

    def pose_done(text: str) -> None:
        bar.write(text)
        bar.update()

    return bar, pose_done


def _devices(args: argparse.Namespace, config: Config) -> Devices:
    from harvester.app.compose import load_backend

    name = args.backend or config.backend.name
    options: dict[str, object] = {"seed": args.seed, "cultivar": args.cultivar}
    if getattr(args, "port", None):
        options["port"] = args.port
    devices = load_backend(name)(config, **options)
    if devices.simulator is not None:  # the simulator: put the marker in the gripper
        c = config.calibration
        devices.simulator.mount_marker(c.marker_diameter, c.marker_offset)
        _progress(f"simulated marker mounted: {1000 * c.marker_diameter:.0f} mm ball at "
                  f"{[round(1000 * v) for v in c.marker_offset]} mm from the tool point")
    return devices


def _mm(v: np.ndarray) -> str:
    return "(" + ", ".join(f"{1000 * x:7.1f}" for x in v) + ")"


def _extrinsics(args: argparse.Namespace, config: Config) -> int:
    from calibration.files import save_calibration
    from calibration.fit import rotation_angle
    from calibration.routine import CalibrationFailed, run_extrinsics

    out = output_file(args.out)  # before the arm moves through its poses
    devices = _devices(args, config)
    bar, pose_done = _pose_bar(config.calibration.poses, "calibrate")
    try:
        with bar:
            result = run_extrinsics(devices, config, progress=pose_done)
        cal = result.calibration(devices, config)
    except CalibrationFailed as exc:
        print(f"harvester: calibration failed: {exc}", file=sys.stderr)
        return 1
    finally:
        devices.close()
    t = result.transform
    print(f"camera-to-arm from {result.poses_used} of {len(result.observations)} poses "
          f"(missed: {list(result.missed_poses)}, outliers: {list(result.outlier_poses)})")
    print("  rotation    " + "\n              ".join(
        " ".join(f"{x:+.6f}" for x in row) for row in t.rotation))
    print(f"  translation {_mm(t.translation)} mm")
    print(f"  residual RMS {1000 * result.rms:.3f} mm, worst {1000 * result.worst:.3f} mm "
          f"(pose {result.worst_pose + 1}); tolerance {1000 * result.tolerance:.2f} mm")
    if devices.simulator is not None:
        true = devices.simulator.camera_to_arm
        err = np.linalg.norm(t.translation - true.translation)
        ang = np.degrees(rotation_angle(t.rotation.T @ true.rotation))
        print(f"  against the simulator's true transform: {1000 * err:.3f} mm, {ang:.4f} deg")
    if not result.accepted:
        print(f"not saved: the residual RMS {1000 * result.rms:.3f} mm exceeds the tolerance "
              f"{1000 * result.tolerance:.2f} mm", file=sys.stderr)
        return 1
    try:
        path = save_calibration(cal, out)
    except OSError as exc:
        raise DataError(f"--out {out}: cannot write the calibration: "
                        f"{exc.strerror or exc}") from None
    print(f"written: {path}  (use it with camera.calibration_file = \"{path}\")")
    return 0


def _check(args: argparse.Namespace, config: Config) -> int:
    from calibration.files import check_intrinsics, load_calibration
    from calibration.routine import CalibrationFailed, run_check

    path = args.calibration or config.camera.calibration_file
    devices = _devices(args, config)
    try:
        if path:
            cal = load_calibration(path)
            check_intrinsics(cal, devices.camera.intrinsics, path)
            transform, what = cal.camera_to_arm, path
        else:
            transform, what = devices.camera_to_arm, f"the {devices.name} backend's own"
        _progress(f"checking the camera-to-arm transform of {what}")
        bar, pose_done = _pose_bar(config.calibration.check_poses, "check")
        with bar:
            result = run_check(devices, config, transform, progress=pose_done)
    except CalibrationFailed as exc:
        print(f"harvester: calibration check failed: {exc}", file=sys.stderr)
        return 1
    finally:
        devices.close()
    print(f"check of {what} at {len(result.errors)} fresh poses (arm frame, mm):")
    print("  pose  expected (kinematics)        measured (camera)             error")
    for i, (e, m, err) in enumerate(zip(result.expected, result.measured, result.errors,
                                        strict=True)):
        shown = f"{_mm(m)}  {1000 * err:6.2f}" if np.isfinite(err) else "marker not found"
        print(f"  {i + 1:4d}  {_mm(e)}  {shown}")
    verdict = "PASS" if result.passed else "FAIL"
    print(f"RMS {1000 * result.rms:.2f} mm, worst {1000 * result.worst:.2f} mm, "
          f"{result.found}/{len(result.errors)} found; tolerance "
          f"{1000 * result.tolerance:.2f} mm: {verdict}")
    return 0 if result.passed else 1


def add_subcommands(sub: argparse._SubParsersAction) -> None:
    """Add ``calibrate`` (``extrinsics``, ``check``) to the ``harvester`` parser."""
    p = sub.add_parser("calibrate", help="camera-to-arm calibration with a ball marker")
    cal_sub = p.add_subparsers(dest="calibrate_command", required=True, metavar="ACTION")

    def common(q: argparse.ArgumentParser) -> None:
        add_config(q)
        q.add_argument("--backend", help="hardware backend (default: backend.name, 'sim')")
        add_seed(q)
        add_cultivar(q)
        q.add_argument("--port", metavar="PATH", help="serial backend: the arm's port")

    p_ext = cal_sub.add_parser(
        "extrinsics", help="move the marker through poses, fit and write the calibration file")
    common(p_ext)
    p_ext.add_argument("--out", default="calibration.toml", metavar="FILE",
                       help="calibration file to write (default: calibration.toml)")
    p_ext.set_defaults(func=_extrinsics)

    p_chk = cal_sub.add_parser(
        "check", help="compare predicted and measured marker positions at fresh poses")
    common(p_chk)
    p_chk.add_argument("--calibration", metavar="FILE",
                       help="calibration file (default: camera.calibration_file, else the "
                       "backend's own transform)")
    p_chk.set_defaults(func=_check)
