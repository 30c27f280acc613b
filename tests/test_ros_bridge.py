"""The ROS 2 bridge end to end: two Zenoh sessions on loopback, scouting off.

One runs a short simulated harvest (scenario ``two_ripe``) the way ``harvester run --ros``
does (the same tap, hooks and run control); the other subscribes to every key of the
domain, decodes each message with its own rosbags type store and checks the content, and
controls the harvest through the queryable: a query without the token is refused and
changes nothing, a pause holds the run (no joint states while held), a resume lets it go
on, and a stop ends it with the attempt under way recorded as interrupted.
"""

from __future__ import annotations

import argparse
import json
import socket
import threading
import time
from collections import Counter

import pytest

zenoh = pytest.importorskip("zenoh")
pytest.importorskip("rosbags")
pytest.importorskip("mcap")

from rosbags.typesys import Stores, get_typestore  # noqa: E402

from harvester.app.zenoh_peer import peer_config  # noqa: E402
from harvester.config import config_from_mapping  # noqa: E402

STORE = get_typestore(Stores.ROS2_JAZZY)
WAIT_S = 120.0  # bound on every wait (never asserted: the test fails only on a timeout)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(predicate, what: str, timeout: float = WAIT_S) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


class Listener:
    """The second session: every sample of domain 0, and control queries."""

    def __init__(self, endpoint: str) -> None:
        conf = peer_config(connect=[endpoint])
        self.session = zenoh.open(conf)
        self.lock = threading.Lock()
        self.samples: list[tuple[str, bytes, bytes | None]] = []
        self.sub = self.session.declare_subscriber("0/**", self._on)

    def _on(self, sample) -> None:
        att = sample.attachment
        with self.lock:
            self.samples.append((str(sample.key_expr), sample.payload.to_bytes(),
                                 None if att is None else att.to_bytes()))

    def count(self, topic: str) -> int:
        with self.lock:
            return sum(1 for k, _, _ in self.samples if k.split("/")[1] == topic)

    def query(self, payload: dict) -> dict:
        replies = list(self.session.get("@harvester/0/control", payload=json.dumps(payload),
                                        timeout=10.0))
        oks = [r.ok for r in replies if r.ok is not None]
        assert len(oks) == 1, replies
        return json.loads(oks[0].payload.to_bytes())

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


