"""Issue #20 part 3 on the robot: the ``[coordinator]`` section, ``harvester coordinator``
as a process, arms talking to it over Zenoh on loopback, sections kept in step, and
``harvester daemon`` as one arm of the row."""

from __future__ import annotations

import signal
import socket
import threading
import time
from pathlib import Path

import pytest
from fakes.process import LoggedProcess

from harvester.app.coordinator import core
from harvester.app.coordinator.service import Coordinator
from harvester.app.coordinator.transport import DEFAULT_PREFIX, InProcess
from harvester.config import Config, ConfigError, config_from_mapping, load_config

ROOT = Path(__file__).resolve().parents[1]
RULES = core.Rules()


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# --------------------------------------------------------------------------------------
# [coordinator]
# --------------------------------------------------------------------------------------


def test_coordinator_section_defaults():
    c = Config().coordinator
    assert c.enabled is False and c.arm == 0 and c.base_x == 0.0
    assert c.endpoint == "tcp/127.0.0.1:7449" and c.allow_remote is False
    assert c.clearance_m == RULES.clearance  # config.py may not import the app's Rules
    assert c.prefix == DEFAULT_PREFIX
    ok = config_from_mapping({"coordinator": {"enabled": True, "arm": 1, "base_x": 0.6,
                                              "endpoint": "tcp/[::1]:7500"}})
    assert ok.coordinator.arm == 1 and ok.coordinator.endpoint == "tcp/[::1]:7500"
    remote = config_from_mapping({"coordinator": {"endpoint": "tcp/192.168.1.5:7449",
                                                  "allow_remote": True}})
    assert remote.coordinator.endpoint == "tcp/192.168.1.5:7449"


@pytest.mark.parametrize("toml, key, says", [
    ("arm = -1", "coordinator.arm", "must be >= 0"),
    ('arm = "one"', "coordinator.arm", "expected an integer"),
    ("arm = 1.5", "coordinator.arm", "expected an integer"),
    ("base_x = nan", "coordinator.base_x", "finite"),
    ("clearance_m = inf", "coordinator.clearance_m", "finite"),
    ("clearance_m = -0.1", "coordinator.clearance_m", "must be >= 0"),
    ('enabled = "yes"', "coordinator.enabled", "expected a boolean"),
    ('endpoint = "tcp/10.0.0.7:7449"', "coordinator.endpoint", "allow_remote"),
    ('endpoint = "tcp/0.0.0.0:7449"', "coordinator.endpoint", "not a loopback"),
    ('endpoint = "127.0.0.1:7449"', "coordinator.endpoint", "expected an endpoint"),
    ('prefix = "harvester/*"', "coordinator.prefix", "wildcards"),
    ('prefix = ""', "coordinator.prefix", "key prefix"),
    ("wait_s = 0", "coordinator.wait_s", "must be > 0"),
    ("clearence_m = 0.3", "coordinator.clearence_m", "did you mean 'clearance_m'"),
])
def test_coordinator_section_errors_are_one_line_naming_the_key(tmp_path, toml, key, says):
    path = tmp_path / "robot.toml"
    path.write_text(f"[coordinator]\n{toml}\n")
    with pytest.raises(ConfigError) as err:
        load_config(path)
    assert err.value.key == key
    assert says in str(err.value) and "\n" not in str(err.value)


def test_command_line_errors_are_one_line_exit_2(capsys, tmp_path):
    from harvester.app.cli.main import main

    bad = tmp_path / "bad.toml"
    bad.write_text("[coordinator]\narm = -3\n")
    for argv, says in (
        (["coordinator", "--endpoint", "tcp/10.1.2.3:7449"], "--endpoint: 'tcp/10.1.2.3:7449' "
                                                               "is not a loopback address"),
        (["coordinator", "--clearance", "-1"], "--clearance: expected a finite number >= 0"),
        (["coordinator", "--clearance", "nan"], "--clearance: expected a finite number >= 0"),
        (["coordinator", "--arms", "0"], "--arms: expected an integer 1..64"),
        (["daemon", "--coordinator", "tcp/10.1.2.3:7449"], "--coordinator: 'tcp/10.1.2.3"),
        (["daemon", "--coordinator", "bogus"], "--coordinator: expected an endpoint"),
        (["daemon", "--arm", "-1"], "--arm: expected an integer 0..63"),
        (["daemon", "--base-x", "inf"], "--base-x: expected a finite number"),
        (["--config", str(bad), "coordinator"], "coordinator.arm: must be >= 0"),
    ):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.startswith("harvester: error: ") and err.count("\n") == 1, err
        assert says in err, err


