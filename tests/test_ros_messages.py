"""The ROS 2 messages (harvester/app/ros/messages.py): pure builders, CDR round trips, the
rmw_zenoh key expressions and the RIHS01 type hashes; the [ros] configuration; the bridge's
attachment, liveliness keys and control authorisation (no network)."""

from __future__ import annotations

import json
import os
import stat

import numpy as np
import pytest

pytest.importorskip("rosbags")
pytest.importorskip("zenoh")

from hypothesis import given, settings
from hypothesis import strategies as st
from rosbags.typesys import Stores, get_typestore

from harvester.app.ros import messages as m
from harvester.config import ConfigError, config_from_mapping
from harvester.geometry import Transform
from harvester.perception.roi import block_bounds

#: RIHS01 hashes as ROS 2 Jazzy itself prints them (``ros2 topic info -v``, rmw_zenoh keys).
JAZZY_HASHES = {
    "std_msgs/msg/String":
        "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18",
    "sensor_msgs/msg/JointState":
        "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e",
    "tf2_msgs/msg/TFMessage":
        "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087",
    "sensor_msgs/msg/PointCloud2":
        "RIHS01_9198cabf7da3796ae6fe19c4cb3bdd3525492988c70522628af5daa124bae2b5",
}

STAMP = 1_765_000_000_123_456_789
STORE = get_typestore(Stores.ROS2_JAZZY)  # the tests' own, not the module's


@pytest.mark.parametrize("ros_type", sorted(JAZZY_HASHES))
def test_type_hashes_are_the_ones_jazzy_publishes(ros_type):
    assert m.type_hash(ros_type) == JAZZY_HASHES[ros_type]


@pytest.mark.parametrize("topic", m.RECORDER_TOPICS, ids=lambda t: t.name)
def test_every_type_hash_is_what_rosbags_computes(topic):
    h = m.type_hash(topic.type)
    assert h == STORE.hash_rihs01(topic.type)
    assert h.startswith("RIHS01_") and len(h) == 7 + 64
    int(h[7:], 16)


def test_key_expressions_are_rmw_zenohs():
    assert m.key_expr(m.JOINTS) == (
        "0/joint_states/sensor_msgs::msg::dds_::JointState_/" + JAZZY_HASHES[m.JOINT_STATE])
    assert m.key_expr(m.ATTEMPTS, 7, "left") == (
        "7/left/attempts/std_msgs::msg::dds_::String_/" + JAZZY_HASHES[m.STRING])
    # /tf and /diagnostics are global names: the namespace does not move them
    assert m.key_expr(m.TF, 0, "left").startswith("0/tf/tf2_msgs::msg::dds_::TFMessage_/")
    assert m.topic_name(m.DIAGNOSTICS, "left") == "/diagnostics"
    assert m.frame("arm", "left") == "left/arm" and m.frame("arm") == "arm"


def _roundtrip(message, ros_type):
    return STORE.deserialize_cdr(m.serialize(message, ros_type), ros_type)


def test_joint_state_names_and_values():
    msg = _roundtrip(m.joint_state(STAMP, [0.1, -0.2, 0.3], [1.0, 2.0, 3.0]), m.JOINT_STATE)
    assert msg.name == ["joint1", "joint2", "joint3"]
    assert msg.position.tolist() == [0.1, -0.2, 0.3]
    assert msg.velocity.tolist() == [1.0, 2.0, 3.0]
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (1_765_000_000, 123_456_789)


def _rotation_of(q):
    x, y, z, w = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(
    lambda v: np.linalg.norm(v) > 1e-3))
def test_quaternion_of_any_rotation_gives_it_back(v):
    q = np.array(v) / np.linalg.norm(v)
    r = _rotation_of(q)
    back = m.quaternion(r)
    assert back[3] >= 0 and np.isclose(np.linalg.norm(back), 1.0)
    assert np.allclose(_rotation_of(back), r, atol=1e-9)


def test_tf_tool_and_camera_frames():
    cam = Transform.from_rotation_translation(_rotation_of([0.5, -0.5, 0.5, -0.5]),
                                              [0.0, -0.05, 0.15])
    msg = _roundtrip(m.tf_message(STAMP, np.array([0.3, 0.2, 0.1]), [0.4, 0.3, 0.1], cam,
                                  "left"), m.TF_MESSAGE)
    tool, camera = msg.transforms
    assert (tool.header.frame_id, tool.child_frame_id) == ("left/arm", "left/tool")
    assert (camera.header.frame_id, camera.child_frame_id) == ("left/arm", "left/camera_optical")
    t = tool.transform
    assert [t.translation.x, t.translation.y, t.translation.z] == pytest.approx([0.3, 0.2, 0.1])
    yaw = 2 * np.arctan2(t.rotation.z, t.rotation.w)
    assert yaw == pytest.approx(0.7)  # q1 + q2
    c = camera.transform.rotation
    assert np.allclose(_rotation_of([c.x, c.y, c.z, c.w]), cam.rotation, atol=1e-9)


