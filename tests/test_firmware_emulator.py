"""The firmware emulator as a reference for the wire protocol (``docs/protocol.md``): the
reply cache answers only true retransmissions, and setpoint steps beyond what the limits
allow in a control period are refused and fault the arm; a stall on the wire delivers what
it held in order, ahead of anything newer. A raw host writes frames on the
pseudo-terminal where the test needs to choose sequence numbers itself."""

from __future__ import annotations

import os
import time
import tty
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import pytest
import ruckig
from fakes.link import ARM, LIMITS, MOTION, ZERO, lossy_serial_arm, wait_for

from drivers.arm import SerialArm
from drivers.link import SerialLink
from drivers.protocol import (
    FLAG_RETRANSMIT,
    REPLY_TYPES,
    Ack,
    Enable,
    EStop,
    Frame,
    FrameDecoder,
    GripperClose,
    Home,
    JointStateMsg,
    Message,
    MsgType,
    Nak,
    NakCode,
    Setpoint,
    Stop,
    encode_frame,
)
from harvester.hardware import DeviceFault
from sim_drivers.firmware import (
    STEP_TOLERANCE,
    FaultyPty,
    FirmwareEmulator,
    IdealArm,
    IdealGripper,
    WireFaults,
)

HOME = np.array(ARM.home)
PERIOD = 1.0 / MOTION.control_rate_hz


# ----- a raw host: frames with the sequence numbers the test chooses --------------------------


class RawHost:
    """Writes frames on the emulator's pseudo-terminal and reads its replies."""

    def __init__(self, path: str) -> None:
        self.fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        tty.setraw(self.fd)
        self.decoder = FrameDecoder()
        self.joint: JointStateMsg | None = None  # the latest JOINT_STATE

    def close(self) -> None:
        os.close(self.fd)

    def request(self, message: Message, seq: int, flags: int = 0) -> Frame:
        """Send ``message`` as ``seq`` and return the reply frame for that ``seq``."""
        os.write(self.fd, encode_frame(message, seq, flags))
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline:
            try:
                data = os.read(self.fd, 4096)
            except BlockingIOError:
                time.sleep(0.002)
                continue
            for frame in self.decoder.feed(data):
                msg = frame.message
                if isinstance(msg, JointStateMsg):
                    self.joint = msg
                if isinstance(msg, REPLY_TYPES) and msg.ack_seq == seq:
                    return frame
        raise AssertionError(f"no reply to {message.TYPE.name} seq {seq}")


@dataclass
class RawRig:
    emulator: FirmwareEmulator
    ideal: IdealArm
    hand: IdealGripper
    host: RawHost


@pytest.fixture
def raw() -> Iterator[RawRig]:
    ideal, hand = IdealArm(), IdealGripper()
    with FirmwareEmulator(ideal, hand, limits=LIMITS) as emu:
        host = RawHost(emu.device_path)
        try:
            yield RawRig(emu, ideal, hand, host)
        finally:
            host.close()


# ----- the reply cache -------------------------------------------------------------------------


def test_an_estop_reusing_a_sequence_number_is_executed_not_answered_from_the_cache(
    raw: RawRig,
) -> None:
    assert raw.host.request(Enable(), 5).message == Ack(5, int(MsgType.ENABLE))
    reply = raw.host.request(EStop(), 5).message
    assert reply == Ack(5, int(MsgType.ESTOP))  # not ENABLE's cached ACK
    assert raw.host.joint is not None and raw.host.joint.estop
    assert "estop_command" in [r.reason for r in raw.emulator.fault_log]
    refused = raw.host.request(Enable(), 6).message
    assert isinstance(refused, Nak) and refused.code == NakCode.ESTOP


def test_a_true_retransmission_is_answered_from_the_cache_and_not_executed_again(
    raw: RawRig,
) -> None:
    first = raw.host.request(Enable(), 9)
    again = raw.host.request(Enable(), 9, FLAG_RETRANSMIT)
    assert again == first  # the same reply frame, its own sequence number included
    assert raw.ideal.enable_calls == 1
    assert raw.host.request(Enable(), 10).seq != first.seq  # a new command: a new reply
    assert raw.ideal.enable_calls == 2


def test_same_sequence_and_type_with_another_payload_is_executed(raw: RawRig) -> None:
    assert raw.host.request(GripperClose(0.5), 3).message == Ack(3, int(MsgType.GRIPPER_CLOSE))
    assert raw.host.request(GripperClose(0.0), 3).message == Ack(3, int(MsgType.GRIPPER_CLOSE))
    assert raw.hand.commands == ["close", "close"]
    assert wait_for(lambda: raw.hand.read().finger_opening == 0.0)


# ----- setpoint steps ------------------------------------------------------------------------


