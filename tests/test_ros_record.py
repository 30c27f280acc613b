"""The MCAP recorder: ``harvester run --record FILE.mcap`` on a short simulated harvest,
read back with the mcap reader and mcap-ros2-support's decoder (what Foxglove and
``ros2 bag`` use); ``harvester record info`` on good, cut-short and corrupt files."""

from __future__ import annotations

import json
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest

pytest.importorskip("mcap")
pytest.importorskip("mcap_ros2")
pytest.importorskip("rosbags")

from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from harvester.app.cli.main import main

EXPECTED = {
    "/joint_states": "sensor_msgs/msg/JointState",
    "/tf": "tf2_msgs/msg/TFMessage",
    "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
    "/attempts": "std_msgs/msg/String",
    "/roi_markers": "visualization_msgs/msg/MarkerArray",
    "/camera/color/image_raw": "sensor_msgs/msg/Image",
    "/camera/depth/image_raw": "sensor_msgs/msg/Image",
    "/camera/color/camera_info": "sensor_msgs/msg/CameraInfo",
    "/target_cloud": "sensor_msgs/msg/PointCloud2",
    "/path/planned": "nav_msgs/msg/Path",
    "/path/executed": "nav_msgs/msg/Path",
}


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> tuple[Path, dict]:
    """One short harvest (scenario ``isolated``) recorded by the real command line."""
    out = tmp_path_factory.mktemp("rec")
    path = out / "harvest.mcap"
    proc = subprocess.run(
        [sys.executable, "-m", "harvester.app.cli", "--log-format", "json", "run",
         "--scenario", "isolated", "--json", "--db", str(out / "h.db"), "--record", str(path)],
        capture_output=True, text=True, timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    return path, json.loads(proc.stdout)


def test_every_channel_decodes_with_mcap_ros2(recording):
    path, summary = recording
    seen: Counter[str] = Counter()
    decoded: dict[str, list] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        for schema, channel, message, msg in reader.iter_decoded_messages():
            assert schema.encoding == "ros2msg" and channel.message_encoding == "cdr"
            assert EXPECTED[channel.topic] == schema.name
            assert message.log_time > 1_600_000_000 * 10**9  # wall-clock nanoseconds
            seen[channel.topic] += 1
            decoded.setdefault(channel.topic, []).append(msg)
    assert set(seen) == set(EXPECTED)

    for img in decoded["/camera/color/image_raw"]:
        assert (img.width, img.height, img.encoding) == (1280, 720, "rgb8")
        assert len(img.data) == 1280 * 720 * 3 and img.header.frame_id == "camera_optical"
    for img in decoded["/camera/depth/image_raw"]:
        assert (img.width, img.height, img.encoding) == (1280, 720, "16UC1")
    assert all((i.width, i.height) == (1280, 720) for i in decoded["/camera/color/camera_info"])
    assert seen["/camera/color/image_raw"] == seen["/camera/color/camera_info"] >= 2

    assert seen["/attempts"] == summary["attempts"] == 1
    event = json.loads(decoded["/attempts"][0].data)
    assert event["outcome"] == "success" and event["attempt"] == 1

    cloud = decoded["/target_cloud"][0]
    assert cloud.width > 100 and [f.name for f in cloud.fields] == ["x", "y", "z", "rgb"]
    assert len(cloud.data) == cloud.width * cloud.point_step
    assert len(decoded["/roi_markers"][0].markers) == 36

    planned, executed = decoded["/path/planned"], decoded["/path/executed"]
    assert len(planned) >= 3 and len(executed) >= 3
    # each executed path ends where its plan ended (within the executor's tolerance)
    ends = [(p.poses[-1].pose.position, e.poses[-1].pose.position)
            for p, e in zip(planned, executed, strict=False)]
    assert all(abs(a.z - b.z) < 0.01 for a, b in ends)
    js = decoded["/joint_states"]
    assert all(j.name == ["joint1", "joint2", "joint3"] for j in js)
    times = [j.header.stamp.sec * 10**9 + j.header.stamp.nanosec for j in js]
    assert times == sorted(times)


def test_record_info_summarises_the_recording(recording, capsys):
    path, _ = recording
    assert main(["record", "info", str(path), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    counts = {c["topic"]: c["messages"] for c in info["channels"]}
    assert set(counts) == set(EXPECTED)
    assert {c["topic"]: c["type"] for c in info["channels"]} == EXPECTED
    assert info["messages"] == sum(counts.values()) and not info["truncated"]
    assert info["duration_s"] > 1.0
    assert main(["record", "info", str(path)]) == 0
    text = capsys.readouterr().out
    assert "profile ros2, 11 channels" in text and "/joint_states" in text


def test_record_info_reads_a_recording_cut_short(recording, tmp_path, capsys):
    path, _ = recording
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.9)])
    assert main(["record", "info", str(cut), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["truncated"] and 0 < info["messages"]


@pytest.mark.parametrize("content", [b"", b"garbage\n", b"\x89MCAP0\r\n" + b"\xff" * 64],
                         ids=["empty", "text", "bad-records"])
def test_record_info_on_a_corrupt_file_is_one_line_and_exit_2(tmp_path, capsys, content):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(content)
    assert main(["record", "info", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(bad) in err and "Traceback" not in err


def test_record_info_on_a_missing_file(tmp_path, capsys):
    assert main(["record", "info", str(tmp_path / "none.mcap")]) == 2
    assert "no such file" in capsys.readouterr().err


def test_record_needs_an_mcap_name_and_a_writable_place(tmp_path, capsys):
    assert main(["run", "--scenario", "isolated", "--db", str(tmp_path / "h.db"),
                 "--record", str(tmp_path / "x.bag")]) == 2
    assert "ending in .mcap" in capsys.readouterr().err
    (tmp_path / "dir.mcap").mkdir()
    assert main(["run", "--scenario", "isolated", "--db", str(tmp_path / "h.db"),
                 "--record", str(tmp_path / "dir.mcap")]) == 2
    assert "cannot write there" in capsys.readouterr().err
