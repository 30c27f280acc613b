"""The headless daemon: safe stop on signals, reload, sd_notify, crash recovery, control
socket, and a short soak; plus the machine's stop route on fake devices."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import sqlite3
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import structlog
from fakes.cycle import Sphere, rig
from fakes.process import LoggedProcess

from harvester.app.daemon.control import ControlServer, read_line, request
from harvester.app.daemon.sdnotify import Notifier, socket_address
from harvester.config import Config
from harvester.records import AttemptStore, FailureReason, Outcome
from states.context import Context
from states.machine import HarvestMachine
from states.policies import get_policy

ROOT = Path(__file__).resolve().parents[1]
CONFIG = Config()
HOME = np.array(CONFIG.arm.home)

#: One attempt per simulated section keeps a section at a few seconds of CPU.
TOML = '[harvest]\nmax_attempts = 1\n[logging]\nlevel = "debug"\nformat = "json"\n'
ATTEMPT_STATES = ("align", "separate.bottom_push", "separate.upward_zigzag", "separate.drag")


# --------------------------------------------------------------------------------------
# The stop route of the machine, on fake devices (fast, in-process)
# --------------------------------------------------------------------------------------


def _machine(tmp_path, spheres):
    r = rig(spheres, CONFIG)
    store = AttemptStore(tmp_path / "h.db", clock=r.world.clock)
    run = store.start_run("fake", "paper")
    ctx = Context.create(CONFIG, r.devices, get_policy("paper"), store, run, structlog.get_logger())
    return r, store, ctx


def test_a_stop_brakes_the_motion_retreats_and_records_interrupted(tmp_path):
    r, store, ctx = _machine(tmp_path, [Sphere(np.array([0.0, 0.40, 0.30]), 0.015)])
    velocities: list[np.ndarray] = []
    armed = {"at": None}
    send = r.arm.send_setpoint

    def setpoint(position, velocity, acceleration):
        send(position, velocity, acceleration)
        velocities.append(np.asarray(velocity, dtype=float).copy())
        if armed["at"] is not None and len(velocities) == armed["at"]:
            ctx.stop_requested.set()

    r.arm.send_setpoint = setpoint

    def on_enter(state, _ctx):
        if state == "separate.upward_zigzag":
            armed["at"] = len(velocities) + 40  # well inside the rise

    paths = []
    ctx.before_motion = lambda _c, path: paths.append(path)
    machine = HarvestMachine(ctx, on_enter)
    assert machine.run() == "done"
    assert "interrupted" in ctx.history
    assert ctx.history[ctx.history.index("interrupted") - 1] == "separate.upward_zigzag"
    (rec,) = store.attempts()
    assert rec.outcome is Outcome.INTERRUPTED
    assert rec.failure_reason == FailureReason.INTERRUPTED.value
    assert rec.failure_stage == "central"
    assert rec.stages["whole"].outcome is Outcome.INTERRUPTED
    # The motion braked smoothly: after the stop the commanded speed falls to zero without
    # a jump larger than the acceleration limit allows in one cycle.
    i = armed["at"]
    dt = 1.0 / CONFIG.motion.control_rate_hz
    amax = np.array(CONFIG.motion.max_joint_acceleration)
    braking = np.array(velocities[i - 1 :])
    steps = np.abs(np.diff(braking, axis=0))
    brake_end = next(k for k, v in enumerate(braking) if np.all(v == 0))
    assert brake_end > 1  # it took several cycles, not an instant halt
    assert np.all(steps[:brake_end] <= amax * dt * 1.05 + 1e-9)
    # Then it retreated straight down to the travel height; the hook saw every motion.
    assert r.arm.tool()[2] == pytest.approx(CONFIG.harvest.safe_z, abs=1e-6)
    assert len(paths) >= 4 and all(p.shape[1] == 3 for p in paths)


def test_a_stop_before_any_attempt_ends_the_run(tmp_path):
    r, store, ctx = _machine(tmp_path, [Sphere(np.array([0.0, 0.40, 0.30]), 0.015)])
    ctx.stop_requested.set()
    assert HarvestMachine(ctx).run() == "done"
    assert ctx.history == ["idle", "interrupted"]
    assert store.attempts() == [] and r.arm.setpoints == 0


# --------------------------------------------------------------------------------------
# sd_notify and the control socket, in-process
# --------------------------------------------------------------------------------------


def _listen(address: str | bytes) -> socket.socket:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(address)
    s.settimeout(5.0)
    return s


def test_notifier_reaches_path_and_abstract_sockets(tmp_path):
    path = str(tmp_path / "notify.sock")
    abstract = f"@harvester-test-{os.getpid()}-{time.monotonic_ns()}"
    for address in (path, abstract):
        with contextlib.closing(_listen(socket_address(address))) as sock:
            n = Notifier({"NOTIFY_SOCKET": address, "WATCHDOG_USEC": "2000000"})
            assert n.enabled and n.watchdog_s == pytest.approx(2.0)
            assert n.ready(status="started") and n.watchdog()
            ready = sock.recv(4096).decode().split("\n")
            assert "READY=1" in ready and "STATUS=started" in ready
            assert f"MAINPID={os.getpid()}" in ready
            assert sock.recv(4096) == b"WATCHDOG=1"
            n.close()
    silent = Notifier({})
    assert not silent.enabled and not silent.ready()
    gone = Notifier({"NOTIFY_SOCKET": str(tmp_path / "nobody-here")})
    assert not gone.ready() and "nobody-here" in (gone.last_error or "")  # never raises


def test_control_server_answers_json_lines_and_refuses_garbage(tmp_path):
    seen = []

    def handler(req):
        seen.append(req)
        return {"ok": True, "echo": req["cmd"]}

    server = ControlServer(tmp_path / "ctl" / "sock", handler)
    server.start()
    try:
        assert request(server.path, "status") == {"ok": True, "echo": "status"}
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.connect(str(server.path))
            s.sendall(b'not json\n{"cmd": 3}\n{"cmd": "pause"}\n')
            data = b""
            while data.count(b"\n") < 3:
                data += s.recv(4096)
        answers = [json.loads(line) for line in data.splitlines()]
        assert [a["ok"] for a in answers] == [False, False, True]
        assert seen[-1] == {"cmd": "pause"}
        # A second server on the same path is refused while the first is alive.
        with pytest.raises(RuntimeError, match="another daemon"):
            ControlServer(server.path, handler).start()
    finally:
        server.close()
    assert not server.path.exists()


# --------------------------------------------------------------------------------------
# The daemon as a subprocess on the simulated robot
# --------------------------------------------------------------------------------------


class DaemonProcess(LoggedProcess):
    """``harvester daemon`` in a subprocess; its JSON log lines collected as they come."""

    def __init__(
        self,
        tmp_path: Path,
        *args: str,
        env: dict | None = None,
        toml: str = TOML,
        control: Path | None = None,
    ):
        self.dir = tmp_path
        self.config = tmp_path / "robot.toml"
        if not self.config.exists():
            self.config.write_text(toml)
        self.db = tmp_path / "h.db"
        self.control = control or tmp_path / "run" / "control.sock"
        argv = [
            "--config",
            str(self.config),
            "daemon",
            "--db",
            str(self.db),
            "--control",
            str(self.control),
            *args,
        ]
        super().__init__(argv, cwd=ROOT, env=env)


@pytest.fixture
def daemons():
    started: list[DaemonProcess] = []

    def start(*args, **kw) -> DaemonProcess:
        d = DaemonProcess(*args, **kw)
        started.append(d)
        return d

    yield start
    for d in started:
        d.close()


def _in_attempt(e: dict) -> bool:
    return e.get("event") == "state" and e.get("state") in ATTEMPT_STATES[1:]


def _records(db: Path) -> dict[int, tuple]:
    with contextlib.closing(sqlite3.connect(db)) as con:
        attempts = con.execute(
            "SELECT id, run_id, target, outcome, failure_reason, occupancy, plan FROM attempts"
        ).fetchall()
        stages = con.execute("SELECT attempt_id, stage, outcome FROM stages").fetchall()
    out = {a[0]: (a, sorted(s for s in stages if s[0] == a[0])) for a in attempts}
    return out


def test_sigterm_mid_pick_brakes_retreats_parks_and_records_interrupted(tmp_path, daemons):
    d = daemons(tmp_path)
    d.event("daemon_started", timeout=60)
    e = d.wait_for(_in_attempt)
    d.signal(signal.SIGTERM)
    t0 = time.monotonic()
    assert d.wait() == 0, d.other[-20:]
    took = time.monotonic() - t0
    names = d.names()
    assert names.index("stop_requested") < names.index("run_interrupted")
    assert names.index("attempt_interrupted") < names.index("parked")
    stop = d.event("stop_taken")
    assert stop["state"] in ATTEMPT_STATES or stop["state"] in ("cut", "retreat", "abort")
    parked = d.event("parked")
    assert np.allclose(parked["joints"], HOME, atol=2e-3)
    assert d.event("daemon_stopped")["exit_code"] == 0
    assert took < 60, f"the stop took {took:.1f} s"
    with AttemptStore(d.db) as store:
        (rec,) = store.attempts()
    assert rec.id == e["attempt"]
    assert rec.outcome is Outcome.INTERRUPTED and rec.failure_reason == "interrupted"
    assert rec.failure_stage in ("bottom", "central", "top", "whole")


@pytest.mark.slow
def test_sighup_rejects_a_bad_file_and_keeps_running_then_takes_a_good_one(tmp_path, daemons):
    d = daemons(tmp_path, "--sections", "2")
    started = d.event("section_started", section=0)
    old_sha = started["config_sha"]
    d.config.write_text(TOML + "[separation]\nr = -0.05\n")
    d.signal(signal.SIGHUP)
    bad = d.event("config_rejected")
    assert "robot.toml" in bad["error"] and "separation.r" in bad["error"]
    assert bad["keeping"] == old_sha
    status = request(d.control, "status")
    assert status["ok"] and status["config_sha"] == old_sha and not status["stopping"]
    n = len(d.events)
    d.wait_for(lambda e: e.get("event") == "state", after=n)  # still harvesting
    d.config.write_text(TOML + "[separation]\ndz = 0.012\n")
    d.signal(signal.SIGHUP)
    scheduled = d.event("config_reload_scheduled")
    new_sha = scheduled["config_sha"]
    assert new_sha != old_sha and scheduled["applies"] == "between attempts"
    nxt = d.event("section_started", section=1)
    assert nxt["config_sha"] == new_sha
    assert d.names().index("config_reloaded") < d.events.index(nxt)
    d.signal(signal.SIGTERM)
    assert d.wait() == 0


def test_sd_notify_ready_status_watchdog_and_stopping(tmp_path, daemons):
    address = f"@harvester-daemon-test-{os.getpid()}-{time.monotonic_ns()}"
    with contextlib.closing(_listen(socket_address(address))) as sock:
        d = daemons(
            tmp_path,
            "--start-paused",
            env={"NOTIFY_SOCKET": address, "WATCHDOG_USEC": "400000"},
        )
        messages: list[str] = []
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and sum(m == "WATCHDOG=1" for m in messages) < 2:
            with contextlib.suppress(TimeoutError):
                messages.append(sock.recv(4096).decode())
        d.signal(signal.SIGTERM)
        assert d.wait() == 0
        sock.settimeout(1.0)
        with contextlib.suppress(TimeoutError):
            while True:
                messages.append(sock.recv(4096).decode())
    fields = [set(m.split("\n")) for m in messages]
    ready = next(f for f in fields if "READY=1" in f)
    assert f"MAINPID={d.proc.pid}" in ready and "STATUS=paused" in ready
    assert sum("WATCHDOG=1" in f for f in fields) >= 2
    assert any(any(x.startswith("STATUS=") for x in f) for f in fields)
    assert any("STOPPING=1" in f for f in fields)


PROBE = """
import socket, sys
s = socket.socket(socket.AF_UNIX)
try:
    s.connect(sys.argv[1])
