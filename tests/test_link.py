"""SerialLink over ``loop://`` and over a real pseudo-terminal against the firmware emulator
(with the emulator's ideal arm and gripper). No wall-clock assertions: only bounded waits."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
from fakes.link import wait_for

from drivers.arm import SerialArm
from drivers.link import (
    CommandRefused,
    LinkClosed,
    LinkConfig,
    LinkTimeout,
    SerialLink,
)
from drivers.protocol import (
    FLAG_RETRANSMIT,
    Enable,
    Frame,
    Hello,
    JointStateMsg,
    NakCode,
)
from harvester.hardware import DeviceFault
from sim_drivers.firmware import FirmwareEmulator, IdealArm, IdealGripper, WireFaults


@pytest.fixture
def emulator() -> Iterator[FirmwareEmulator]:
    emu = FirmwareEmulator(IdealArm(), IdealGripper())
    with emu:
        yield emu


@pytest.fixture
def link(emulator: FirmwareEmulator) -> Iterator[SerialLink]:
    with SerialLink(emulator.device_path, name="test") as lnk:
        yield lnk


# ----- loop:// ------------------------------------------------------------------------------


def test_loopback_streams_and_caches_telemetry() -> None:
    seen: list[Frame] = []
    with SerialLink("loop://", LinkConfig(handshake=False)) as lnk:
        lnk.subscribe(JointStateMsg, lambda f, t: seen.append(f))
        msg = JointStateMsg(1.5, (0.1, 0.2, 0.3), (0.0, 0.0, 0.0), 3, "")
        seq0 = lnk.send(msg)
        seq1 = lnk.send(msg)
        assert wait_for(lambda: len(seen) == 2)
        latest = lnk.latest(JointStateMsg)
        assert latest is not None and latest[0] == JointStateMsg(
            1.5, tuple(np.float32([0.1, 0.2, 0.3]).tolist()), (0.0, 0.0, 0.0), 3, ""
        )
        assert [f.seq for f in seen] == [seq0, seq1] and seq1 == (seq0 + 1) & 0xFFFF


def test_request_without_reply_retransmits_a_bounded_number_of_times() -> None:
    sent: list[Frame] = []
    cfg = LinkConfig(handshake=False, retry_interval=0.01, max_retries=3)
    with SerialLink("loop://", cfg) as lnk:
        lnk.subscribe(Enable, lambda f, t: sent.append(f))  # loop:// echoes what we send
        with pytest.raises(LinkTimeout, match=r"no reply to ENABLE .* after 4 sends"):
            lnk.request(Enable(), timeout=0.3)
        assert wait_for(lambda: len(sent) == 4)
        assert len({f.seq for f in sent}) == 1
        assert [bool(f.flags & FLAG_RETRANSMIT) for f in sent] == [False, True, True, True]
        assert lnk.stats.retransmissions == 3 and lnk.stats.timeouts == 1
        with pytest.raises(ValueError, match="command"):
            lnk.send(Enable())


def test_open_errors_are_typed() -> None:
    with pytest.raises(ValueError, match="empty"):
        SerialLink("")
    with pytest.raises(LinkClosed, match="cannot open serial port '/nonexistent/tty'"):
        SerialLink("/nonexistent/tty").open()
    with pytest.raises(ValueError, match="heartbeat_timeout"):
        LinkConfig(heartbeat_interval=0.5, heartbeat_timeout=0.2)


# ----- pty + firmware emulator ---------------------------------------------------------------


def test_handshake_reports_the_firmware(link: SerialLink) -> None:
    assert link.device_version == 1
    assert link.firmware.startswith("harvester-emulator")
    assert wait_for(lambda: link.latest(JointStateMsg) is not None)


def test_port_is_opened_exclusively(emulator: FirmwareEmulator, link: SerialLink) -> None:
    with pytest.raises(LinkClosed, match="cannot open"):
        SerialLink(emulator.device_path, name="second").open()


def test_device_refusals_are_typed_errors(link: SerialLink) -> None:
    arm = SerialArm(link)
    with pytest.raises(CommandRefused, match="device refused HOME: arm: drives are not enabled"):
        arm.home()
    with pytest.raises(CommandRefused) as info:
        link.request(Hello(version=99))
    assert info.value.code == NakCode.UNSUPPORTED


def test_commands_survive_dropped_frames_and_run_once() -> None:
    ideal = IdealArm()
    faults = WireFaults(drop_rate=0.25, seed=3)
    cfg = LinkConfig(retry_interval=0.02, max_retries=10)
    with FirmwareEmulator(ideal, faults=faults) as emu, SerialLink(emu.device_path, cfg) as lnk:
        for _ in range(20):
            lnk.request(Enable(), timeout=2.0)
        assert lnk.stats.retransmissions > 0
        assert emu.wire_in.frames_dropped > 0 and emu.wire_out.frames_dropped > 0
    assert ideal.enable_calls == 20  # retransmissions were answered, not executed again


def test_host_silence_stops_the_arm_and_latches_a_fault(emulator: FirmwareEmulator) -> None:
    ideal = emulator.arm
    assert isinstance(ideal, IdealArm)
    with SerialLink(emulator.device_path) as lnk:
        arm = SerialArm(lnk)
        arm.enable()
        arm.home()
    # the host went silent (closed its end): the watchdog stops the arm
    assert wait_for(lambda: emulator.latched_fault == "host_heartbeat_lost")
    assert ideal.stop_calls >= 1
    assert [r.reason for r in emulator.fault_log] == ["host_heartbeat_lost"]
    with SerialLink(emulator.device_path) as lnk:
        arm = SerialArm(lnk)
        state = arm.wait_state()
        assert state.fault == "host_heartbeat_lost"
        with pytest.raises(DeviceFault, match="host_heartbeat_lost"):
            arm.send_setpoint(state.position, np.zeros(3), np.zeros(3))
        arm.enable()  # an explicit reset clears it
        assert wait_for(lambda: arm.read_state().fault is None, 1.0)


def test_reconnects_after_an_unplug(emulator: FirmwareEmulator, link: SerialLink) -> None:
    arm = SerialArm(link)
    arm.enable()
    arm.home()
    emulator.unplug(0.4)
    assert wait_for(lambda: link.stats.disconnects == 1)
    with pytest.raises(LinkClosed):
        arm.read_state()
    assert wait_for(lambda: link.stats.reconnects >= 1 and link.wait_connected(0.01), 5.0)
    kinds = [e.kind for e in link.events]
    assert kinds[:3] == ["connected", "disconnected", "reconnected"]
    state = arm.wait_state()
    assert state.fault == "host_heartbeat_lost"  # unplugged longer than the timeout
    arm.enable()
    assert wait_for(lambda: arm.read_state().fault is None, 1.0)
    arm.send_setpoint(state.position, np.zeros(3), np.zeros(3))
    assert wait_for(lambda: emulator.setpoints_applied == 1, 1.0)