def test_roi_markers_are_36_cubes_occupied_ones_coloured():
    lo, hi = np.array([0.0, 0.30, 0.20]), np.array([0.03, 0.33, 0.24])
    bounds = block_bounds(lo, hi)
    occ = np.zeros((4, 3, 3), bool)
    occ[3, 1, 0] = occ[0, 1, 1] = True  # layer 4 L_C, layer 1 C_C
    counts = np.arange(36).reshape(4, 3, 3)
    msg = _roundtrip(m.roi_markers(STAMP, bounds, occ, counts), m.MARKER_ARRAY)
    assert len(msg.markers) == 36
    assert sorted(mk.id for mk in msg.markers) == list(range(36))
    coloured = {mk.ns for mk in msg.markers if mk.color.a > 0.5}
    assert coloured == {"roi/L4/L_C", "roi/L1/C_C"}
    by_name = {mk.ns: mk for mk in msg.markers}
    c_c = by_name["roi/L1/C_C"]
    # layer 1's centre block is shortened to 80 % (the calyx blank below it)
    assert c_c.scale.z == pytest.approx(0.8 * 0.04)
    assert c_c.pose.position.z == pytest.approx(0.24 + 0.2 * 0.04 + 0.4 * 0.04)
    l_c4 = by_name["roi/L4/L_C"]
    assert l_c4.pose.position.x == pytest.approx(-0.015) and l_c4.scale.z == pytest.approx(0.08)
    assert l_c4.text == str(counts[3, 1, 0])
    assert all(mk.header.frame_id == "arm" and mk.type == mk.CUBE for mk in msg.markers)


def test_diagnostics_levels():
    ok = _roundtrip(m.diagnostics(STAMP, m.Health("sim", "align", 3, None, True, True, False,
                                                  None)), m.DIAGNOSTIC_ARRAY)
    assert [s.level for s in ok.status] == [m.OK, m.OK, m.OK]
    assert {kv.key: kv.value for kv in ok.status[0].values}["attempt"] == "3"
    bad = _roundtrip(m.diagnostics(STAMP, m.Health("sim", "fault", None, "estop", True, True,
                                                   True, None, dropped=2)), m.DIAGNOSTIC_ARRAY)
    assert [s.level for s in bad.status] == [m.ERROR, m.ERROR, m.WARN]
    broken = m.diagnostics(STAMP, m.Health("sim", "detect", None, None,
                                           link={"recorder_ok": False, "zenoh_peers": 1}))
    assert broken.status[2].level == m.WARN and "recorder" in broken.status[2].message
    paused = m.diagnostics(STAMP, m.Health("sim", "detect", None, None, paused=True))
    assert paused.status[0].level == m.WARN and paused.status[1].level == m.STALE


def test_attempt_event_is_one_json_object():
    msg = _roundtrip(m.attempt_event({"event": "attempt", "attempt": np.int64(4),
                                      "centre": np.array([0.1, 0.2]), "t": float("nan")}),
                     m.STRING)
    assert json.loads(msg.data) == {"event": "attempt", "attempt": 4, "centre": [0.1, 0.2],
                                    "t": None}