except PermissionError:
    sys.exit(3)
sys.exit(0)
"""


def _as_nobody(*args: str) -> int | None:
    """Run a Python snippet as user 65534; its exit status (None: impossible here)."""
    if os.getuid() != 0:
        return None
    for python in (sys.executable, "/usr/bin/python3"):
        try:
            return subprocess.run(
                [python, "-c", *args], user=65534, cwd="/", timeout=30, check=False
            ).returncode
        except (PermissionError, FileNotFoundError):
            continue
    return None


def test_control_socket_is_owner_only_and_answers(tmp_path, daemons):
    base = tmp_path / "shared"
    base.mkdir()
    for p in (base, *base.parents):  # others may walk down to it: only its own modes guard it
        if p == Path("/") or p == Path("/tmp"):
            break
        os.chmod(p, os.stat(p).st_mode | 0o005)
    d = daemons(tmp_path, "--start-paused", control=base / "run" / "control.sock")
    assert d.event("paused", timeout=60)["at"] == "between sections"
    st_dir, st_sock = os.stat(d.control.parent), os.stat(d.control)
    assert stat.S_IMODE(st_dir.st_mode) == 0o700 and stat.S_ISSOCK(st_sock.st_mode)
    assert stat.S_IMODE(st_sock.st_mode) == 0o600
    assert st_sock.st_uid == os.getuid() == st_dir.st_uid
    status = request(d.control, "status")
    assert status["ok"] and status["paused"] and status["pid"] == d.proc.pid
    assert status["phase"] == "between sections"
    # Another user is refused by the directory's mode, and by the socket's own mode too.
    refused = _as_nobody(PROBE, str(d.control))
    if refused is not None:
        assert refused == 3
        os.chmod(d.control.parent, 0o755)
        try:
            assert _as_nobody(PROBE, str(d.control)) == 3
        finally:
            os.chmod(d.control.parent, 0o700)
    assert request(d.control, "fly")["ok"] is False
    assert request(d.control, "resume")["paused"] is False
    d.event("resumed", at="between sections")
    assert request(d.control, "pause")["paused"] is True
    n = len(d.events)
    held = d.event("paused", timeout=90, after=n)  # held at the next state entry or motion
    assert held["at"].startswith("before")
    assert request(d.control, "status")["holding"] == held["at"]
    assert request(d.control, "stop")["stopping"] is True
    assert d.wait() == 0
    assert not d.control.exists()


@pytest.mark.slow
def test_kill_9_then_restart_keeps_every_record_marks_the_attempt_and_homes_first(
    tmp_path, daemons
):
    first = daemons(tmp_path, "--sections", "3")
    first.event("section_finished", section=0)
    n = len(first.events)
    second = first.wait_for(_in_attempt, after=n)
    first.proc.kill()  # SIGKILL: no clean-up at all
    first.wait()
    before = _records(first.db)
    assert before[second["attempt"]][0][3] == "in_progress"
    finished = [k for k, v in before.items() if v[0][3] != "in_progress"]
    assert finished  # the first section's attempt

    again = daemons(tmp_path, "--sections", "1")
    marked = again.event("interrupted_attempts_marked")
    assert marked["attempts"] == [second["attempt"]]
    assert again.event("homing")["reason"] == "after an interrupted attempt"
    again.event("homed")
    again.signal(signal.SIGTERM)
    assert again.wait() == 0
    names = again.names()
    first_motion = min(
        (i for i, x in enumerate(names) if x in ("motion", "state")), default=len(names)
    )
    assert names.index("homed") < first_motion  # homed before any other motion
    after = _records(again.db)
    assert set(before) <= set(after)
    for k in finished:
        assert after[k] == before[k]
    row, _ = after[second["attempt"]]
    assert row[3] == "interrupted" and row[4] == "interrupted"
    with contextlib.closing(sqlite3.connect(again.db)) as con:
        assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"


@pytest.mark.slow
def test_short_soak_no_missing_record_and_bounded_memory(tmp_path, daemons):
    sections = 4
    d = daemons(tmp_path, "--sections", str(sections), "--no-control")
    assert d.wait(timeout=400) == 0, d.other[-20:]
    done = [e for e in d.events if e.get("event") == "section_finished"]
    assert [e["section"] for e in done] == list(range(sections))
    rss = [e["rss_mib"] for e in done]
    # Bound: the later sections' median at most 96 MiB over the first section (imports,
    # caches, the first scene: 66 MiB was seen on a clean CI machine, 287 -> 349, 353, 353).
    # The median, as one section can sit tens of MiB higher for a while (a bigger scene's
    # allocator high-water mark: 287 -> 297, 297, 348 was seen too); without the daemon's
    # collection between sections this grew by about 100 MiB a section, 200 in the median.
    assert float(np.median(rss[1:])) - rss[0] < 96, rss
    with AttemptStore(d.db) as store:
        records = store.attempts()
    assert len({r.run_id for r in records}) <= sections
    assert sum(e["attempts"] for e in done) == len(records)
    assert all(r.outcome in (Outcome.SUCCESS, Outcome.FAILURE) for r in records)
    assert all("whole" in r.stages for r in records)
    assert [r.id for r in records] == list(range(1, len(records) + 1))


def test_a_fault_holds_the_daemon_until_an_explicit_reset(tmp_path, monkeypatch):
    """In-process, on fake devices: an e-stop in section 0 ends it without parking; the
    daemon waits for 'reset', homes again and harvests section 1."""
    import io

    import harvester.app.compose as app
    from harvester.app.daemon.service import Daemon
    from harvester.config import config_from_mapping
    from sim_drivers.platform import SimulatedPlatform

    rigs = []

    def backend(config, **options):
        spheres = [Sphere(np.array([0.0, 0.40, 0.30]), 0.015)]
        r = rig(spheres, config, estop_after=None if rigs else 60)
        rigs.append(r)
        return r.devices

    monkeypatch.setattr(app, "load_backend", lambda name: backend)
    config = config_from_mapping({"harvest": {"max_attempts": 1}, "logging": {"format": "json"}})
    logs = io.StringIO()
    d = Daemon(
        config,
        SimulatedPlatform(sections=2),
        db=tmp_path / "h.db",
        backend="fake",
        log_stream=logs,
    )
    answers = []

    def operator():
        deadline = time.monotonic() + 60
        while d.status()["phase"] != "fault" and time.monotonic() < deadline:
            time.sleep(0.05)
        answers.append(d._command({"cmd": "status"}))
        answers.append(d._command({"cmd": "reset"}))

    t = threading.Thread(target=operator)
    t.start()
    assert d.run() == 0
    t.join(5)
    events = [json.loads(line) for line in logs.getvalue().splitlines()]
    names = [e["event"] for e in events]
    assert answers[0]["phase"] == "fault" and "emergency" in answers[0]["fault"]
    assert answers[1]["ok"]
    assert names.index("section_fault") < names.index("fault_reset") < names.index("parked")
    assert [e["reason"] for e in events if e["event"] == "homing"] == ["start-up", "after a fault"]
    assert d._command({"cmd": "reset"})["ok"] is False  # nothing to reset any more
    with AttemptStore(tmp_path / "h.db") as store:
        first, second = store.attempts()
    assert first.failure_reason == "emergency_stop" and second.outcome is Outcome.SUCCESS


def test_the_control_directory_must_be_private(tmp_path):
    from harvester.app.daemon.control import ControlError, secure_directory

    fresh = tmp_path / "a" / "b"
    secure_directory(fresh)
    assert stat.S_IMODE(os.stat(fresh).st_mode) == 0o700
    shared = tmp_path / "shared"
    shared.mkdir(mode=0o755)
    os.chmod(shared, 0o755)
    with pytest.raises(ControlError, match="lets other users in"):
        secure_directory(shared)
    assert stat.S_IMODE(os.stat(shared).st_mode) == 0o755  # an existing mode is never changed


def test_only_device_free_sections_reload_between_attempts():
    import dataclasses

    from harvester.app.daemon.service import live_change

    base = Config()
    harvest = dataclasses.replace(base, harvest=dataclasses.replace(base.harvest, safe_z=0.07))
    motion = dataclasses.replace(
        base, motion=dataclasses.replace(base.motion, max_cartesian_velocity=0.4)
    )
    assert live_change(base, harvest) and live_change(base, base)
    assert not live_change(base, motion)  # the devices were built with the motion limits


def test_reload_rejects_a_learned_detector_whose_weights_do_not_load(tmp_path):
    import io

    from harvester.app.daemon.platform import OperatorPlatform
    from harvester.app.daemon.service import Daemon

    cfg = tmp_path / "robot.toml"
    d = Daemon(Config(), OperatorPlatform(0), config_path=str(cfg), log_stream=io.StringIO())
    cfg.write_text(f'[perception]\ndetector = "learned"\n'
                   f'detector_weights = "{tmp_path / "missing.pt"}"\n')
    d.reload()
    assert d._pending is None  # rejected: the running configuration stays
    cfg.write_text('[perception]\ndetector = "learned"\n')  # the shipped weights
    d.reload()
    assert d._pending is not None and d._pending.perception.detector == "learned"


# --------------------------------------------------------------------------------------
# Hostile input: the control socket, the reload and the watchdog survive it
# --------------------------------------------------------------------------------------


def _line(sock: socket.socket, timeout: float = 5.0) -> bytes:
    """One answer line from ``sock`` (b"" when the server closed it first)."""
    sock.settimeout(timeout)
    return read_line(sock)


@pytest.fixture
def echo_server(tmp_path):
    server = ControlServer(tmp_path / "ctl" / "sock", lambda req: {"ok": True, "cmd": req["cmd"]},
                           line_timeout_s=1.0)
    server.start()
    yield server
    server.close()


def test_control_server_answers_hostile_lines_and_keeps_serving(echo_server):
    from harvester.app.daemon.control import MAX_LINE

    hostile = [
        b"[" * 3000,  # RecursionError in json.loads before the depth check
        b"{" * 3000,
        b'{"cmd": ' + b"[" * 1000 + b"]" * 1000 + b"}",
        b'{"cmd": "status", "n": ' + b"9" * 4000 + b"}",
        b"\xff\xfe\x00garbage",
        b'"just a string"',
        b'{"cmd": "' + b"x" * 3000 + b'"}',
    ]
    for line in hostile:
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.connect(str(echo_server.path))
            s.sendall(line + b"\n")
            answer = _line(s)
        assert answer.count(b"\n") == 1, (line[:40], answer)
        assert isinstance(json.loads(answer)["ok"], bool), (line[:40], answer)
        assert request(echo_server.path, "status", timeout=2.0)["ok"], line[:40]
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:  # a line too long
        s.connect(str(echo_server.path))
        with contextlib.suppress(OSError):  # the server may close before we are done
            s.sendall(b"x" * (4 * MAX_LINE))
        answer = json.loads(_line(s))
    assert answer["ok"] is False and "longer than" in answer["error"]
    assert request(echo_server.path, "status", timeout=2.0)["ok"]


def test_a_slow_client_never_delays_another_and_is_timed_out(echo_server):
    done = threading.Event()
    closed: list[float] = []

    def drip():  # one byte at a time, never a whole line
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.connect(str(echo_server.path))
            t0 = time.monotonic()
            with contextlib.suppress(OSError):
                while not done.is_set() and time.monotonic() - t0 < 10:
                    s.sendall(b" ")
                    time.sleep(0.3)
                    s.setblocking(False)
                    with contextlib.suppress(BlockingIOError):
                        if s.recv(4096) == b"":
                            break
                    s.setblocking(True)
            closed.append(time.monotonic() - t0)

    idle = [socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) for _ in range(3)]
    for s in idle:  # connected, silent
        s.connect(str(echo_server.path))
    dripper = threading.Thread(target=drip)
    dripper.start()
    try:
        time.sleep(0.2)
        t0 = time.monotonic()
        assert request(echo_server.path, "stop", timeout=2.0) == {"ok": True, "cmd": "stop"}
        assert time.monotonic() - t0 < 1.0
        for s in idle:  # the silent ones get a one-line answer and are closed
            answer = json.loads(_line(s, timeout=5.0))
            assert answer["ok"] is False and "timed out" in answer["error"]
        dripper.join(10)
        assert closed and closed[0] < 5.0, closed  # a whole line within line_timeout_s
    finally:
        done.set()
        dripper.join(10)
        for s in idle:
            s.close()


def test_too_many_clients_are_refused_with_an_answer(tmp_path):
    server = ControlServer(tmp_path / "ctl" / "sock", lambda req: {"ok": True}, max_clients=2,
                    line_timeout_s=5.0)
    server.start()
    held = [socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) for _ in range(2)]
    try:
        for s in held:
            s.connect(str(server.path))
        deadline = time.monotonic() + 5
        while len(server._clients) < 2:  # both accepted (the machine may be busy)
            assert time.monotonic() < deadline
            time.sleep(0.02)
        answer = request(server.path, "status", timeout=5.0)
        assert answer["ok"] is False and "busy" in answer["error"]
        held.pop().close()
        deadline = time.monotonic() + 5
        while not request(server.path, "status", timeout=2.0)["ok"]:
            assert time.monotonic() < deadline
            time.sleep(0.05)
    finally:
        for s in held:
            s.close()
        server.close()


def _in_process_daemon(tmp_path, **kw):
    """A paused daemon (``run`` in a thread, as a test embeds it: the signal handler's
    queue is fed directly), its config file and its log."""
    import io

    from harvester.app.daemon.platform import OperatorPlatform
    from harvester.app.daemon.service import Daemon

    cfg = tmp_path / "robot.toml"
    cfg.write_text(TOML)
    logs = io.StringIO()
    d = Daemon(Config(), OperatorPlatform(0), config_path=str(cfg), db=tmp_path / "h.db",
               start_paused=True, log_stream=logs, **kw)
    result: list[int] = []
    t = threading.Thread(target=lambda: result.append(d.run()), daemon=True)
    t.start()
    deadline = time.monotonic() + 30
    while d.status()["phase"] != "between sections" or "paused" not in logs.getvalue():
        assert time.monotonic() < deadline, logs.getvalue()
        time.sleep(0.02)
    return d, cfg, logs, t, result


def _events(logs) -> list[dict]:
    return [json.loads(line) for line in logs.getvalue().splitlines() if line.startswith("{")]


def test_any_failure_in_a_reload_is_a_rejected_reload_and_sigterm_still_stops(
    tmp_path, monkeypatch
):
    import harvester.app.daemon.service as service

    d, cfg, logs, t, result = _in_process_daemon(tmp_path)
    try:
        sha = d.status()["config_sha"]

        def rejected(n: int) -> None:
            deadline = time.monotonic() + 10
            while sum(e["event"] == "config_rejected" for e in _events(logs)) < n:
                assert time.monotonic() < deadline, _events(logs)[-5:]
                time.sleep(0.02)

        for i, text in enumerate(("[separation]\nr = 1" + "0" * 400 + "\n",
                                  "x = " + "[" * 3000 + "\n")):
            cfg.write_text(text)
            d._events.put(("signal", signal.SIGHUP))
            rejected(i + 1)
        real = service.load_config
        monkeypatch.setattr(service, "load_config", lambda p: (_ for _ in ()).throw(
            ZeroDivisionError("a bug in validation")))
        d._events.put(("signal", signal.SIGHUP))
        rejected(3)
        monkeypatch.setattr(service, "load_config", real)
        d._events.put(("signal", signal.SIGTERM))
        t.join(30)
        assert not t.is_alive() and result == [0]
    finally:
        d.stop.set()
        t.join(10)
    rejected = [e for e in _events(logs) if e["event"] == "config_rejected"]
    assert "robot.toml: separation.r: value out of range" in rejected[0]["error"]
    assert "robot.toml: nesting too deep" in rejected[1]["error"]
    assert "ZeroDivisionError" in rejected[2]["error"]
    assert all(e["keeping"] == sha for e in rejected) and d._pending is None
    assert "stop_requested" in [e["event"] for e in _events(logs)]


def test_the_watchdog_is_refreshed_while_homing(tmp_path):
    from types import SimpleNamespace

    from harvester.app.daemon.platform import OperatorPlatform
    from harvester.app.daemon.service import Daemon
    from harvester.logs import configure_logging

    class Pings(Notifier):
        def __init__(self) -> None:
            super().__init__({})
            self.watchdog_s = 0.4
            self.pings: list[float] = []

        def watchdog(self) -> bool:
            self.pings.append(time.monotonic())
            return True

    class SlowArm:  # homing takes five watchdog intervals
        def read_state(self):
            return SimpleNamespace(enabled=True, position=np.zeros(3))

        def home(self) -> None:
            time.sleep(2.0)

    import io

    logs = io.StringIO()
    configure_logging("json", "info", logs)
    n = Pings()
    d = Daemon(Config(), OperatorPlatform(0), notifier=n, log_stream=logs)
    watchdog = threading.Thread(target=d._watchdog, daemon=True)
    watchdog.start()
    try:
        t0 = time.monotonic()
        d._on_start(SimpleNamespace(devices=SimpleNamespace(arm=SlowArm())))
        t1 = time.monotonic()
        time.sleep(1.2)  # after homing, quiet: the watchdog is withheld again
    finally:
        d._done.set()
        watchdog.join(5)
    late = [p for p in n.pings if t0 + 0.6 < p <= t1]  # past the last beat's interval
    assert len(late) >= 3, (n.pings, t0, t1)
    assert "watchdog_withheld" in logs.getvalue()
    assert d._homed


def test_hostile_reloads_and_control_lines_leave_the_daemon_stoppable(tmp_path, daemons):
    """The real process and real signals: SIGHUP with files that overflowed or recursed,
    control lines that killed the server, a dripping client; then status, then SIGTERM."""
    d = daemons(tmp_path, "--start-paused")
    d.event("paused", timeout=60)
    for i, text in enumerate(("[separation]\nr = 1" + "0" * 400 + "\n",
                              "x = " + "[" * 3000 + "\n", "x = " + "{a = " * 3000 + "\n")):
        d.config.write_text(text)
        n = len(d.events)
        d.signal(signal.SIGHUP)
        bad = d.event("config_rejected", after=n, timeout=30)
        assert bad["error"].startswith(f"{d.config}: ") and "\n" not in bad["error"]
        assert sum(name == "config_rejected" for name in d.names()) == i + 1
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as slow:
        slow.connect(str(d.control))
        slow.sendall(b"{")  # and nothing more for now
        for line in (b"[" * 3000, b"{" * 3000 + b"}" * 3000, b"\x00\xff" * 100):
            with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
                s.connect(str(d.control))
                s.sendall(line + b"\n")
                assert json.loads(_line(s))["ok"] is False
        status = request(d.control, "status", timeout=3.0)
        assert status["ok"] and status["paused"] and not status["stopping"]
    d.signal(signal.SIGTERM)
    assert d.wait() == 0, d.other[-20:]
    assert d.event("daemon_stopped")["exit_code"] == 0