@pytest.fixture
def arm_rig() -> Iterator[tuple[FirmwareEmulator, IdealArm, SerialArm]]:
    ideal = IdealArm()
    with FirmwareEmulator(ideal, limits=LIMITS) as emu, SerialLink(emu.device_path) as lnk:
        arm = SerialArm(lnk, ARM, MOTION)
        arm.enable()
        arm.home()
        yield emu, ideal, arm


def test_limits_reach_in_one_period() -> None:
    assert LIMITS.period == pytest.approx(PERIOD)
    np.testing.assert_allclose(LIMITS.reach(), LIMITS.vmax * PERIOD)
    np.testing.assert_allclose(LIMITS.reach(3), 3 * LIMITS.vmax * PERIOD)
    from_rest = LIMITS.reach(1, ZERO)
    np.testing.assert_allclose(from_rest, 0.5 * LIMITS.amax * PERIOD**2)
    fast = LIMITS.reach(1, LIMITS.vmax)  # never more than the velocity limit allows
    np.testing.assert_allclose(fast, LIMITS.vmax * PERIOD)
    reach = LIMITS.reach()
    assert LIMITS.step_violation(HOME, HOME + reach + 0.5 * STEP_TOLERANCE, reach) is None
    bad = HOME + np.array([0.0, 0.0, reach[2] + 2 * STEP_TOLERANCE])
    assert (LIMITS.step_violation(HOME, bad, reach) or "").startswith("step_q3=")


def test_a_setpoint_step_beyond_the_limits_is_refused_and_faults_the_arm(
    arm_rig: tuple[FirmwareEmulator, IdealArm, SerialArm],
) -> None:
    emu, ideal, arm = arm_rig
    arm.send_setpoint(HOME, ZERO, ZERO)
    jump = HOME + np.array([2.6, 0.0, 0.0])  # inside the joint limits, 2.6 rad in 4 ms
    arm.send_setpoint(jump, ZERO, ZERO)
    assert wait_for(lambda: arm.read_state().fault == "setpoint_step_too_large")
    assert len(ideal.setpoints) == 1 and emu.setpoints_applied == 1
    assert [r for _, r, _ in emu.violations] == ["step_q1=2.6>0.008"]
    assert ("setpoint_step_too_large", True) in [(r.reason, r.active) for r in emu.fault_log]
    with pytest.raises(DeviceFault, match="setpoint_step_too_large"):
        arm.send_setpoint(HOME, ZERO, ZERO)
    arm.enable()  # clears the latch; the next setpoint is compared with the measured position
    assert wait_for(lambda: arm.read_state().fault is None)
    arm.send_setpoint(HOME, ZERO, ZERO)
    assert wait_for(lambda: len(ideal.setpoints) == 2)


@pytest.mark.parametrize(
    ("offset", "accepted"),
    [
        (0.0, True),
        (0.9 * 0.5 * 8.0 * PERIOD**2, True),  # within amax T^2 / 2 of rest (q1)
        (0.001, False),  # within vmax T, but not reachable from rest in one period
        (0.05, False),
    ],
)
def test_the_first_setpoint_after_home_is_compared_with_the_measured_position(
    arm_rig: tuple[FirmwareEmulator, IdealArm, SerialArm], offset: float, accepted: bool
) -> None:
    emu, ideal, arm = arm_rig
    arm.send_setpoint(HOME + np.array([offset, 0.0, 0.0]), ZERO, ZERO)
    if accepted:
        assert wait_for(lambda: len(ideal.setpoints) == 1)
        assert emu.latched_fault is None
    else:
        assert wait_for(lambda: arm.read_state().fault == "setpoint_step_too_large")
        assert ideal.setpoints == []


def test_stop_restarts_the_step_reference_at_the_measured_position(
    arm_rig: tuple[FirmwareEmulator, IdealArm, SerialArm],
) -> None:
    emu, ideal, arm = arm_rig
    arm.send_setpoint(HOME, ZERO, ZERO)
    assert wait_for(lambda: len(ideal.setpoints) == 1)
    ideal.q = HOME + np.array([0.02, 0.0, 0.0])  # the drive coasted on while stopping
    arm.stop()
    arm.send_setpoint(ideal.q, ZERO, ZERO)  # 0.02 rad from the last setpoint: fine now
    assert wait_for(lambda: len(ideal.setpoints) == 2)
    assert emu.latched_fault is None and emu.violations == []


def _jerk_limited(start: np.ndarray, target: np.ndarray) -> list[tuple[np.ndarray, ...]]:
    """A point-to-point motion at the full joint limits, one state per control period."""
    otg = ruckig.Ruckig(3, PERIOD)
    inp, out = ruckig.InputParameter(3), ruckig.OutputParameter(3)
    inp.current_position, inp.target_position = start.tolist(), target.tolist()
    inp.max_velocity = list(MOTION.max_joint_velocity)
    inp.max_acceleration = list(MOTION.max_joint_acceleration)
    inp.max_jerk = list(MOTION.max_joint_jerk)
    states = []
    while True:
        result = otg.update(inp, out)
        assert result in (ruckig.Result.Working, ruckig.Result.Finished)
        states.append((np.array(out.new_position), np.array(out.new_velocity),
                       np.array(out.new_acceleration)))
        out.pass_to_input(inp)
        if result == ruckig.Result.Finished:
            return states