def test_images_camera_info_cloud_and_path():
    rgb = np.random.default_rng(1).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    img = _roundtrip(m.image_rgb(STAMP, rgb), m.IMAGE)
    assert (img.width, img.height, img.encoding, img.step) == (64, 48, "rgb8", 192)
    assert np.array_equal(img.data.reshape(48, 64, 3), rgb)
    depth = np.full((48, 64), 0.4567, np.float32)
    depth[0, 0] = np.nan
    d = _roundtrip(m.image_depth(STAMP, depth), m.IMAGE)
    mm = d.data.view("<u2").reshape(48, 64)
    assert d.encoding == "16UC1" and mm[0, 0] == 0 and mm[1, 1] == 457
    info = _roundtrip(m.camera_info(STAMP, 64, 48, 50.0, 51.0, 32.0, 24.0), m.CAMERA_INFO)
    assert info.k.tolist() == [50.0, 0, 32.0, 0, 51.0, 24.0, 0, 0, 1]
    pts = np.array([[0.1, 0.2, 0.3], [0.4, 0.5, 0.6]])
    cloud = _roundtrip(m.point_cloud(STAMP, pts, np.array([[255, 0, 0], [0, 0, 255]])),
                       m.POINT_CLOUD2)
    assert [f.name for f in cloud.fields] == ["x", "y", "z", "rgb"] and cloud.width == 2
    raw = cloud.data.view("<f4").reshape(2, 4)
    assert np.allclose(raw[:, :3], pts)
    assert raw[:, 3].view("<u4").tolist() == [0xFF0000, 0x0000FF]
    p = _roundtrip(m.path(STAMP, pts), m.PATH)
    assert [ps.pose.position.z for ps in p.poses] == pytest.approx([0.3, 0.6])
    assert p.header.frame_id == "arm"


def test_msgdefs_name_their_dependencies():
    text = m.msgdef(m.PATH)
    assert text.startswith("std_msgs/Header header")
    assert "MSG: geometry_msgs/PoseStamped" in text


# --------------------------------------------------------------------------------------
# [ros] configuration
# --------------------------------------------------------------------------------------


def test_ros_config_defaults_are_local_only():
    ros = config_from_mapping({}).ros
    assert ros.listen == "tcp/127.0.0.1:7448" and ros.connect == () and not ros.allow_remote


@pytest.mark.parametrize("listen", ["tcp/0.0.0.0:7448", "tcp/192.168.1.2:7448", "tcp/[::]:1"])
def test_a_network_listener_needs_allow_remote(listen):
    with pytest.raises(ConfigError, match="allow_remote"):
        config_from_mapping({"ros": {"listen": listen}})
    assert config_from_mapping({"ros": {"listen": listen, "allow_remote": True}}).ros.listen


@pytest.mark.parametrize("section", [
    {"listen": "127.0.0.1:7448"}, {"connect": ["nowhere"]}, {"namespace": "a b"},
    {"joint_state_rate_hz": 0}, {"domain_id": 300}, {"endpoint": "x"},
])
def test_bad_ros_config_is_one_error_naming_the_key(section):
    with pytest.raises(ConfigError, match="ros\\."):
        config_from_mapping({"ros": section})


def test_loopback_endpoints():
    ok = ["tcp/127.0.0.1:1", "tcp/127.3.4.5:1", "tcp/localhost:1", "tcp/[::1]:7447"]
    config_from_mapping({"ros": {"listen": ok[0], "connect": ok}})
    for ep in ok[1:]:
        config_from_mapping({"ros": {"listen": ep}})


# --------------------------------------------------------------------------------------
# The bridge's pieces that need no network
# --------------------------------------------------------------------------------------


def test_attachment_is_zenoh_ext_serialization():
    from zenoh.ext import Int64, z_serialize

    from harvester.app.ros.bridge import attachment

    gid = bytes(range(16))
    ours = attachment(42, STAMP, gid)
    assert ours == z_serialize((Int64(42), Int64(STAMP), gid)).to_bytes()
    with pytest.raises(ValueError):
        attachment(1, 2, b"short")


def test_liveliness_keys_follow_rmw_zenoh():
    from harvester.app.ros.bridge import node_token, publisher_token

    assert node_token(0, "abc", "") == "@ros2_lv/0/abc/0/0/NN/%/%/harvester"
    assert publisher_token(0, "abc", 3, m.JOINTS, "left") == (
        "@ros2_lv/0/abc/0/3/MP/%/%left/harvester/%left%joint_states/"
        "sensor_msgs::msg::dds_::JointState_/" + JAZZY_HASHES[m.JOINT_STATE] + "/::,10:,:,:,,")


