"""The ROS 2 messages of the harvester: built once, here, for the bridge and the recorder.

Pure functions of plain data (numpy arrays, :class:`~harvester.geometry.Transform`, the
target's box and occupancy) to message objects of the ``rosbags`` type store of ROS 2
Jazzy (:data:`STORE`), and :func:`serialize`, their ROS 2 CDR bytes (little-endian, with
the 4-byte encapsulation header, as rmw_zenoh and ``ros2 bag`` carry them). The bridge
publishes those bytes over Zenoh; the recorder writes the same bytes into MCAP.

Types and their RIHS01 hashes (REP 2011, the SHA-256 of the type description) come from
``rosbags``: :func:`type_hash` asks the type store (``Typestore.hash_rihs01``), which
computes them from the message definitions it holds for Jazzy; ``tests/test_ros_messages.py``
checks them against hashes published by ROS 2 Jazzy itself (``ros2 topic info -v``).

Frames (``frame_id``, prefixed with the namespace when one is set): ``arm`` is the arm
frame of DESIGN.md sec. 3 (origin on joint 1's axis, ``z`` up); ``tool`` the tool point,
turned about ``z`` by the tool's yaw ``q1 + q2``; ``camera_optical`` the camera's optical
frame (``z`` forward, ``x`` right, ``y`` down), placed by the calibration
``camera_to_arm``.
"""

from __future__ import annotations

import functools
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cache
from typing import Any

import numpy as np
from rosbags.typesys import Stores, get_typestore

from harvester.geometry import Transform

#: The ROS 2 distribution whose message definitions (and so type hashes) are used.
DISTRIBUTION = "jazzy"
STORE = get_typestore(Stores.ROS2_JAZZY)
_T = STORE.types

#: Joint names of the SCARA arm (``q1 [rad], q2 [rad], q3 [m]``).
JOINT_NAMES = ("joint1", "joint2", "joint3")

#: Block names of one layer in index order ``[row, column]`` (rows F, C, R; columns L, C, R).
_ROWS, _COLUMNS = ("F", "C", "R"), ("L", "C", "R")

JOINT_STATE = "sensor_msgs/msg/JointState"
TF_MESSAGE = "tf2_msgs/msg/TFMessage"
DIAGNOSTIC_ARRAY = "diagnostic_msgs/msg/DiagnosticArray"
STRING = "std_msgs/msg/String"
MARKER_ARRAY = "visualization_msgs/msg/MarkerArray"
IMAGE = "sensor_msgs/msg/Image"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
POINT_CLOUD2 = "sensor_msgs/msg/PointCloud2"
PATH = "nav_msgs/msg/Path"


@dataclass(frozen=True)
class Topic:
    """A topic: its name relative to the namespace (``/tf`` and ``/diagnostics`` are
    global, as ROS tools expect) and its type."""

    name: str
    type: str


#: Every topic the bridge publishes and the recorder writes.
JOINTS = Topic("joint_states", JOINT_STATE)
TF = Topic("/tf", TF_MESSAGE)
DIAGNOSTICS = Topic("/diagnostics", DIAGNOSTIC_ARRAY)
ATTEMPTS = Topic("attempts", STRING)
ROI = Topic("roi_markers", MARKER_ARRAY)
#: Written by the recorder only (each capture, each target, each motion).
RGB = Topic("camera/color/image_raw", IMAGE)
DEPTH = Topic("camera/depth/image_raw", IMAGE)
INFO = Topic("camera/color/camera_info", CAMERA_INFO)
CLOUD = Topic("target_cloud", POINT_CLOUD2)
PLANNED = Topic("path/planned", PATH)
EXECUTED = Topic("path/executed", PATH)

BRIDGE_TOPICS = (JOINTS, TF, DIAGNOSTICS, ATTEMPTS, ROI)
RECORDER_TOPICS = (*BRIDGE_TOPICS, RGB, DEPTH, INFO, CLOUD, PLANNED, EXECUTED)


def topic_name(topic: Topic, namespace: str = "") -> str:
    """The fully qualified name: ``/<namespace>/<name>``, or the global name as is."""
    if topic.name.startswith("/"):
        return topic.name
    ns = namespace.strip("/")
    return f"/{ns}/{topic.name}" if ns else f"/{topic.name}"