def test_bridge_publishes_rmw_zenoh_topics_and_obeys_the_token(tmp_path):
    from harvester.app.cli.run import run_hooks
    from harvester.app.compose import run_harvest
    from harvester.app.ros import messages as m
    from harvester.app.ros.session import RunControl, build_tap, token_path
    from harvester.records import AttemptStore

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    token_file = tmp_path / "ctl" / "ros-control.token"
    config = config_from_mapping({
        "ros": {"listen": endpoint, "control_token_file": str(token_file),
                "joint_state_rate_hz": 25.0, "diagnostics_rate_hz": 5.0},
        "logging": {"format": "json", "level": "warning"},
    })
    control = RunControl()
    args = argparse.Namespace(ros=True, record=None)
    tap = build_tap(args, config, handler=control.command, token=token_path(config),
                    paused=control.paused)
    listener = Listener(endpoint)
    result: dict = {}
    try:
        # the subscription has reached the bridge once a periodic diagnostic arrives
        wait_until(lambda: listener.count("diagnostics") > 0, "the first diagnostics")
        token = token_file.read_text().strip()

        def harvest() -> None:
            with AttemptStore(tmp_path / "h.db") as store:
                result["summary"] = run_harvest(
                    config, backend="sim", store=store,
                    options={"scenario": "two_ripe", "seed": 1, "cultivar": "murano"},
                    stop=control.stop, **run_hooks(lambda s, c: None, tap, control))

        worker = threading.Thread(target=harvest)
        worker.start()
        wait_until(lambda: listener.count("joint_states") > 0, "joint states")

        # no token, a wrong one: refused, and the run goes on
        assert listener.query({"cmd": "stop"})["ok"] is False
        assert "not authorised" in listener.query({"cmd": "pause", "token": "0" * 32})["error"]
        assert not control.paused() and not control.stop.is_set()

        # pause: the run holds at the next state entry or motion, the arm at rest
        paused = listener.query({"cmd": "pause", "token": token})
        assert paused["ok"] and paused["paused"] is True
        wait_until(lambda: listener.query({"cmd": "status", "token": token})["holding"],
                   "the run to hold")
        held = listener.count("joint_states")
        time.sleep(0.5)
        assert listener.count("joint_states") == held  # nothing moves while held
        assert listener.query({"cmd": "resume", "token": token})["paused"] is False
        wait_until(lambda: listener.count("joint_states") > held, "joint states after resume")

        # stop once the second target is under way: it ends as interrupted
        wait_until(lambda: listener.count("roi_markers") >= 2, "the second target")
        assert listener.query({"cmd": "stop", "token": token})["stopping"] is True
        assert listener.query({"cmd": "next", "token": token})["ok"] is False  # daemon only
        worker.join(WAIT_S)
        assert not worker.is_alive()
    finally:
        control.stop.set()
        tap.close()
        time.sleep(0.2)  # the last samples in flight
        samples = list(listener.samples)
        listener.close()

    summary = result["summary"]
    assert summary["interrupted"] is True  # the stop ended the run mid-attempt
    decoded: dict[str, list] = {}
    for key, payload, att in samples:
        domain, *name, dds_type, type_hash = key.split("/")
        ros_type = {m.dds_type_name(t.type): t.type for t in m.RECORDER_TOPICS}[dds_type]
        assert domain == "0"
        assert type_hash == STORE.hash_rihs01(ros_type)  # the key carries the type's hash
        assert att is not None and len(att) == 8 + 8 + 1 + 16  # rmw_zenoh's attachment
        decoded.setdefault("/".join(name), []).append(STORE.deserialize_cdr(payload, ros_type))
    assert set(decoded) == {"joint_states", "tf", "diagnostics", "attempts", "roi_markers"}

    for js in decoded["joint_states"]:
        assert js.name == ["joint1", "joint2", "joint3"] and len(js.position) == 3
    frames = Counter((t.header.frame_id, t.child_frame_id)
                     for msg in decoded["tf"] for t in msg.transforms)
    assert set(frames) == {("arm", "tool"), ("arm", "camera_optical")}
    assert frames[("arm", "tool")] == len(decoded["joint_states"])

    events = [json.loads(s.data) for s in decoded["attempts"]]
    ids = [e["attempt"] for e in events]
    assert len(ids) == len(set(ids)) == 2  # one event per attempt
    finished = [e for e in events if e["outcome"] != "interrupted"]
    assert len(finished) == summary["attempts"] == 1
    assert events[-1]["outcome"] == "interrupted"
    assert finished[0]["outcome"] in ("success", "failure") and "stages" in finished[0]
    assert set(finished[0]["target"]["occupied"]) == {"1", "2", "3", "4"}

    assert len(decoded["roi_markers"]) == 2
    assert all(len(ma.markers) == 36 for ma in decoded["roi_markers"])
    names = {s.name for d in decoded["diagnostics"] for s in d.status}
    assert names == {"harvester: state", "harvester: arm", "harvester: link"}
    levels = [d.status[0].level for d in decoded["diagnostics"]]
    assert 1 in levels  # WARN while paused
    links = [{kv.key: kv.value for kv in d.status[2].values} for d in decoded["diagnostics"]]
    assert any(int(link["zenoh_peers"]) >= 1 for link in links)  # the listener, connected
    assert max(int(link["control_refused"]) for link in links) >= 2


def test_bridge_announces_rmw_zenoh_liveliness_tokens(tmp_path):
    from harvester.app.ros import messages as m
    from harvester.app.ros.bridge import Bridge

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    ros = config_from_mapping({"ros": {"listen": endpoint, "namespace": "left"}}).ros
    bridge = Bridge(ros).open()
    listener = Listener(endpoint)
    try:
        keys: list[str] = []
        deadline = time.monotonic() + WAIT_S
        while len(keys) < 1 + len(m.BRIDGE_TOPICS) and time.monotonic() < deadline:
            keys = [str(r.ok.key_expr) for r in listener.session.liveliness().get(
                "@ros2_lv/0/**", timeout=5.0) if r.ok is not None]
        assert any(k.endswith("/NN/%/%left/harvester") for k in keys)
        published = {k.split("/")[9] for k in keys if "/MP/" in k}
        assert published == {"%left%joint_states", "%tf", "%diagnostics", "%left%attempts",
                             "%left%roi_markers"}
        # no control queryable without a handler
        assert list(listener.session.get("@harvester/0/left/control", payload="{}",
                                         timeout=1.0)) == []
    finally:
        listener.close()
        bridge.close()