def test_a_taken_endpoint_is_one_line_exit_2(capsys):
    zenoh = pytest.importorskip("zenoh")
    from harvester.app.cli.main import main
    from harvester.app.coordinator.transport import zenoh_config

    endpoint = f"tcp/127.0.0.1:{_port()}"
    holder = zenoh.open(zenoh_config(listen=endpoint))
    try:
        assert main(["coordinator", "--endpoint", endpoint]) == 2
    finally:
        holder.close()
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and "cannot open a Zenoh session on" in err[0], err


# --------------------------------------------------------------------------------------
# Sections in step (the coordinator's rule for daemons harvesting section after section)
# --------------------------------------------------------------------------------------


def _choose(arm, tool_x, punnet_x, xs, finished=None, section=None):
    m = {"kind": "choose", "arm": arm, "finished": finished, "tool_x": tool_x,
         "punnet_x": punnet_x, "candidates": [[x, 0.4, 0.3, 0.28] for x in xs]}
    if section is not None:
        m["section"] = section
    return m


def test_an_arm_ahead_waits_for_the_other_to_leave_the_section_then_starts_afresh():
    c = Coordinator(RULES, expect=(0, 1))
    t = InProcess(c)
    assert t.request(_choose(0, -0.35, -0.35, [0.0], section=0))["kind"] == "wait"
    assert t.request(_choose(1, 0.95, 0.95, [0.6], section=0))["kind"] == "target"
    assert t.request(_choose(0, -0.35, -0.35, [0.0], section=0))["kind"] == "target"
    # arm 0 is done with section 0 and gone; arm 1 still works on it
    assert t.request({"kind": "leave", "arm": 0, "finished": True, "tool_x": -0.35,
                      "away": True, "section": 0}) == {"kind": "ok"}
    for _ in range(3):  # arm 0 at section 1 waits, however often it asks
        assert t.request(_choose(0, -0.35, -0.35, [0.0], section=1)) == {
            "kind": "wait", "index": None, "handed_over": False, "move": False}
    assert c.section_id == 0 and c.section.picked == ((0.0, 0.4, 0.3),)
    t.request({"kind": "leave", "arm": 1, "finished": True, "tool_x": 0.95, "away": True,
               "section": 0})
    # every arm has left: a fresh section (nothing picked), and arm 0 waits for arm 1's
    # detections there before it may take anything (the same x as the last section's pick)
    assert t.request(_choose(0, -0.35, -0.35, [0.0], section=1))["kind"] == "wait"
    assert c.section_id == 1 and c.section.picked == () and c.counts["sections"] == 1
    assert t.request(_choose(1, 0.95, 0.95, [0.6], section=1))["kind"] == "target"
    assert t.request(_choose(0, -0.35, -0.35, [0.0], section=1))["kind"] == "target"
    # a late leave for the old section changes nothing
    before = c.section
    assert t.request({"kind": "leave", "arm": 1, "finished": None, "tool_x": 0.95,
                      "away": True, "section": 0}) == {"kind": "ok"}
    assert c.section == before


# --------------------------------------------------------------------------------------
# harvester coordinator, a process; two arms over Zenoh
# --------------------------------------------------------------------------------------