def frame(name: str, namespace: str = "") -> str:
    """A frame id, prefixed with the namespace (``left/arm``) when one is set."""
    ns = namespace.strip("/")
    return f"{ns}/{name}" if ns else name


@cache
def type_hash(ros_type: str) -> str:
    """The RIHS01 type hash of ``ros_type`` (``RIHS01_<64 hex>``), from rosbags."""
    return STORE.hash_rihs01(ros_type)


def dds_type_name(ros_type: str) -> str:
    """The type name in rmw_zenoh's keys: ``sensor_msgs/msg/JointState`` ->
    ``sensor_msgs::msg::dds_::JointState_``."""
    package, kind, name = ros_type.split("/")
    return f"{package}::{kind}::dds_::{name}_"


def key_expr(topic: Topic, domain_id: int = 0, namespace: str = "") -> str:
    """The Zenoh key expression rmw_zenoh publishes ``topic`` on:
    ``<domain_id>/<fully qualified name without its slashes at the ends>/<type>/<hash>``,
    e.g. ``0/joint_states/sensor_msgs::msg::dds_::JointState_/RIHS01_a13e...``."""
    name = topic_name(topic, namespace).strip("/")
    return f"{domain_id}/{name}/{dds_type_name(topic.type)}/{type_hash(topic.type)}"


@cache
def msgdef(ros_type: str) -> str:
    """The ``ros2msg`` schema text of ``ros_type`` with its dependencies (MCAP schemas)."""
    return STORE.generate_msgdef(ros_type, ros_version=2)[0]


def serialize(message: Any, ros_type: str) -> bytes:
    """ROS 2 CDR bytes of ``message``."""
    return bytes(STORE.serialize_cdr(message, ros_type))


def deserialize(data: bytes, ros_type: str) -> Any:
    return STORE.deserialize_cdr(data, ros_type)


# --------------------------------------------------------------------------------------
# Builders
# --------------------------------------------------------------------------------------


def stamp(ns: int) -> Any:
    """``builtin_interfaces/Time`` of a time in nanoseconds since the epoch."""
    sec, nanosec = divmod(int(ns), 1_000_000_000)
    return _T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)


def header(ns: int, frame_id: str) -> Any:
    return _T["std_msgs/msg/Header"](stamp=stamp(ns), frame_id=frame_id)


def joint_state(ns: int, position: Sequence[float], velocity: Sequence[float]) -> Any:
    """The arm's measured joints (``q1, q2 [rad], q3 [m]`` and their rates)."""
    return _T[JOINT_STATE](
        header=header(ns, ""),
        name=list(JOINT_NAMES),
        position=np.asarray(position, dtype=np.float64).reshape(3),
        velocity=np.asarray(velocity, dtype=np.float64).reshape(3),
        effort=np.zeros(0, dtype=np.float64),
    )


