"""``harvester daemon --ros --record``: the daemon's tap on fake devices, in process. The
bridge's control queryable answers with the daemon's own command handler (the socket's),
and the recording holds the section's attempts, joint states and diagnostics."""

from __future__ import annotations

import io
import json
import socket
import threading
import time

import numpy as np
import pytest

zenoh = pytest.importorskip("zenoh")
pytest.importorskip("mcap")
pytest.importorskip("rosbags")

from fakes.cycle import Sphere, rig  # noqa: E402

from harvester.app.zenoh_peer import peer_config  # noqa: E402
from harvester.config import config_from_mapping  # noqa: E402


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_daemon_serves_its_commands_over_zenoh_and_records(tmp_path, monkeypatch):
    import harvester.app.compose as app
    from harvester.app.daemon.service import Daemon
    from harvester.app.ros.bridge import Bridge, control_key
    from harvester.app.ros.recorder import Recorder, info
    from harvester.app.ros.tap import Tap
    from sim_drivers.platform import SimulatedPlatform

    def backend(config, **options):
        return rig([Sphere(np.array([0.0, 0.40, 0.30]), 0.015)], config).devices

    monkeypatch.setattr(app, "load_backend", lambda name: backend)
    endpoint = f"tcp/127.0.0.1:{_port()}"
    token_file = tmp_path / "ctl" / "ros-control.token"
    config = config_from_mapping({
        "harvest": {"max_attempts": 1}, "logging": {"format": "json"},
        "ros": {"listen": endpoint, "control_token_file": str(token_file)},
    })
    logs = io.StringIO()
    d = Daemon(config, SimulatedPlatform(sections=1), db=tmp_path / "h.db", backend="fake",
               log_stream=logs, start_paused=True)
    rec = tmp_path / "daemon.mcap"
    bridge = Bridge(config.ros, d.command, token_file).open()
    d.tap = Tap([Recorder(rec), bridge], config.ros, paused=lambda: not d.running).start()

    conf = peer_config(connect=[endpoint])
    session = zenoh.open(conf)

    def ask(cmd: str, token: str | None) -> dict:
        payload = {"cmd": cmd} if token is None else {"cmd": cmd, "token": token}
        deadline = time.monotonic() + 60
        while True:  # the session may still be connecting
            oks = [r.ok for r in session.get(control_key(0), payload=json.dumps(payload),
                                             timeout=5.0) if r.ok is not None]
            if oks or time.monotonic() > deadline:
                break
        assert len(oks) == 1
        return json.loads(oks[0].payload.to_bytes())

    code: list[int] = []
    t = threading.Thread(target=lambda: code.append(d.run()))
    t.start()
    try:
        token = token_file.read_text().strip()
        assert ask("resume", None)["ok"] is False  # no token: refused
        assert d.status()["paused"] is True
        status = ask("status", token)
        assert status["ok"] and status["paused"] is True and "phase" in status
        assert ask("reset", token) == {"ok": False,
                                       "error": "nothing to reset: the daemon is not in fault"}
        assert ask("resume", token)["paused"] is False
        t.join(120)
        assert not t.is_alive() and code == [0]
    finally:
        d.request_stop("test")
        t.join(30)
        session.close()
        d.tap.close()

    summary = info(rec)
    counts = {c.topic: c.messages for c in summary.channels}
    assert counts.get("/attempts") == 1, (counts, logs.getvalue()[-3000:])
    assert counts["/joint_states"] > 10 and counts["/diagnostics"] >= 2
    assert counts["/roi_markers"] == 1 and counts["/path/planned"] >= 3
    assert not token_file.exists()  # the bridge removes its secret when it stops


def test_an_attempt_a_fault_ends_still_gets_its_event(tmp_path, monkeypatch):
    """An e-stop mid-attempt: the run ends in fault, and the attempt's event says so."""
    import harvester.app.compose as app
    from harvester.app.compose import run_harvest
    from harvester.app.ros import messages as m
    from harvester.app.ros.tap import Tap
    from harvester.records import AttemptStore

    def backend(config, **options):
        return rig([Sphere(np.array([0.0, 0.40, 0.30]), 0.015)], config,
                   estop_after=60).devices

    monkeypatch.setattr(app, "load_backend", lambda name: backend)
    config = config_from_mapping({"harvest": {"max_attempts": 1}})
    got = []

    class Out:
        topics = frozenset({m.ATTEMPTS, m.DIAGNOSTICS})

        def write(self, topic, data, stamp_ns):
            got.append((topic, m.deserialize(data, topic.type)))

        def close(self):
            pass

    with Tap([Out()], config.ros) as tap, AttemptStore(tmp_path / "h.db") as store:
        summary = run_harvest(config, backend="fake", store=store, **tap.hooks())
    assert summary["final_state"] == "fault"
    events = [json.loads(msg.data) for topic, msg in got if topic == m.ATTEMPTS]
    assert len(events) == 1 and events[0]["outcome"] == "failure"
    assert events[0]["failure_reason"] == "emergency_stop"
    states = [msg.status[0] for topic, msg in got if topic == m.DIAGNOSTICS]
    assert states[-1].level == m.ERROR and "emergency" in states[-1].message