class Process(LoggedProcess):
    """A ``harvester`` subprocess; its JSON log lines (stdout and stderr) collected."""

    EVENT_TIMEOUT = 60.0
    WAIT_TIMEOUT = 60.0

    def __init__(self, *argv: str, cwd: Path = ROOT):
        super().__init__(["--log-format", "json", *argv], cwd=cwd, json_stderr=True)


@pytest.fixture
def processes():
    started: list[Process] = []

    def start(*argv: str, **kw) -> Process:
        p = Process(*argv, **kw)
        started.append(p)
        return p

    yield start
    for p in started:
        p.close()


def _interval(tool_x: float, x: float, punnet_x: float) -> tuple[float, float]:
    return core.swept([tool_x, x, punnet_x], RULES.margin)


def test_the_coordinator_process_keeps_the_clearance_hands_over_and_stops_on_sigterm(
        processes):
    zenoh = pytest.importorskip("zenoh")
    from harvester.app.coordinator.transport import ZenohTransport, zenoh_config

    endpoint = f"tcp/127.0.0.1:{_port()}"
    coord = processes("--log-level", "debug", "coordinator", "--arms", "2",
                      "--clearance", "0.25", "--endpoint", endpoint)
    started = coord.event("coordinator_started")
    assert started["endpoint"] == endpoint and started["arms"] == 2
    sessions = [zenoh.open(zenoh_config(connect=endpoint)) for _ in range(2)]
    try:
        arm0, arm1 = (ZenohTransport(s, timeout_s=5.0) for s in sessions)
        arm0.connect(timeout_s=30.0)
        arm1.connect(timeout_s=30.0)
        # Row frame: arm 0's base at 0, arm 1's at 0.6; punnets at the row's ends.
        # Arm 0 sees A (0.00), B (0.30) and C (0.45); arm 1 sees C only.
        P0, P1 = -0.35, 0.95
        A, B, C = 0.0, 0.30, 0.45
        # arm 1 has not said what it sees: arm 0 may not take its share yet
        assert arm0.request(_choose(0, P0, P0, [A, B, C]))["kind"] == "wait"
        got = arm1.request(_choose(1, P1, P1, [C]))
        assert got["kind"] == "target" and got["index"] == 0  # C: the loads come out even
        held1 = _interval(P1, C, P1)
        # arm 0: B is too close to arm 1's interval, C is arm 1's: A (clearance kept)
        got = arm0.request(_choose(0, P0, P0, [A, B, C]))
        assert got == {"kind": "target", "index": 0, "handed_over": False, "move": False}
        assert core.gap(_interval(P0, A, P0), held1) >= RULES.clearance
        assert core.gap(_interval(P0, B, P0), held1) < RULES.clearance
        arm1.request({"kind": "arrived", "arm": 1, "tool_x": C, "punnet_x": P1})
        # A picked; B is still blocked by the clearance, C is arm 1's: arm 0 waits
        got = arm0.request(_choose(0, P0, P0, [B, C], finished=True))
        assert got["kind"] == "wait" and got["move"] is False
        # arm 1 aborts on C: it is never given C again; it moves out of the way, leaves
        assert arm1.request(_choose(1, C, P1, [C], finished=False))["kind"] == "done"
        assert arm1.request({"kind": "leave", "arm": 1, "finished": None, "tool_x": P1,
                             "away": False}) == {"kind": "ok"}
        # C goes to arm 0 first (the hand-over), far enough from arm 1's idle place
        got = arm0.request(_choose(0, P0, P0, [B, C]))
        assert got == {"kind": "target", "index": 1, "handed_over": True, "move": False}
        assert core.gap(_interval(P0, C, P0), core.swept([P1], RULES.margin)) \
            >= RULES.clearance
        got = arm0.request(_choose(0, P0, P0, [B], finished=True))
        assert got["kind"] == "target" and got["index"] == 0
        assert arm0.request(_choose(0, P0, P0, [], finished=True))["kind"] == "done"
        assert arm0.request({"kind": "what"})["kind"] == "error"
    finally:
        for s in sessions:
            s.close()
    coord.proc.send_signal(signal.SIGTERM)
    assert coord.wait(30) == 0, coord.other[-10:]
    stopped = coord.event("coordinator_stopped")
    assert stopped["signal"] == "SIGTERM"
    assert stopped["targets"] == 4 and stopped["hand_overs"] == 1
    names = coord.names()
    assert names.count("coordinator_assigned") == 4 and "coordinator_arm_left" in names
    assert "coordinator_bad_message" in names
    assert not coord.other, coord.other  # every line a JSON log line