@pytest.mark.parametrize("drop_rate", [0.0, 0.05])
def test_a_jerk_limited_stream_at_the_full_limits_never_trips_the_step_check(
    drop_rate: float,
) -> None:
    far = np.array([2.5, -1.0, 0.40])
    with lossy_serial_arm(IdealArm(), drop_rate, seed=5) as (emu, arm):
        there = _jerk_limited(HOME, far)
        back = _jerk_limited(far, HOME)
        vmax_steps = sum(np.any(np.abs(v) >= 0.999 * LIMITS.vmax) for _, v, _ in there)
        assert vmax_steps > 10  # the stream does cruise at the velocity limit
        for sp in there + back:
            arm.send_setpoint(*sp)
            time.sleep(0.0005)
        sent = arm.setpoints_sent
        assert wait_for(lambda: emu.setpoints_applied + emu.setpoints_refused >= sent - 5, 10.0)
        violations, latched = emu.violations, emu.latched_fault
    assert violations == [] and latched is None
    if drop_rate:
        assert emu.setpoints_filled > 0


# ----- a stall keeps the wire's order ---------------------------------------------------------


def _pump(wire: FaultyPty) -> None:
    """What the emulator loop does between two ticks: read and hand on what the host wrote
    (no ``tick``, so nothing a stall held is released by it)."""
    for _ in range(3):
        wire.poll(0.01)


def _read_host(fd: int) -> bytes:
    data = bytearray()
    for _ in range(20):
        try:
            data += os.read(fd, 4096)
        except BlockingIOError:
            if data:
                break
            time.sleep(0.005)
    return bytes(data)


def test_a_stall_delivers_what_it_held_ahead_of_anything_newer() -> None:
    """Bytes that arrive after a stall ended but before the loop's next ``tick`` must not
    overtake the bytes the stall held, in either direction: a wire never reorders."""
    got = bytearray()
    wire = FaultyPty(WireFaults(), got.extend, lambda: None)
    wire.open()
    host = RawHost(wire.device_path)
    try:
        wire.inject("stall", 0.05, time.monotonic())
        os.write(host.fd, b"old-in")
        wire.send(b"old-out")
        _pump(wire)
        assert bytes(got) == b""  # held
        time.sleep(0.06)  # the stall is over; no tick has released what it held
        os.write(host.fd, b"new-in")
        wire.send(b"new-out")
        _pump(wire)
        assert bytes(got) == b"old-innew-in"
        assert _read_host(host.fd) == b"old-outnew-out"
    finally:
        host.close()
        wire.close()


def test_setpoints_held_by_a_stall_are_applied_before_a_stop_sent_after_it() -> None:
    """The campaign's flake (``test_fault_campaign_over_setpoint_streaming``): setpoints
    the host streamed into a stall, then (stall over, before the emulator's next tick) the
    host's STOP. The STOP must reach the firmware after them; had it overtaken them, it
    would restart the stream and the first held setpoint, a control period ahead of where
    the arm stopped, would be refused as a step from rest (``step_q1=0.002>6.4e-05``)."""
    ideal = IdealArm()
    emu = FirmwareEmulator(ideal, limits=LIMITS)  # not started: the test runs its loop
    emu.wire.open()
    host = RawHost(emu.device_path)
    try:
        os.write(host.fd, encode_frame(Enable(), 0) + encode_frame(Home(), 1))
        _pump(emu.wire)
        assert ideal.enabled and ideal.homed

        def setpoint(k: int) -> bytes:
            p = HOME + np.array([0.002 * k, 0.0, 0.0])
            v = np.array([0.5 if k else 0.0, 0.0, 0.0])
            return encode_frame(Setpoint.of(p, v, ZERO), k)

        os.write(host.fd, setpoint(0) + setpoint(1))
        _pump(emu.wire)
        assert emu.setpoints_applied == 2
        emu.wire.inject("stall", 0.05, time.monotonic())
        os.write(host.fd, setpoint(2) + setpoint(3))  # streamed into the stall
        _pump(emu.wire)
        assert emu.setpoints_applied == 2  # held
        time.sleep(0.06)  # the stall is over; no tick has released what it held
        os.write(host.fd, encode_frame(Stop(), 2))
        _pump(emu.wire)
        emu.wire.tick(time.monotonic(), emu.now())  # releases whatever is still held
        assert emu.violations == [] and emu.latched_fault is None
        assert emu.setpoints_applied == 4 and ideal.stop_calls == 1
        np.testing.assert_allclose(ideal.q, HOME + np.array([0.006, 0.0, 0.0]), atol=1e-6)
    finally:
        host.close()
        emu.stop()
