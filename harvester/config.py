"""Typed, frozen configuration with the paper's defaults, loaded from TOML.

Every section is a frozen dataclass; every field carries its unit, its bounds and a short
description in its metadata. :func:`load_config` merges a TOML file over the defaults and
rejects an unknown section or key, a wrong type or an out-of-range value with one
:class:`ConfigError` naming the file, the key and the problem.

Units are SI throughout (metres, seconds, radians); the paper's millimetres are converted
here once, in the defaults.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import os
import stat
import sys
import tomllib
import types
import typing
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from harvester.errors import ConfigError  # its home is harvester.errors; re-exported here


def _field(
    default: Any,
    doc: str,
    *,
    unit: str = "",
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    lt: float | None = None,
    choices: tuple[str, ...] | None = None,
) -> Any:
    """A dataclass field with documentation, unit and bounds (checked on every element)."""
    meta = {"doc": doc, "unit": unit, "ge": ge, "gt": gt, "le": le, "lt": lt, "choices": choices}
    return field(default=default, metadata=meta)


# --------------------------------------------------------------------------------------
# Sections
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SeparationParams:
    """Parameters of the obstacle-separation policies (paper secs. 2.2 to 2.4)."""

    t_h: int = _field(4, "free-group size at or above which a single push is used", ge=1, le=8)
    r: float = _field(0.050, "norm of the bottom-push direction D", unit="m", gt=0, le=0.2)
    a_h: float = _field(0.020, "amplitude of the horizontal zig-zag", unit="m", ge=0, le=0.1)
    n_hp: int = _field(5, "number of horizontal zig-zag vertices", ge=1, le=50)
    a_u: float = _field(0.005, "amplitude of the upward zig-zag", unit="m", ge=0, le=0.05)
    n_up: int = _field(5, "intermediate heights of the upward zig-zag per layer", ge=1, le=50)
    l: float = _field(0.050, "drag distance (norm of D_drag)", unit="m", gt=0, le=0.2)  # noqa: E741
    dz: float = _field(
        0.005, "rise during the drag step and again during the push-back", unit="m", ge=0, le=0.1
    )
    swallow_rise: float = _field(
        0.008,
        "cutting height: how far above the target's top the open fingertips are when the "
        "fingers close (a drag climbs its last 2 dz, so with a drag at least 2 dz); the "
        "cutter, 6 mm below them, then cuts the peduncle just above the calyx (about 2 mm "
        "above the measured top, leaving the short stalk a punnet wants), and the upper "
        "finger plates stay below most of the neighbours hanging above the target. Not "
        "from the paper, which gives no cutting height; 20 mm (the earlier default, the "
        "simulator's calibration: --validate) caught those neighbours",
        unit="m",
        ge=0,
        le=0.1,
    )
    push_depth: float = _field(
        0.1,
        "how far below the target's bottom the fingertips push in layer 4, as a fraction "
        "of the target height: just below it, so the finger walls (not the open mouth, "
        "which would scoop the obstacles up) sweep layer 4 (paper sec. 3.3.3)",
        ge=0,
        le=2.0,
    )
    drag_opening: float = _field(
        0.0,
        "finger opening (fraction) the fingers close to before the in-hand drag and hold "
        "through it and the push-back: 0 closes them on the peduncle, so the drag pulls the "
        "berry by its stem with the cup shut over it (nothing above can come in) and pulls "
        "it out from a body the fingers stopped on; they close fully again for the cut. "
        "0.3 (the earlier default, the simulator's calibration) left the upper obstacles a "
        "way in (docs/effectiveness.md)",
        ge=0,
        le=1.0,
    )
    approach_clearance: float = _field(
        0.020, "entry height below the bottom of layer 4", unit="m", ge=0, le=0.3
    )


@dataclass(frozen=True)
class RoiConfig:
    """Region-of-interest occupancy thresholds (paper sec. 2.1, DESIGN.md sec. 4)."""

    thresholds: tuple[int, int, int, int] = _field(
        (200, 100, 100, 300), "points needed to occupy a block, layers 1 to 4", ge=1
    )
    reference_resolution: tuple[int, int] = _field(
        (1280, 720), "frame size the thresholds are given for", unit="px", ge=1
    )
    scale_with_resolution: bool = _field(
        False,
        "scale thresholds by (frame pixels / reference pixels); off = the paper's counts",
    )


@dataclass(frozen=True)
class ArmConfig:
    """SCARA-like arm: two rotary joints in the horizontal plane, one vertical linear axis.

    Joint vector ``q = (q1 [rad], q2 [rad], q3 [m])``. Joint 1 turns link 1 about the vertical
    axis through the arm-frame origin (``q1 = 0`` points along ``+x``, positive
    counter-clockwise seen from above); joint 2 turns link 2 relative to link 1; joint 3 is
    the vertical stroke. The tool point is at height ``z = q3 + tool_z_offset`` (the default
    offset is 0, so ``z = q3``). Elbow ``"right"`` means ``q2 > 0``: seen from above, the
    elbow lies to the right of the line from joint 1 to the tool (a right arm); ``"left"``
    means ``q2 < 0``.
    """

    l1: float = _field(0.30, "length of link 1 (joint 1 to joint 2)", unit="m", gt=0, le=2.0)
    l2: float = _field(0.25, "length of link 2 (joint 2 to the tool axis)", unit="m", gt=0, le=2.0)
    joint_min: tuple[float, float, float] = _field(
        (-2.70, -2.60, 0.0), "lower joint limits (q1, q2, q3)", unit="rad, rad, m"
    )
    joint_max: tuple[float, float, float] = _field(
        (2.70, 2.60, 0.45),
        "upper joint limits (q1, q2, q3); q3 spans the vertical stroke",
        unit="rad, rad, m",
    )
    tool_z_offset: float = _field(
        0.0, "tool point height minus q3 (z = q3 + tool_z_offset)", unit="m", ge=-2.0, le=2.0
    )
    elbow: str = _field("right", "preferred elbow side", choices=("left", "right"))
    singularity_margin: float = _field(
        0.02,
        "smallest |sin(q2)| allowed (keeps clear of the straight-arm singularity)",
        ge=0,
        lt=1,
    )
    home: tuple[float, float, float] = _field(
        (0.0, 1.2, 0.05), "home / park joint position", unit="rad, rad, m"
    )

    def _cross_check(self) -> Iterator[tuple[str, str]]:
        for i in range(3):
            if not self.joint_min[i] < self.joint_max[i]:
                yield "joint_min", f"element {i} must be below joint_max[{i}]"
            if not self.joint_min[i] <= self.home[i] <= self.joint_max[i]:
                yield "home", f"element {i} is outside the joint limits"
        if self.joint_max[0] - self.joint_min[0] > 2 * math.pi:
            yield "joint_max", "the range of joint 1 must not exceed 2*pi (one turn)"
        if self.joint_min[1] < -math.pi or self.joint_max[1] > math.pi:
            yield "joint_min", "joint 2 limits must lie within [-pi, pi]"


@dataclass(frozen=True)
class MotionConfig:
    """Jerk-limited motion: joint and Cartesian limits, control rate, corner blending.

    The Cartesian limits bound the tool point's speed, the norm of its acceleration and the
    norm of its jerk on every straight-line move: inside the canopy (every separation
    motion, the rise to a target's entry point, the way down after a pick). Travel below
    the plants and to the punnet is joint-interpolated (``harvester.motion.joint_move``):
    there only the joint limits, the drives', bind. ``blend_tolerance`` 0 stops at every
    corner between non-collinear path segments (every waypoint is passed exactly); a
    positive value lets consecutive segments
    overlap in time so the tool rounds the corner, passing within that distance of the
    waypoint (see ``harvester.motion.trajectory``).
    """

    control_rate_hz: float = _field(250.0, "setpoint streaming rate", unit="Hz", gt=0, le=10000)
    max_joint_velocity: tuple[float, float, float] = _field(
        (2.0, 2.5, 0.30), "joint velocity limits", unit="rad/s, rad/s, m/s", gt=0
    )
    max_joint_acceleration: tuple[float, float, float] = _field(
        (8.0, 10.0, 2.0), "joint acceleration limits", unit="rad/s^2, rad/s^2, m/s^2", gt=0
    )
    max_joint_jerk: tuple[float, float, float] = _field(
        (60.0, 80.0, 20.0), "joint jerk limits", unit="rad/s^3, rad/s^3, m/s^3", gt=0
    )
    max_cartesian_velocity: float = _field(0.50, "tool speed limit", unit="m/s", gt=0)
    max_cartesian_acceleration: float = _field(
        3.0, "tool acceleration limit (norm)", unit="m/s^2", gt=0
    )
    max_cartesian_jerk: float = _field(30.0, "tool jerk limit (norm)", unit="m/s^3", gt=0)
    blend_tolerance: float = _field(
        0.001,
        "corner blending radius: how far the tool may pass from a corner waypoint; "
        "0 stops at every corner",
        unit="m",
        ge=0,
        le=0.05,
    )
    limit_margin: float = _field(
        0.98,
        "fraction of every velocity, acceleration and jerk limit the planner plans to "
        "(headroom for what dense sampling cannot see)",
        gt=0.5,
        le=1.0,
    )
    start_tolerance: float = _field(
        0.002,
        "largest difference per joint between the measured position and the start of "
        "a trajectory the executor accepts",
        unit="rad or m",
        gt=0,
        le=0.1,
    )


@dataclass(frozen=True)
class GripperConfig:
    """Gripper timing and the sensor checks that abort an attempt."""

    open_time_s: float = _field(0.4, "time to open the fingers fully", unit="s", gt=0, le=10)
    close_time_s: float = _field(0.4, "time to close the fingers fully", unit="s", gt=0, le=10)
    cut_time_s: float = _field(0.3, "time for a cut", unit="s", gt=0, le=10)
    max_berry_offset: float = _field(
        0.012, "largest lateral berry offset inside the gripper before aborting", unit="m", gt=0
    )
    closed_tolerance: float = _field(
        0.05, "finger opening fraction still counted as fully closed", ge=0, le=1
    )
    stall_window_s: float = _field(
        0.15,
        "closing fingers that started to move and then moved less than stall_delta in this "
        "long have stopped on something: fingers_not_closed at once, without waiting out "
        "harvest.sensor_timeout_s; 0 waits it out",
        unit="s",
        ge=0,
        le=10,
    )
    stall_delta: float = _field(
        0.01, "finger opening fraction a closing finger must cover in stall_window_s",
        gt=0, le=1,
    )
    ir_height: float = _field(
        0.040,
        "height of the gripper's IR sensors below the tool point (the open fingertips): "
        "they see a berry whose body spans that height",
        unit="m",
        ge=0,
        le=0.2,
    )
    store_capacity: int = _field(
        5,
        "berries the gripper's internal store takes: each cut berry is stored and the arm "
        "goes to the punnet only when the store is full or the section is done; 0 (a "
        "gripper without a store): to the punnet after every pick",
        ge=0,
        le=15,
    )


@dataclass(frozen=True)
class CameraConfig:
    """RGB-D camera (defaults: an Intel RealSense D435 colour stream at 1280x720)."""

    width: int = _field(1280, "image width", unit="px", ge=1)
    height: int = _field(720, "image height", unit="px", ge=1)
    fx: float = _field(915.0, "focal length x", unit="px", gt=0)
    fy: float = _field(915.0, "focal length y", unit="px", gt=0)
    cx: float = _field(640.0, "principal point x", unit="px")
    cy: float = _field(360.0, "principal point y", unit="px")
    min_depth: float = _field(0.10, "nearest valid depth", unit="m", gt=0)
    max_depth: float = _field(2.0, "farthest valid depth", unit="m", gt=0)
    calibration_file: str = _field(
        "",
        "calibration file (harvester calibrate extrinsics) whose camera-to-arm transform the "
        "controller uses; empty: the backend's own (nominal mount, or the simulator's)",
    )

    def _cross_check(self) -> Iterator[tuple[str, str]]:
        if not self.min_depth < self.max_depth:
            yield "min_depth", "must be below max_depth"


@dataclass(frozen=True)
class CalibrationConfig:
    """The extrinsic calibration routine (``harvester calibrate``): a ball marker held by
    the gripper is moved through poses in a box of tool points in front of the plants."""

    marker_diameter: float = _field(0.040, "marker ball diameter", unit="m", gt=0, lt=0.5)
    marker_offset: tuple[float, float, float] = _field(
        (0.0, 0.0, 0.08),
        "marker centre relative to the tool point (tool frame: z up, x/y turn with the yaw)",
        unit="m",
        ge=-0.5,
        le=0.5,
    )
    poses: int = _field(16, "poses of the extrinsic routine", ge=4, le=200)
    check_poses: int = _field(5, "fresh poses of 'calibrate check'", ge=1, le=200)
    volume_min: tuple[float, float, float] = _field(
        (-0.12, 0.20, 0.10), "lowest corner of the box of tool points visited", unit="m"
    )
    volume_max: tuple[float, float, float] = _field(
        (0.12, 0.32, 0.22), "highest corner of the box of tool points visited", unit="m"
    )
    tolerance: float = _field(
        0.002, "largest residual RMS a calibration may have to be saved or pass a check",
        unit="m", gt=0, le=0.1,
    )
    outlier_threshold: float = _field(
        0.005, "a pose whose residual exceeds this is an outlier, left out of the fit",
        unit="m", gt=0, le=0.1,
    )
    settle_s: float = _field(
        0.3, "wait after each move before the frame is taken", unit="s", ge=0, le=10
    )

    def _cross_check(self) -> Iterator[tuple[str, str]]:
        for i in range(3):
            if not self.volume_min[i] < self.volume_max[i]:
                yield "volume_min", f"element {i} must be below volume_max[{i}]"


@dataclass(frozen=True)
class PerceptionConfig:
    """Background removal (PCL packed HSI, inclusive limits), ripe-berry detection and
    target localisation (paper sec. 3.1)."""

    background_hsi_min: tuple[int, int, int] = _field(
        (-128, 10, 24), "kept colours: lowest (hue, saturation, intensity); drops silver and black"
    )
    background_hsi_max: tuple[int, int, int] = _field(
        (127, 255, 255), "kept colours: highest (hue, saturation, intensity)"
    )
    ripe_hsi_min: tuple[int, int, int] = _field(
        (-18, 90, 22), "ripe red: lowest (hue, saturation, intensity)"
    )
    ripe_hsi_max: tuple[int, int, int] = _field(
        (10, 255, 255), "ripe red: highest (hue, saturation, intensity)"
    )
    min_area_px: int = _field(350, "smallest berry mask", unit="px", ge=1)
    split_touching: bool = _field(True, "split touching berries at their distance ridge")
    depth_jump: float = _field(
        0.015,
        "a depth step this large between neighbouring pixels separates berries",
        unit="m",
        ge=0,
    )
    mask_erode_px: int = _field(
        2, "mask erosion before localising (drops flying pixels at edges)", unit="px", ge=0, le=20
    )
    detector: str = _field(
        "colour",
        "detector implementation: 'colour' (HSI thresholds) or 'learned' (the torch instance "
        "segmenter, harvester train-detector)",
        choices=("colour", "learned"),
    )
    detector_weights: str = _field(
        "", "learned detector: weights file; empty: the weights shipped in the package"
    )
    detector_device: str = _field(
        "auto", "learned detector: where it runs ('auto': CUDA when available)",
        choices=("auto", "cpu", "cuda"),
    )

    def _cross_check(self) -> Iterator[tuple[str, str]]:
        for name, lo, hi in (
            ("background_hsi", self.background_hsi_min, self.background_hsi_max),
            ("ripe_hsi", self.ripe_hsi_min, self.ripe_hsi_max),
        ):
            for k, (a, b) in enumerate(zip(lo, hi, strict=True)):
                limits = (-128, 127) if k == 0 else (0, 255)
                for v in (a, b):
                    if not limits[0] <= v <= limits[1]:
                        yield f"{name}_min", f"element {k} must lie in {list(limits)} (got {v})"


@dataclass(frozen=True)
class HarvestConfig:
    """The harvest cycle: target choice, closed-loop alignment, delivery."""

    align_tolerance: float = _field(
        0.003, "re-localised target within this of the last estimate: aligned", unit="m", gt=0
    )
    align_max_iterations: int = _field(
        6,
        "re-localisations before giving up (a swinging berry settles with time: with the "
        "travel that rises on the way each is quicker, so 6, was 4)",
        ge=1,
        le=20,
    )
    match_radius: float = _field(
        0.030, "a re-detected berry this close to the estimate is the same berry", unit="m", gt=0
    )
    attempted_radius: float = _field(
        0.015, "a berry this close to an earlier attempt is not tried again", unit="m", gt=0
    )
    punnet: tuple[float, float, float] = _field(
        (0.35, 0.05, 0.10), "where ripe berries are delivered (arm frame)", unit="m"
    )
    safe_z: float = _field(
        0.08,
        "lowest travel height for moves between targets (and the travel height when "
        "travel_from_detections is off)",
        unit="m",
        ge=0,
    )
    travel_from_detections: bool = _field(
        True,
        "travel between targets just below the section's berries: travel_clearance below "
        "the lowest entry point of the targets detected (each below its target's bottom "
        "RoI layer), never below safe_z; off: always at safe_z",
    )
    travel_clearance: float = _field(
        0.02, "travel height below the lowest entry point of the detected targets", unit="m",
        ge=0, le=0.5,
    )
    rise_on_the_way: bool = _field(
        True,
        "the joint-interpolated travel to a target ends at its entry point, rising on the "
        "way, where that stays below every detected target's bottom RoI layer (by 5 mm): "
        "no stop below the entry point and no separate straight rise",
    )
    presence_check: str = _field(
        "when_visible",
        "where the IR sensors must see the berry (at the end of the central stage and "
        "before the cut; not seen: berry_not_entered, berry_lost): 'always', or "
        "'when_visible', only where the sensors (gripper.ir_height below the fingertips) "
        "lie sensed_margin inside the berry's measured box. A berry swallowed low, or "
        "short, spans no sensor: it is then taken on the camera's word (the fingers still "
        "check for anything caught between them)",
        choices=("always", "when_visible"),
    )
    sensed_margin: float = _field(
        0.005,
        "presence_check 'when_visible': how far inside the berry's measured box the IR "
        "sensors must be for it to be checked",
        unit="m", ge=0, le=0.05,
    )
    order: str = _field(
        "lowest",
        "which candidate is picked next: 'lowest' (the lowest box bottom: the lowest berries "
        "are the obstacles below the others) or 'easiest' (the fewest separation stages "
        "with obstacles first, in the order of the stages' failure rates: a bottom-layer "
        "obstacle, then central ones, then a drag; the lowest first among equals)",
        choices=("lowest", "easiest"),
    )
    replan_after_push: bool = _field(
        False,
        "after a bottom push, plan the central and top stages anew from the re-alignment "
        "frame (the obstacles the push moved) even when the target itself moved less than "
        "align_tolerance; off: only when it moved more",
    )
    close_recoveries: int = _field(
        0,
        "when the fingers stop short of closed before the cut (something caught between "
        "them): how many times to open, step down recovery_drop, rise back and close again "
        "before giving up (fingers_not_closed); each try is recorded",
        ge=0, le=5,
    )
    recovery_drop: float = _field(
        0.020,
        "close_recoveries: how far the open gripper steps down before it rises back to "
        "close again",
        unit="m", ge=0.0, le=0.1,
    )
    release_before_descent: str = _field(
        "when_obstacles",
        "with a berry store: after the cut, wait at the cut until the berry is in the "
        "store and open the fingers there (to release_opening) before going down, so "
        "that a neighbour caught in the cup with the target is let go instead of pulled "
        "down with the gripper: 'always', 'when_obstacles' (only where the target's RoI "
        "had obstacles in its bottom or central layers, what the rising cup scoops up; "
        "about 0.1 fewer damaged per attempt for 0.1-0.2 s per pick, docs/effectiveness.md "
        "round 6), or 'never' (straight down at once, the fingers opening on the way once "
        "the tool is below the target's entry point)",
        choices=("never", "when_obstacles", "always"),
    )
    release_opening: float = _field(
        0.25,
        "release_before_descent: how far [opening fraction] the fingers open at the cut "
        "before the gripper goes down (they go on opening on the way)",
        ge=0.05, le=1.0,
    )
    max_attempts: int = _field(50, "attempts per plant section at most", ge=1)
    sensor_timeout_s: float = _field(
        1.5, "longest wait for fingers or cutter to report done", unit="s", gt=0
    )


@dataclass(frozen=True)
class BackendConfig:
    """Which hardware backend the composition root builds (entry point group
    ``harvester.backends``)."""

    name: str = _field("sim", "backend name, e.g. 'sim' or 'serial'")
    port: str = _field("", "serial device path or pyserial URL (serial backend)")


@dataclass(frozen=True)
class SerialConfig:
    """The serial backend: the arm's and the gripper's controllers on serial ports (wire
    protocol in ``docs/protocol.md``) and the RealSense camera."""

    arm_port: str = _field("", "arm controller's device path or pyserial URL (empty: backend.port)")
    gripper_port: str = _field(
        "", "gripper controller's device path or pyserial URL (empty: the arm's port)"
    )
    baudrate: int = _field(1_000_000, "line speed", unit="baud", ge=1200, le=20_000_000)
    heartbeat_timeout: float = _field(
        0.25,
        "host silence after which the firmware stops the arm (sent in HELLO)",
        unit="s",
        ge=0.1,
        le=60,
    )
    command_timeout: float = _field(
        1.0, "longest wait for the reply to a short command", unit="s", gt=0, le=60
    )
    connect_timeout: float = _field(
        2.0, "longest wait for the first telemetry after opening a port", unit="s", gt=0, le=60
    )
    camera_serial: str = _field("", "RealSense serial number (empty: the first camera found)")
    camera_position: tuple[float, float, float] = _field(
        (0.0, -0.05, 0.15), "camera position in the arm frame (nominal mount)", unit="m"
    )
    camera_pitch: float = _field(
        math.radians(20.0),
        "camera pitch up from the horizontal, looking along +y (nominal mount)",
        unit="rad",
        ge=-math.pi / 2,
        le=math.pi / 2,
    )


@dataclass(frozen=True)
class LoggingConfig:
    """Structured logs: JSON for the daemon, readable in a terminal."""

    level: str = _field("info", "log level", choices=("debug", "info", "warning", "error"))
    format: str = _field(
        "auto",
        "'json', 'console', or 'auto' (console on a terminal)",
        choices=("auto", "json", "console"),
    )


def _is_loopback_endpoint(endpoint: str) -> bool:
    """True for a Zenoh endpoint ``proto/host:port`` whose host is a loopback address
    (127.0.0.0/8, ``[::1]``, ``localhost``)."""
    import ipaddress

    _, _, address = endpoint.partition("/")
    host = address.rpartition(":")[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@dataclass(frozen=True)
class RosConfig:
    """The ROS 2 bridge over Zenoh (``--ros``) and the MCAP recorder (``--record``); see
    ``harvester/app/ros/``. Key expressions and types are those of rmw_zenoh (ROS 2 Jazzy)."""

    listen: str = _field(
        "tcp/127.0.0.1:7448",
        "Zenoh endpoint the bridge listens on (a zenoh router or rmw_zenoh peer connects "
        "here); loopback unless allow_remote",
    )
    connect: tuple[str, ...] = _field(
        (), "Zenoh endpoints the bridge connects to (e.g. a local rmw_zenohd router, "
        "tcp/127.0.0.1:7447); none by default"
    )
    allow_remote: bool = _field(
        False, "allow a listen endpoint that is not a loopback address (a network listener)"
    )
    domain_id: int = _field(0, "ROS domain id (the first chunk of every key)", ge=0, le=232)
    namespace: str = _field(
        "", "ROS namespace of the topics and prefix of the frame ids (empty: none)"
    )
    joint_state_rate_hz: float = _field(
        50.0, "JointState and tool TF publication rate (decimated from the control rate)",
        unit="Hz", gt=0, le=10000,
    )
    diagnostics_rate_hz: float = _field(
        1.0, "DiagnosticArray rate (and at every state entry)", unit="Hz", gt=0, le=100
    )
    queue_size: int = _field(
        256, "joint states waiting for the publisher thread at most (more are dropped and "
        "counted; events never are)", ge=1, le=100000,
    )
    control_token_file: str = _field(
        "",
        "file holding the secret a control query must carry (mode 0600, written at start); "
        "empty: ros-control.token beside the control socket",
    )
    record_images: bool = _field(True, "the recorder writes the camera images and CameraInfo")
    record_cloud_points: int = _field(
        60000, "points at most in each target's recorded point cloud", ge=1
    )

    def _cross_check(self) -> Iterator[tuple[str, str]]:
        if self.namespace and not all(
            part.isidentifier() for part in self.namespace.strip("/").split("/")
        ):
            yield "namespace", f"must be ROS name tokens separated by '/' (got {self.namespace!r})"
        for key, endpoints in (("listen", (self.listen,)), ("connect", self.connect)):
            for ep in endpoints:
                proto, _, addr = ep.partition("/")
                if proto not in ("tcp", "udp", "tls", "quic") or ":" not in addr:
                    yield key, f"expected an endpoint like tcp/127.0.0.1:7448 (got {ep!r})"
        if not self.allow_remote and not _is_loopback_endpoint(self.listen):
            yield "listen", (f"{self.listen!r} is not a loopback address; set "
                             "ros.allow_remote = true to listen on a network")


def _endpoint_problem(endpoint: str) -> str | None:
    """Why ``endpoint`` is not a Zenoh endpoint ``proto/host:port`` (``None``: it is)."""
    proto, _, addr = endpoint.partition("/")
    if proto not in ("tcp", "udp", "tls", "quic") or ":" not in addr:
        return f"expected an endpoint like tcp/127.0.0.1:7449 (got {endpoint!r})"
    return None


#: The coordinator's default clearance [m] (``harvester.app.coordinator.core.Rules``'s;
#: a test keeps the two equal: this layer may not import the app's).
DEFAULT_CLEARANCE_M = 0.25


@dataclass(frozen=True)
class CoordinatorConfig:
    """Two arms over one row (issue #20, part 3): this daemon as one arm asking a
    ``harvester coordinator`` for its targets over Zenoh, and that coordinator's own
    settings; see ``harvester/app/coordinator/``."""

    enabled: bool = _field(
        False, "harvester daemon asks the coordinator at endpoint for every target"
    )
    arm: int = _field(0, "this arm's index on the row (0, 1, ...; unique per arm)", ge=0,
                      le=63)
    base_x: float = _field(
        0.0, "this arm's base along the row in the shared row frame (arm 0's arm frame: "
        "0 for arm 0, e.g. 0.6 for arm 1)", unit="m", ge=-100.0, le=100.0,
    )
    endpoint: str = _field(
        "tcp/127.0.0.1:7449",
        "Zenoh endpoint of the coordinator: it listens there, every arm connects to it; "
        "loopback unless allow_remote",
    )
    allow_remote: bool = _field(
        False, "allow an endpoint that is not a loopback address (arms on other machines)"
    )
    clearance_m: float = _field(
        DEFAULT_CLEARANCE_M, "harvester coordinator: the least distance along the row "
        "between two arms' working intervals", unit="m", ge=0.0, le=10.0,
    )
    prefix: str = _field(
        "harvester/row", "Zenoh key prefix of the coordinator (its key: <prefix>/coordinator)"
    )
    wait_s: float = _field(
        0.5, "an arm told to wait looks again after this long", unit="s", gt=0.0, le=60.0
    )
    max_wait_s: float = _field(
        120.0, "an arm waits at most this long in all in one section, then ends it",
        unit="s", gt=0.0, le=86400.0,
    )

    def _cross_check(self) -> Iterator[tuple[str, str]]:
        problem = _endpoint_problem(self.endpoint)
        if problem:
            yield "endpoint", problem
        elif not self.allow_remote and not _is_loopback_endpoint(self.endpoint):
            yield "endpoint", (f"{self.endpoint!r} is not a loopback address; set "
                               "coordinator.allow_remote = true to use a network")
        chunks = self.prefix.split("/")
        if not self.prefix or any(not c or set(c) & set("*$?#") for c in chunks):
            yield "prefix", ("expected a Zenoh key prefix of non-empty chunks without "
                             f"wildcards, e.g. harvester/row (got {self.prefix!r})")


@dataclass(frozen=True)
class Config:
    """The whole effective configuration."""

    separation: SeparationParams = field(default_factory=SeparationParams)
    roi: RoiConfig = field(default_factory=RoiConfig)
    arm: ArmConfig = field(default_factory=ArmConfig)
    motion: MotionConfig = field(default_factory=MotionConfig)
    gripper: GripperConfig = field(default_factory=GripperConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)
    perception: PerceptionConfig = field(default_factory=PerceptionConfig)
    harvest: HarvestConfig = field(default_factory=HarvestConfig)
    backend: BackendConfig = field(default_factory=BackendConfig)
    serial: SerialConfig = field(default_factory=SerialConfig)
    logging: LoggingConfig = field(default_factory=LoggingConfig)
    ros: RosConfig = field(default_factory=RosConfig)
    coordinator: CoordinatorConfig = field(default_factory=CoordinatorConfig)


# --------------------------------------------------------------------------------------
# Loading and validation
# --------------------------------------------------------------------------------------


#: The largest configuration or calibration file read, bytes (both are a few KiB).
MAX_FILE_BYTES = 1 << 20
#: The deepest nesting of tables and arrays accepted (a calibration file reaches 4).
MAX_DEPTH = 16
#: The largest integer magnitude accepted anywhere in a file (a C ``int64``).
MAX_INT = 2**63 - 1


def _describe(value: Any) -> str:
    return f"{type(value).__name__} {value!r}"


def _out_of_range(value: int) -> str:
    return f"value out of range (an integer of {len(str(abs(value)))} digits)"


def _convert_scalar(kind: type, value: Any) -> Any:
    """Convert a TOML value to ``kind`` or raise ``TypeError`` with the expectation."""
    if kind is bool:
        if isinstance(value, bool):
            return value
        raise TypeError(f"expected a boolean, got {_describe(value)}")
    if kind is int:
        if isinstance(value, int) and not isinstance(value, bool):
            if abs(value) > MAX_INT:
                raise TypeError(_out_of_range(value))
            return value
        raise TypeError(f"expected an integer, got {_describe(value)}")
    if kind is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            if isinstance(value, int) and abs(value) > MAX_INT:
                raise TypeError(_out_of_range(value))
            if not math.isfinite(value):
                raise TypeError(f"expected a finite number, got {value!r}")
            return float(value)
        raise TypeError(f"expected a number, got {_describe(value)}")
    if kind is str:
        if isinstance(value, str):
            return value
        raise TypeError(f"expected a string, got {_describe(value)}")
    raise TypeError(f"unsupported field type {kind!r}")  # pragma: no cover - programming error


def _convert(annotation: Any, value: Any) -> Any:
    origin = typing.get_origin(annotation)
    if origin is tuple:
        args = typing.get_args(annotation)
        if not isinstance(value, (list, tuple)):
            raise TypeError(f"expected an array, got {_describe(value)}")
        if len(args) == 2 and args[1] is Ellipsis:
            kinds = [args[0]] * len(value)
        else:
            kinds = list(args)
            if len(value) != len(kinds):
                raise TypeError(f"expected an array of {len(kinds)} values, got {len(value)}")
        out = []
        for i, (k, v) in enumerate(zip(kinds, value, strict=True)):
            try:
                out.append(_convert_scalar(k, v))
            except TypeError as exc:
                raise TypeError(f"element {i}: {exc}") from None
        return tuple(out)
    if isinstance(annotation, types.UnionType):  # pragma: no cover - not used yet
        raise TypeError("union fields are not supported")
    return _convert_scalar(annotation, value)


def _check_bounds(meta: Mapping[str, Any], value: Any) -> str | None:
    values = value if isinstance(value, tuple) else (value,)
    for i, v in enumerate(values):
        prefix = f"element {i} " if isinstance(value, tuple) else ""
        if meta.get("choices") is not None and v not in meta["choices"]:
            return f"{prefix}must be one of {', '.join(meta['choices'])} (got {v!r})"
        if isinstance(v, str) or isinstance(v, bool):
            continue
        for name, op, text in (
            ("ge", lambda a, b: a >= b, ">="),
            ("gt", lambda a, b: a > b, ">"),
            ("le", lambda a, b: a <= b, "<="),
            ("lt", lambda a, b: a < b, "<"),
        ):
            bound = meta.get(name)
            if bound is not None and not op(v, bound):
                return f"{prefix}must be {text} {bound} (got {v!r})"
    return None


def _unknown(kind: str, key: str, known: list[str]) -> str:
    close = difflib.get_close_matches(key, known, n=1)
    hint = f"; did you mean '{close[0]}'?" if close else f" (known: {', '.join(sorted(known))})"
    return f"unknown {kind}{hint}"


def _build_section(cls: type, data: Mapping[str, Any], section: str, source: str) -> Any:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    values: dict[str, Any] = {}
    for key, raw in data.items():
        dotted = f"{section}.{key}"
        if key not in fields:
            raise ConfigError(source, dotted, _unknown("key", key, list(fields)))
        try:
            value = _convert(hints[key], raw)
        except TypeError as exc:
            raise ConfigError(source, dotted, str(exc)) from None
        problem = _check_bounds(fields[key].metadata, value)
        if problem:
            raise ConfigError(source, dotted, problem)
        values[key] = value
    obj = cls(**values)
    cross = getattr(obj, "_cross_check", None)
    if cross is not None:
        for key, problem in cross():
            raise ConfigError(source, f"{section}.{key}", problem)
    return obj


def config_from_mapping(data: Mapping[str, Any], source: str = "<config>") -> Config:
    """Merge a parsed TOML mapping over the defaults, validating every key."""
    sections = {f.name: f for f in dataclasses.fields(Config)}
    hints = typing.get_type_hints(Config)
    built: dict[str, Any] = {}
    for name, content in data.items():
        if name not in sections:
            raise ConfigError(source, name, _unknown("section", name, list(sections)))
        if not isinstance(content, Mapping):
            raise ConfigError(source, name, f"expected a table [{name}], got {_describe(content)}")
        built[name] = _build_section(hints[name], content, name, source)
    return Config(**built)


def load_config(path: str | Path | None = None) -> Config:
    """The defaults, or the defaults with the TOML file at ``path`` merged over them."""
    if path is None:
        return Config()
    return config_from_mapping(read_toml(path), str(path))


def read_toml(path: str | Path, error: type[ConfigError] = ConfigError) -> dict[str, Any]:
    """The TOML file at ``path`` as a mapping; an ``error`` naming the file when it cannot
    be read or parsed.

    Only a regular file of at most :data:`MAX_FILE_BYTES` is read (a FIFO, a directory or
    ``/dev/zero`` is refused without waiting on it), nesting deeper than :data:`MAX_DEPTH`,
    an integer beyond :data:`MAX_INT` and a key that is not printable are refused here, so
    neither loader meets a ``RecursionError`` or an ``OverflowError`` and every message is
    one line."""
    source = str(path)
    raw = _read_regular_file(path, source, error)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError:
        raise error(source, None, "not a UTF-8 text file") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise error(source, None, f"invalid TOML: {exc}") from None
    except RecursionError:
        raise error(source, None, f"nesting too deep (more than {MAX_DEPTH} levels)") from None
    except ValueError:  # int() refuses more than sys.get_int_max_str_digits() digits
        raise error(source, None, "value out of range (an integer of more than "
                                  f"{sys.get_int_max_str_digits()} digits)") from None
    _check_tree(data, source, error)
    return data


def _read_regular_file(path: str | Path, source: str, error: type[ConfigError]) -> bytes:
    # O_NONBLOCK: opening a FIFO for reading does not wait for a writer.
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError as exc:
        raise error(source, None, f"cannot read the file: {exc.strerror or exc}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise error(source, None, f"not a regular file ({_file_kind(st.st_mode)})")
        if st.st_size > MAX_FILE_BYTES:
            raise error(source, None, f"larger than {MAX_FILE_BYTES} bytes ({st.st_size})")
        os.set_blocking(fd, True)
        chunks, size = [], 0
        while size <= MAX_FILE_BYTES:  # it may grow while we read
            chunk = os.read(fd, MAX_FILE_BYTES + 1 - size)
            if not chunk:
                break
            chunks.append(chunk)
            size += len(chunk)
    except OSError as exc:
        raise error(source, None, f"cannot read the file: {exc.strerror or exc}") from None
    finally:
        os.close(fd)
    if size > MAX_FILE_BYTES:
        raise error(source, None, f"larger than {MAX_FILE_BYTES} bytes")
    return b"".join(chunks)


def _file_kind(mode: int) -> str:
    for test, name in ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO"),
                       (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                       (stat.S_ISSOCK, "a socket")):  # fmt: skip
        if test(mode):
            return name
    return "not a plain file"  # pragma: no cover


def _check_tree(data: Any, source: str, error: type[ConfigError]) -> None:
    """Refuse deep nesting, huge integers and unprintable keys anywhere in ``data``."""
    stack: list[tuple[str, Any, int]] = [("", data, 0)]
    while stack:
        key, value, depth = stack.pop()
        if depth > MAX_DEPTH:
            raise error(source, key or None, f"nesting too deep (more than {MAX_DEPTH} levels)")
        if isinstance(value, dict):
            for k, v in value.items():
                if not k.isprintable():
                    raise error(source, _join(key, repr(k)), "unknown key (not printable)")
                stack.append((_join(key, k), v, depth + 1))
        elif isinstance(value, list):
            stack.extend((f"{key}[{i}]", v, depth + 1) for i, v in enumerate(value))
        elif isinstance(value, int) and not isinstance(value, bool) and abs(value) > MAX_INT:
            raise error(source, key or None, _out_of_range(value))


def _join(prefix: str, key: str) -> str:
    return f"{prefix}.{key}" if prefix else key


# --------------------------------------------------------------------------------------
# Output
# --------------------------------------------------------------------------------------


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} as TOML")  # pragma: no cover


def config_to_toml(config: Config) -> str:
    """The configuration as TOML, one commented key per line; loads back to ``config``."""
    lines: list[str] = []
    for section in dataclasses.fields(config):
        obj = getattr(config, section.name)
        lines.append(f"[{section.name}]")
        for f in dataclasses.fields(obj):
            meta = f.metadata
            comment = meta.get("doc", "")
            if meta.get("unit"):
                comment += f" [{meta['unit']}]"
            lines.append(f"{f.name} = {_toml_value(getattr(obj, f.name))}  # {comment}")
        lines.append("")
    return "\n".join(lines)