# --------------------------------------------------------------------------------------
# harvester daemon as one arm
# --------------------------------------------------------------------------------------


ARM_TOML = """[harvest]
max_attempts = 1
[logging]
level = "debug"
format = "json"
[coordinator]
enabled = true
arm = {arm}
base_x = {base_x}
endpoint = "{endpoint}"
prefix = "test/row"
wait_s = 0.2
"""


def test_a_daemon_with_a_coordinator_waits_for_it_then_asks_it_for_its_targets(
        tmp_path, processes):
    zenoh = pytest.importorskip("zenoh")
    from harvester.app.coordinator.transport import ZenohCoordinator, zenoh_config

    endpoint = f"tcp/127.0.0.1:{_port()}"
    cfg = tmp_path / "arm1.toml"
    cfg.write_text(ARM_TOML.format(arm=1, base_x=0.6, endpoint=endpoint))
    d = processes("--config", str(cfg), "daemon", "--db", str(tmp_path / "h.db"),
                  "--no-control", "--sections", "1")
    unreachable = d.event("coordinator_unreachable", timeout=90)
    assert unreachable["endpoint"] == endpoint
    time.sleep(1.5)  # it keeps waiting, harvesting nothing, and says so once
    assert "section_started" not in d.names() and "homing" not in d.names()
    assert d.names().count("coordinator_unreachable") == 1
    assert d.proc.poll() is None

    coordinator = Coordinator(RULES, expect=(1,), trace=True)
    server = zenoh.open(zenoh_config(listen=endpoint))
    try:
        serving = ZenohCoordinator(server, coordinator, prefix="test/row")
        assert d.event("coordinator_connected", timeout=60)["after_error"] is True
        assert d.wait(240) == 0, d.other[-10:]
        serving.close()
    finally:
        server.close()
    names = d.names()
    assert names.index("coordinator_connected") < names.index("section_started")
    assert d.event("daemon_stopped")["exit_code"] == 0
    messages = [m for m, _ in coordinator.trace if m["kind"] != "ping"]
    chooses = [m for m in messages if m["kind"] == "choose"]
    assert chooses and all(m["arm"] == 1 and m["section"] == 0 for m in chooses)
    assert all(m["punnet_x"] == pytest.approx(Config().harvest.punnet[0] + 0.6)
               for m in chooses)
    # the daemon picked what the coordinator said, and left the section at its end
    targets = [r for _, r in coordinator.trace if r.get("kind") == "target"]
    chosen = [e for e in d.events if e.get("event") == "coordinator_target"]
    assert [e["index"] for e in chosen] == [r["index"] for r in targets]
    assert len(targets) == names.count("target_chosen") >= 1
    assert messages[-1]["kind"] == "leave" and messages[-1]["away"] is True
    assert messages[-1]["section"] == 0


def test_sigterm_while_waiting_for_the_coordinator_exits_0(tmp_path, processes):
    endpoint = f"tcp/127.0.0.1:{_port()}"
    cfg = tmp_path / "arm0.toml"
    cfg.write_text(ARM_TOML.format(arm=0, base_x=0.0, endpoint=endpoint))
    d = processes("--config", str(cfg), "daemon", "--db", str(tmp_path / "h.db"),
                  "--no-control", "--sections", "1")
    d.event("coordinator_unreachable", timeout=90)
    d.proc.send_signal(signal.SIGTERM)
    assert d.wait(30) == 0, d.other[-10:]
    assert "section_started" not in d.names()
    assert d.event("daemon_stopped")["exit_code"] == 0