def test_control_answers_only_with_the_token(tmp_path):
    from harvester.app.ros.bridge import Bridge, read_token, write_token

    calls = []

    def handler(request):
        calls.append(request)
        return {"ok": True, "cmd": request["cmd"]}

    path = tmp_path / "ctl" / "ros-control.token"
    bridge = Bridge(config_from_mapping({}).ros, handler, path)
    bridge._token = write_token(path)
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
    assert stat.S_IMODE(os.stat(path.parent).st_mode) == 0o700
    token = read_token(path)
    for payload in (None, b"", b"not json", b"[]", b'{"cmd": "stop"}',
                    b'{"cmd": "stop", "token": "wrong"}', b'{"cmd": "stop", "token": 5}',
                    b"[" * 5000, json.dumps({"cmd": "stop", "token": token[:-1]}).encode()):
        answer = bridge.answer(payload)
        assert answer["ok"] is False and "not authorised" in answer["error"]
    assert calls == []  # nothing reached the handler
    assert bridge.answer(json.dumps({"cmd": "pause", "token": token}).encode()) == {
        "ok": True, "cmd": "pause"}
    assert calls == [{"cmd": "pause"}]  # the token is not passed on
    assert bridge.answer(json.dumps({"token": token}).encode())["ok"] is False


def test_the_token_directory_must_be_private(tmp_path):
    from harvester.app.ros.bridge import RosError, write_token

    shared = tmp_path / "shared"
    shared.mkdir()
    os.chmod(shared, 0o755)
    with pytest.raises(RosError, match="0700"):
        write_token(shared / "ros-control.token")


def test_jazzy_and_kilted_share_every_hash():
    """The bridge targets Jazzy; Kilted's definitions of these types are the same, so its
    rmw_zenoh nodes match the same keys."""
    kilted = get_typestore(Stores.ROS2_KILTED)
    for topic in m.RECORDER_TOPICS:
        assert kilted.hash_rihs01(topic.type) == m.type_hash(topic.type), topic.type


@settings(max_examples=50, deadline=None)
@given(st.tuples(st.floats(-0.3, 0.3), st.floats(0.1, 0.5), st.floats(0.0, 0.4)),
       st.tuples(st.floats(0.005, 0.06), st.floats(0.005, 0.06), st.floats(0.005, 0.06)))
def test_every_marker_is_exactly_its_block(lo, size):
    lo = np.array(lo)
    hi = lo + np.array(size)
    bounds = block_bounds(lo, hi)
    markers = m.roi_markers(STAMP, bounds, np.zeros((4, 3, 3), bool)).markers
    for i, mk in enumerate(markers):
        layer, rest = divmod(i, 9)
        r, c = divmod(rest, 3)
        a, b = bounds[layer, r, c]
        p, s = mk.pose.position, mk.scale
        assert np.allclose([p.x - s.x / 2, p.y - s.y / 2, p.z - s.z / 2], a)
        assert np.allclose([p.x + s.x / 2, p.y + s.y / 2, p.z + s.z / 2], b)


# --------------------------------------------------------------------------------------
# The tap, on fake devices and a fake clock (no network)
# --------------------------------------------------------------------------------------


class _Out:
    """An output keeping every message it is handed, decoded."""

    def __init__(self, topics):
        self.topics = frozenset(topics)
        self.got: list[tuple[str, object, int]] = []
        self.closed = False

    def write(self, topic, data, stamp_ns):
        self.got.append((topic.name, STORE.deserialize_cdr(data, topic.type), stamp_ns))

    def close(self):
        self.closed = True


def _fake_ctx(clock):
    from types import SimpleNamespace

    from harvester.config import Config
    from harvester.hardware import JointState
    from harvester.motion.scara import ScaraKinematics

    state = JointState(np.array([0.1, 1.2, 0.05]), np.zeros(3), 0.0, enabled=True, homed=True)
    arm = SimpleNamespace(read_state=lambda: state)
    devices = SimpleNamespace(arm=arm, clock=clock, name="fake",
                              camera_to_arm=Transform.from_translation([0.0, -0.05, 0.15]))
    config = Config()
    return SimpleNamespace(devices=devices, kinematics=ScaraKinematics.from_config(config.arm),
                           frame=None, attempt=None, results=[], fault=None, config=config,
                           run_id=1), state


@pytest.mark.parametrize("rate", [10.0, 50.0, 125.0])
def test_joint_states_are_decimated_to_the_configured_rate(rate):
    from types import SimpleNamespace

    from harvester.app.ros.tap import Tap

    now = [100.0]
    ctx, state = _fake_ctx(lambda: now[0])
    # a queue long enough for four seconds of samples offered at once (no real time here)
    ros = config_from_mapping({"ros": {"joint_state_rate_hz": rate, "queue_size": 10000}}).ros
    out = _Out([m.JOINTS, m.TF])
    with Tap([out], ros) as tap:
        tap.on_start(ctx)
        for _ in range(250 * 4):  # four seconds of 250 Hz control cycles
            now[0] += 1 / 250
            tap.on_cycle(ctx, SimpleNamespace(state=state))
    assert out.closed
    joints = [(msg, ns) for name, msg, ns in out.got if name == "joint_states"]
    assert abs(len(joints) - (1 + 4 * rate)) <= 1  # the one at the start, then the rate
    stamps = np.array([ns for _, ns in joints[1:]], dtype=float) / 1e9
    assert np.allclose(np.diff(stamps), 1 / rate, atol=1 / 250 + 1e-6)
    assert len([1 for name, _, _ in out.got if name == "/tf"]) == len(joints)