def quaternion(rotation: np.ndarray) -> tuple[float, float, float, float]:
    """``(x, y, z, w)`` of a proper rotation matrix (``w >= 0``)."""
    m = np.asarray(rotation, dtype=float)
    t = float(np.trace(m))
    if t > 0:
        s = math.sqrt(t + 1.0) * 2
        q = ((m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4)
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = (s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s)
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = ((m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s)
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = ((m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4, (m[1, 0] - m[0, 1]) / s)
    x, y, z, w = (float(v) for v in q)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    sign = -1.0 if w < 0 else 1.0
    return (sign * x / n, sign * y / n, sign * z / n, sign * w / n)


def transform_stamped(ns: int, parent: str, child: str, transform: Transform) -> Any:
    """``parent -> child``: the pose of ``child`` in ``parent`` (``transform`` maps
    ``child`` coordinates to ``parent`` coordinates, like ``camera_to_arm``)."""
    return _stamped(ns, parent, child, *_pose_of(transform.matrix.tobytes()))


@functools.lru_cache(maxsize=64)
def _pose_of(matrix: bytes) -> tuple[tuple[float, float, float], tuple[float, ...]]:
    """Translation and quaternion of a 4x4 matrix (by its bytes: the calibration's pose
    is worked out once, not at every joint state)."""
    mat = np.frombuffer(matrix, dtype=float).reshape(4, 4)
    t = mat[:3, 3]
    return (float(t[0]), float(t[1]), float(t[2])), quaternion(mat[:3, :3])


def _stamped(ns: int, parent: str, child: str, t: Sequence[float],
             q: Sequence[float]) -> Any:
    return _T["geometry_msgs/msg/TransformStamped"](
        header=header(ns, parent),
        child_frame_id=child,
        transform=_T["geometry_msgs/msg/Transform"](
            translation=_T["geometry_msgs/msg/Vector3"](x=t[0], y=t[1], z=t[2]),
            rotation=_T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
        ),
    )


def tool_pose(tool_point: Sequence[float], position: Sequence[float]
              ) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
    """The tool frame in the arm frame: at the tool point, turned about ``z`` by the
    tool's yaw ``q1 + q2``; translation and quaternion ``(x, y, z, w)``."""
    half = 0.5 * (float(position[0]) + float(position[1]))
    t = (float(tool_point[0]), float(tool_point[1]), float(tool_point[2]))
    return t, (0.0, 0.0, math.sin(half), math.cos(half))


def tf_message(
    ns: int,
    tool_point: np.ndarray | None,
    position: Sequence[float] | None,
    camera_to_arm: Transform | None,
    namespace: str = "",
) -> Any:
    """``arm -> tool`` (when the joints are given) and ``arm -> camera_optical`` (when the
    calibration is)."""
    arm = frame("arm", namespace)
    transforms = []
    if tool_point is not None and position is not None:
        transforms.append(_stamped(ns, arm, frame("tool", namespace),
                                   *tool_pose(tool_point, position)))
    if camera_to_arm is not None:
        transforms.append(
            transform_stamped(ns, arm, frame("camera_optical", namespace), camera_to_arm)
        )
    return _T[TF_MESSAGE](transforms=transforms)


#: DiagnosticStatus levels.
OK, WARN, ERROR, STALE = 0, 1, 2, 3


def _status(level: int, name: str, message: str, hardware_id: str,
            values: Mapping[str, Any]) -> Any:
    kv = _T["diagnostic_msgs/msg/KeyValue"]
    return _T["diagnostic_msgs/msg/DiagnosticStatus"](
        level=level, name=name, message=message, hardware_id=hardware_id,
        values=[kv(key=str(k), value=_text(v)) for k, v in values.items()],
    )


def _text(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return f"{value:.6g}"
    if value is None:
        return ""
    return str(value)


@dataclass(frozen=True)
class Health:
    """What the diagnostics say: the backend, the machine's state and attempt, a fault
    (``None``: none), the arm's flags and link, and the bridge's own counters."""

    backend: str
    state: str | None
    attempt: int | None
    fault: str | None
    arm_enabled: bool | None = None
    arm_homed: bool | None = None
    arm_estop: bool | None = None
    arm_fault: str | None = None
    link: Mapping[str, Any] | None = None
    paused: bool = False
    attempts: int = 0
    successes: int = 0
    dropped: int = 0


def diagnostics(ns: int, health: Health, namespace: str = "") -> Any:
    """Three statuses: ``harvester: state`` (state, attempt, counts; WARN while paused,
    ERROR in fault), ``harvester: arm`` (enabled, homed, e-stop, driver fault) and
    ``harvester: link`` (the outputs' figures: Zenoh peers and routers, samples, control
    queries, messages recorded; and the joint states the tap dropped: WARN when any, or
    when the recorder failed)."""
    prefix = f"harvester{('/' + namespace.strip('/')) if namespace.strip('/') else ''}"
    h = health
    if h.fault:
        level, message = ERROR, f"fault: {h.fault}"
    elif h.paused:
        level, message = WARN, "paused"
    else:
        level, message = OK, f"state {h.state or '-'}"
    state = _status(level, f"{prefix}: state", message, h.backend, {
        "state": h.state, "attempt": h.attempt, "fault": h.fault, "paused": h.paused,
        "attempts": h.attempts, "successes": h.successes,
    })
    if h.arm_estop:
        alevel, amessage = ERROR, "emergency stop engaged"
    elif h.arm_fault:
        alevel, amessage = ERROR, f"driver fault: {h.arm_fault}"
    elif h.arm_enabled is None:
        alevel, amessage = STALE, "no arm state"
    else:
        alevel, amessage = (OK, "enabled") if h.arm_enabled else (WARN, "disabled")
    arm = _status(alevel, f"{prefix}: arm", amessage, h.backend, {
        "enabled": h.arm_enabled, "homed": h.arm_homed, "estop": h.arm_estop,
        "fault": h.arm_fault,
    })
    link_values = dict(h.link or {})
    link_values["bridge_dropped"] = h.dropped
    recorder_failed = link_values.get("recorder_ok") is False
    llevel = WARN if h.dropped or recorder_failed else OK
    lmessage = "ok"
    if h.dropped:
        lmessage = f"{h.dropped} joint states dropped"
    if recorder_failed:
        lmessage = "the recorder failed" + ("" if not h.dropped else f"; {lmessage}")
    link = _status(llevel, f"{prefix}: link", lmessage, h.backend, link_values)
    return _T[DIAGNOSTIC_ARRAY](header=header(ns, ""), status=[state, arm, link])


def attempt_event(payload: Mapping[str, Any]) -> Any:
    """An attempt event as ``std_msgs/String`` holding one JSON object (keys sorted):
    ``{"event": "started"|"finished", "attempt": id, ...}``."""
    return _T[STRING](data=json.dumps(_plain(payload), sort_keys=True))


def _plain(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if hasattr(value, "value") and not isinstance(value, (str, int, float, bool)):
        return value.value  # an Enum
    return value


#: Colours (RGBA) of the RoI blocks: occupied, free.
OCCUPIED_RGBA = (0.9, 0.1, 0.1, 0.55)
FREE_RGBA = (0.2, 0.8, 0.2, 0.12)


def block_names() -> list[str]:
    """The 36 marker names in marker-id order: ``L<layer>/<column>_<row>``."""
    return [f"L{layer + 1}/{_COLUMNS[c]}_{_ROWS[r]}"
            for layer in range(4) for r in range(3) for c in range(3)]


def _marker(ns_: int, frame_id: str, mid: int, name: str, kind: int,
            centre: Sequence[float], size: Sequence[float], rgba: Sequence[float],
            text: str = "") -> Any:
    m = _T["visualization_msgs/msg/Marker"]
    return m(
        header=header(ns_, frame_id), ns=name, id=mid, type=kind, action=m.ADD,
        pose=_T["geometry_msgs/msg/Pose"](
            position=_T["geometry_msgs/msg/Point"](x=float(centre[0]), y=float(centre[1]),
                                                   z=float(centre[2])),
            orientation=_T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)),
        scale=_T["geometry_msgs/msg/Vector3"](x=float(size[0]), y=float(size[1]),
                                              z=float(size[2])),
        color=_T["std_msgs/msg/ColorRGBA"](r=float(rgba[0]), g=float(rgba[1]),
                                           b=float(rgba[2]), a=float(rgba[3])),
        lifetime=_T["builtin_interfaces/msg/Duration"](sec=0, nanosec=0),
        frame_locked=False, points=[], colors=[], texture_resource="",
        texture=_T["sensor_msgs/msg/CompressedImage"](header=header(0, ""), format="",
                                                      data=np.zeros(0, np.uint8)),
        uv_coordinates=[], text=text, mesh_resource="",
        mesh_file=_T["visualization_msgs/msg/MeshFile"](filename="", data=np.zeros(0, np.uint8)),
        mesh_use_embedded_materials=False,
    )


def roi_markers(ns: int, bounds: np.ndarray, occupancy: np.ndarray,
                counts: np.ndarray | None = None, namespace: str = "") -> Any:
    """The 36 RoI blocks of a target as cubes in the arm frame, occupied ones in
    :data:`OCCUPIED_RGBA`, free ones in :data:`FREE_RGBA`. ``bounds`` are the blocks'
    corners ``(4, 3, 3, 2, 3)`` (``harvester.perception.roi.block_bounds``), ``occupancy``
    ``(4, 3, 3)`` booleans, ``counts`` the points per block (in the marker's ``text``).
    Marker ids 0..35 in the order of :func:`block_names`."""
    b = np.asarray(bounds, dtype=float).reshape(4, 3, 3, 2, 3)
    occ = np.asarray(occupancy, dtype=bool).reshape(4, 3, 3)
    cnt = None if counts is None else np.asarray(counts).reshape(4, 3, 3)
    arm = frame("arm", namespace)
    cube = _T["visualization_msgs/msg/Marker"].CUBE
    markers = []
    for i, name in enumerate(block_names()):
        layer, rest = divmod(i, 9)
        r, c = divmod(rest, 3)
        lo, hi = b[layer, r, c, 0], b[layer, r, c, 1]
        text = "" if cnt is None else str(int(cnt[layer, r, c]))
        markers.append(_marker(ns, arm, i, f"roi/{name}", cube, (lo + hi) / 2, hi - lo,
                               OCCUPIED_RGBA if occ[layer, r, c] else FREE_RGBA, text))
    return _T[MARKER_ARRAY](markers=markers)


def image_rgb(ns: int, rgb: np.ndarray, namespace: str = "") -> Any:
    """An ``rgb8`` image in the camera's optical frame."""
    a = np.ascontiguousarray(rgb, dtype=np.uint8)
    h, w = a.shape[:2]
    return _T[IMAGE](header=header(ns, frame("camera_optical", namespace)), height=h, width=w,
                     encoding="rgb8", is_bigendian=0, step=3 * w, data=a.reshape(-1))


def image_depth(ns: int, depth: np.ndarray, namespace: str = "") -> Any:
    """A ``16UC1`` depth image in millimetres (0: no measurement), the RealSense way."""
    d = np.asarray(depth, dtype=np.float32)
    mm = np.nan_to_num(d, nan=0.0, posinf=0.0, neginf=0.0)
    mm *= 1000.0
    mm += 0.5  # rounds to the nearest millimetre in the cast below
    np.clip(mm, 0.0, 65535.0, out=mm)
    a = mm.astype("<u2")
    h, w = a.shape
    return _T[IMAGE](header=header(ns, frame("camera_optical", namespace)), height=h, width=w,
                     encoding="16UC1", is_bigendian=0, step=2 * w,
                     data=a.view(np.uint8).reshape(-1))


def camera_info(ns: int, width: int, height: int, fx: float, fy: float, cx: float,
                cy: float, namespace: str = "") -> Any:
    """Pinhole intrinsics, no distortion (the frames are rectified, aligned RGB-D)."""
    k = np.array([fx, 0, cx, 0, fy, cy, 0, 0, 1], dtype=np.float64)
    p = np.array([fx, 0, cx, 0, 0, fy, cy, 0, 0, 0, 1, 0], dtype=np.float64)
    return _T[CAMERA_INFO](
        header=header(ns, frame("camera_optical", namespace)), height=int(height),
        width=int(width), distortion_model="plumb_bob", d=np.zeros(5, np.float64), k=k,
        r=np.eye(3, dtype=np.float64).reshape(-1), p=p, binning_x=0, binning_y=0,
        roi=_T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0,
                                                   do_rectify=False),
    )


def point_cloud(ns: int, points: np.ndarray, rgb: np.ndarray | None = None,
                namespace: str = "") -> Any:
    """``PointCloud2`` of ``(N, 3)`` arm-frame points, ``x y z`` float32 and, with ``rgb``
    ``(N, 3)`` uint8, a packed ``rgb`` float32 field (the PCL / RViz / Foxglove layout)."""
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    pf = _T["sensor_msgs/msg/PointField"]
    fields = [pf(name=n, offset=4 * i, datatype=pf.FLOAT32, count=1)
              for i, n in enumerate("xyz")]
    if rgb is None:
        data = np.ascontiguousarray(pts)
    else:
        c = np.asarray(rgb, dtype=np.uint32).reshape(-1, 3)
        packed = ((c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]).astype("<u4")
        data = np.empty((len(pts), 4), dtype="<f4")
        data[:, :3] = pts
        data[:, 3] = packed.view("<f4")
        fields.append(pf(name="rgb", offset=12, datatype=pf.FLOAT32, count=1))
    step = 4 * len(fields)
    return _T[POINT_CLOUD2](
        header=header(ns, frame("arm", namespace)), height=1, width=len(pts), fields=fields,
        is_bigendian=False, point_step=step, row_step=step * len(pts),
        data=data.view(np.uint8).reshape(-1), is_dense=True,
    )


def path(ns: int, points: np.ndarray, namespace: str = "") -> Any:
    """``nav_msgs/Path`` of ``(K, 3)`` tool points in the arm frame (orientation identity)."""
    arm = frame("arm", namespace)
    pose = _T["geometry_msgs/msg/Pose"]
    stamped = _T["geometry_msgs/msg/PoseStamped"]
    poses = [
        stamped(header=header(ns, arm), pose=pose(
            position=_T["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2])),
            orientation=_T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)))
        for p in np.asarray(points, dtype=float).reshape(-1, 3)
    ]
    return _T[PATH](header=header(ns, arm), poses=poses)