@pytest.mark.slow
def test_two_arm_daemons_and_a_coordinator_process_harvest_sections_in_step(
        tmp_path, processes):
    pytest.importorskip("zenoh")
    endpoint = f"tcp/127.0.0.1:{_port()}"
    robot = tmp_path / "robot.toml"  # the coordinator's own file: the arms' prefix
    robot.write_text('[coordinator]\nprefix = "test/row"\n')
    coord = processes("--log-level", "debug", "--config", str(robot), "coordinator",
                      "--arms", "2", "--endpoint", endpoint)
    assert coord.event("coordinator_started")["key"] == "test/row/coordinator"
    arms = []
    for k, base_x in enumerate((0.0, 0.6)):
        cfg = tmp_path / f"arm{k}.toml"
        toml = ARM_TOML.format(arm=k, base_x=base_x, endpoint=endpoint)
        if k == 0:  # arm 0's punnet and park place on its left (as evaluate --arms 2)
            toml = toml.replace("max_attempts = 1\n", "max_attempts = 1\n"
                                "punnet = [-0.35, 0.05, 0.10]\n")
            toml += "[arm]\nhome = [2.0, 1.2, 0.05]\n"
        cfg.write_text(toml)
        arms.append(processes("--config", str(cfg), "daemon", "--db", str(tmp_path / f"{k}.db"),
                              "--no-control", "--sections", "2", "--seed", str(1 + k)))
    for d in arms:
        assert d.wait(240) == 0, d.other[-10:]
        assert d.names().count("section_finished") == 2
        assert d.event("daemon_stopped")["exit_code"] == 0
    coord.proc.send_signal(signal.SIGTERM)
    assert coord.wait(30) == 0
    assert coord.event("coordinator_stopped")["sections"] == 1
    log = [e for e in coord.events if e.get("event") in ("coordinator_assigned",
                                                         "coordinator_arm_left")]
    left0 = [i for i, e in enumerate(log) if e["event"] == "coordinator_arm_left"
             and e["section"] == 0 and e["away"]]
    assert sorted(log[i]["arm"] for i in left0) == [0, 1]
    # nothing of section 1 was given before both arms had left section 0
    assert all(i > max(left0) for i, e in enumerate(log) if e["section"] == 1)
    assert any(e["event"] == "coordinator_assigned" for e in log)



def test_a_coordinator_that_stops_answering_ends_the_sections_choosing():
    import types

    import numpy as np
    import structlog

    from harvester.app.coordinator.command import ArmLink

    class Gone:
        asked = 0

        def request(self, message):
            Gone.asked += 1
            raise TimeoutError("no coordinator answered on test/row/coordinator within 5 s")

    cc = Config().coordinator
    link = ArmLink(cc)
    link.transport = Gone()
    stop = threading.Event()
    beats = []
    hooks = link.hooks(cc, 0, stop, alive=lambda: beats.append(1))
    ctx = types.SimpleNamespace(
        chooser=None, results=[], config=Config(), log=structlog.get_logger(),
        devices=types.SimpleNamespace(clock=lambda: 0.0),
        tool_point=lambda: np.array([0.0, 0.3, 0.2]))
    hooks["on_start"](ctx)
    target = types.SimpleNamespace(centre=np.array([0.0, 0.4, 0.3]),
                                   box=types.SimpleNamespace(lo=np.array([0, 0, 0.28])))
    assert ctx.chooser(ctx, [target]) is None  # no target without the coordinator
    assert link.lost and Gone.asked == 1 and beats == [1]
    assert ctx.chooser(ctx, [target]) is None and Gone.asked == 1  # not asked again
    hooks["on_enter"]("separate.drag", ctx)
    hooks["on_finish"](ctx, "done")
    assert Gone.asked == 1
    # a stop ends the choosing too, without asking
    link.lost = False
    hooks = link.hooks(cc, 1, stop)
    hooks["on_start"](ctx)
    stop.set()
    assert ctx.chooser(ctx, [target]) is None and Gone.asked == 1