def test_a_tap_hook_never_raises_into_the_control_loop():
    from harvester.app.ros.tap import Tap

    ctx, _ = _fake_ctx(lambda: 0.0)
    tap = Tap([_Out([m.JOINTS])], config_from_mapping({}).ros)
    tap.on_cycle(ctx, object())  # no .state: counted as dropped, not raised
    assert tap.dropped == 1
    tap.close()


def test_chain_calls_each_hook_in_order():
    from harvester.app.ros.session import chain

    calls = []
    assert chain(None, None) is None
    one = chain(None, lambda *a: calls.append(("a", a)))
    one(1)
    both = chain(lambda *a: calls.append(("b", a)), None, lambda *a: calls.append(("c", a)))
    both(2, 3)
    assert calls == [("a", (1,)), ("b", (2, 3)), ("c", (2, 3))]


def test_a_slow_output_loses_joint_states_never_events():
    import threading
    from types import SimpleNamespace

    from harvester.app.ros.tap import Tap

    gate = threading.Event()

    class Slow(_Out):
        def write(self, topic, data, stamp_ns):
            gate.wait(30)
            super().write(topic, data, stamp_ns)

    now = [0.0]
    ctx, state = _fake_ctx(lambda: now[0])
    out = Slow([m.JOINTS, m.DIAGNOSTICS])
    tap = Tap([out], config_from_mapping({"ros": {"queue_size": 5}}).ros).start()
    tap.on_start(ctx)
    for _ in range(100):
        now[0] += 0.1  # every cycle is due
        tap.on_cycle(ctx, SimpleNamespace(state=state))
    for state_name in ("detect", "align", "cut"):
        tap.on_enter(state_name, ctx)
    assert tap.dropped >= 90
    gate.set()
    tap.close()
    joints = [1 for name, _, _ in out.got if name == "joint_states"]
    assert len(joints) + tap.dropped == 101  # each sample sent or counted as dropped
    states = [msg.status[0].values[0].value for name, msg, _ in out.got
              if name == "/diagnostics"]
    assert {"detect", "align", "cut"} <= set(states)  # every state entry got through
    last = [msg for name, msg, _ in out.got if name == "/diagnostics"][-1]
    link = {kv.key: kv.value for kv in last.status[2].values}
    assert int(link["bridge_dropped"]) == tap.dropped


def test_images_wait_while_the_arm_moves_and_go_out_once_it_rests():
    import time
    from types import SimpleNamespace

    from harvester.app.ros.tap import Tap
    from harvester.hardware import CameraIntrinsics, RGBDFrame

    ctx, state = _fake_ctx(time.monotonic)
    out = _Out([m.JOINTS, m.RGB, m.DEPTH, m.INFO])
    tap = Tap([out], config_from_mapping({"ros": {"joint_state_rate_hz": 100.0}}).ros).start()
    tap.on_start(ctx)
    frame = RGBDFrame(np.zeros((48, 64, 3), np.uint8), np.ones((48, 64), np.float32),
                      CameraIntrinsics(64, 48, 50.0, 50.0, 32.0, 24.0), 0.0)
    ctx.frame = frame

    def images():
        return [name for name, _, _ in out.got if "image_raw" in name]

    # a motion streams joint states; a capture arrives in the middle of it
    deadline = time.monotonic() + 0.6
    tap.on_cycle(ctx, SimpleNamespace(state=state))
    tap.before_motion(ctx, np.zeros((2, 3)))  # queues the new frame
    while time.monotonic() < deadline:
        tap.on_cycle(ctx, SimpleNamespace(state=state))
        time.sleep(0.002)
        assert images() == []  # never while joint states keep coming
    end = time.monotonic() + 30
    while not images() and time.monotonic() < end:
        time.sleep(0.01)
    tap.close()
    assert sorted(images()) == ["camera/color/image_raw", "camera/depth/image_raw"]
    assert [name for name, _, _ in out.got].count("camera/color/camera_info") == 1
