"""SerialArm / SerialGripper over a real pseudo-terminal against the firmware emulator:
limits, e-stop, gripper telemetry, lost setpoints, a fault campaign, and the simulated
robot behind the firmware. No wall-clock assertions."""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import pytest
from fakes.link import ARM, LIMITS, MOTION, ZERO, lossy_serial_arm, wait_for

from drivers.arm import SerialArm, SetpointRefused
from drivers.gripper import SerialGripper
from drivers.link import LinkConfig, SerialLink
from drivers.protocol import STATE_BERRY, GripperStateMsg, JointStateMsg
from harvester.hardware import (
    Arm,
    CutterState,
    DeviceFault,
    EmergencyStop,
    Gripper,
    HardwareError,
)
from sim_drivers.firmware import FirmwareEmulator, IdealArm, IdealGripper, WireFaults


@dataclass
class Rig:
    emulator: FirmwareEmulator
    ideal: IdealArm
    hand: IdealGripper
    link: SerialLink
    arm: SerialArm
    gripper: SerialGripper


@pytest.fixture
def rig() -> Iterator[Rig]:
    ideal, hand = IdealArm(), IdealGripper(travel_time=0.2, cut_time=0.1)
    with FirmwareEmulator(ideal, hand, limits=LIMITS) as emu, SerialLink(emu.device_path) as lnk:
        arm = SerialArm(lnk, ARM, MOTION)
        arm.enable()
        arm.home()
        yield Rig(emu, ideal, hand, lnk, arm, SerialGripper(lnk))


def test_drivers_implement_the_protocols(rig: Rig) -> None:
    assert isinstance(rig.arm, Arm)
    assert isinstance(rig.gripper, Gripper)
    state = rig.arm.wait_state()
    assert state.enabled and state.homed and state.fault is None and not state.estop
    np.testing.assert_allclose(state.position, ARM.home, atol=1e-6)


@pytest.mark.parametrize(
    ("position", "velocity", "acceleration", "message"),
    [
        ((2.8, 1.2, 0.05), ZERO, ZERO, r"position q1 = 2.8 rad is outside the joint limits"),
        ((0.0, 1.2, -0.01), ZERO, ZERO, r"position q3 = -0.01 m is outside"),
        ((0.0, 1.2, 0.05), (0.0, 2.6, 0.0), ZERO, r"velocity q2 = 2.6 rad/s exceeds the lim"),
        ((0.0, 1.2, 0.05), ZERO, (0.0, 0.0, -2.5), r"acceleration q3 = -2.5 m/s\^2 exceeds"),
        ((0.0, math.nan, 0.05), ZERO, ZERO, r"position is not finite"),
        ((0.0, 1.2), ZERO, ZERO, r"shape \(3,\)"),
    ],
)
def test_setpoints_outside_the_limits_never_reach_the_firmware(
    rig: Rig,
    position: tuple[float, ...],
    velocity: np.ndarray,
    acceleration: np.ndarray,
    message: str,
) -> None:
    with pytest.raises(SetpointRefused, match=message) as refused:
        rig.arm.send_setpoint(np.array(position), np.asarray(velocity), np.asarray(acceleration))
    assert isinstance(refused.value, HardwareError)  # the executor's stop path handles it
    assert not isinstance(refused.value, ValueError)
    rig.arm.send_setpoint(np.array(ARM.home), ZERO, ZERO)  # a good one still goes through
    assert wait_for(lambda: rig.emulator.setpoints_applied == 1)
    assert rig.emulator.received["SETPOINT"] == 1
    assert rig.emulator.violations == []


def test_float32_rounding_never_leaves_the_limits() -> None:
    hi, vmax = np.array(ARM.joint_max), np.array(MOTION.max_joint_velocity)
    assert np.any(hi.astype(np.float32).astype(float) > hi)  # 2.7 rounds up in float32
    ideal = IdealArm(home=tuple(hi))  # at the limits already: no step to get there
    with FirmwareEmulator(ideal, limits=LIMITS) as emu, SerialLink(emu.device_path) as lnk:
        arm = SerialArm(lnk, ARM, MOTION)
        arm.enable()
        arm.home()
        arm.send_setpoint(hi, vmax, -np.array(MOTION.max_joint_acceleration))
        assert wait_for(lambda: len(ideal.setpoints) == 1)
        assert emu.violations == []
    p, v, a = ideal.setpoints[0]
    assert LIMITS.violation(p, v, a) is None
    assert np.all(p <= hi) and np.all(np.abs(v) <= vmax)
    np.testing.assert_allclose(p, hi, atol=1e-6)


def test_estop_refuses_motion_until_released(rig: Rig) -> None:
    rig.arm.estop()
    assert wait_for(lambda: rig.arm.read_state().estop)
    with pytest.raises(EmergencyStop):
        rig.arm.send_setpoint(np.array(ARM.home), ZERO, ZERO)
    with pytest.raises(EmergencyStop):
        rig.arm.enable()
    assert [r.reason for r in rig.emulator.fault_log] == ["estop_command"]
    rig.emulator.release_estop()
    assert wait_for(lambda: not rig.arm.read_state().estop)
    rig.arm.enable()


def test_device_fault_is_reported_and_refuses_setpoints(rig: Rig) -> None:
    rig.ideal.fault = "overcurrent_q2"
    assert wait_for(lambda: rig.arm.read_state().fault == "overcurrent_q2")
    with pytest.raises(DeviceFault, match="overcurrent_q2"):
        rig.arm.send_setpoint(np.array(ARM.home), ZERO, ZERO)
    rig.arm.enable()
    assert wait_for(lambda: rig.arm.read_state().fault is None)
    assert ("overcurrent_q2", True) in [(r.reason, r.active) for r in rig.emulator.fault_log]


def test_gripper_commands_and_telemetry(rig: Rig) -> None:
    assert rig.gripper.wait_reading().finger_opening == pytest.approx(1.0)
    rig.hand.berry_present = True
    rig.gripper.close()
    assert wait_for(lambda: rig.gripper.read().finger_opening == 0.0)
    reading = rig.gripper.read()
    assert reading.berry_present and reading.ir.shape == (3,)
    np.testing.assert_allclose(reading.berry_offset, [0.001, -0.002], atol=1e-7)
    rig.gripper.cut()
    assert wait_for(lambda: rig.gripper.read().cutter is CutterState.DONE)
    rig.gripper.open()
    assert rig.hand.commands == ["close", "cut", "open"]


def test_the_berry_store_over_the_wire(rig: Rig) -> None:
    """GRIPPER_STORE / GRIPPER_UNLOAD reach the gripper; the store count comes back in the
    GRIPPER_STATE flags."""
    assert rig.gripper.wait_reading().stored == 0
    for n in (1, 2):
        rig.hand.berry_present = True
        rig.gripper.store()
        assert wait_for(lambda n=n: rig.gripper.read().stored == n)
        assert not rig.gripper.read().berry_present
    rig.gripper.store()  # an empty cup: nothing more in the store
    rig.gripper.unload()
    assert wait_for(lambda: rig.gripper.read().stored == 0)
    assert rig.hand.commands == ["store", "store", "store", "unload"]



# ----- non-finite telemetry ------------------------------------------------------------------


@pytest.fixture
def loop() -> Iterator[SerialLink]:
    """A link that hears what it sends: the test plays the device's telemetry."""
    with SerialLink("loop://", LinkConfig(handshake=False)) as lnk:
        yield lnk


def _latest(link: SerialLink, message: JointStateMsg | GripperStateMsg) -> None:
    link.send(message)
    assert wait_for(lambda: (link.latest(type(message)) or (None,))[0] is not None)


@pytest.mark.parametrize(
    ("position", "velocity", "field"),
    [
        ((math.nan, 1.2, 0.05), (0.0, 0.0, 0.0), "position q1"),
        ((0.0, 1.2, math.inf), (0.0, 0.0, 0.0), "position q3"),
        ((0.0, 1.2, 0.05), (0.0, -math.inf, 0.0), "velocity q2"),
    ],
)
def test_non_finite_joint_telemetry_is_a_device_fault(
    loop: SerialLink, position: tuple[float, ...], velocity: tuple[float, ...], field: str
) -> None:
    arm = SerialArm(loop, ARM, MOTION)
    _latest(loop, JointStateMsg(0.0, position, velocity, 0x03, ""))  # type: ignore[arg-type]
    with pytest.raises(DeviceFault, match=f"non-finite joint telemetry: {field}"):
        arm.read_state()
    _latest(loop, JointStateMsg(0.0, (0.0, 1.2, 0.05), (0.0, 0.0, 0.0), 0x03, ""))
    assert wait_for(lambda: arm.read_state().enabled)  # good telemetry reads again


@pytest.mark.parametrize(
    ("changes", "field"),
    [
        ({"ir": (0.1, math.nan, 0.0)}, "ir 2"),
        ({"berry_offset": (math.inf, 0.0)}, "berry_offset x"),
        ({"berry_offset": (0.0, math.nan), "flags": 0}, "berry_offset y"),  # even without berry
        ({"finger_opening": -math.inf}, "finger_opening"),
    ],
)
def test_non_finite_gripper_telemetry_is_a_device_fault(
    loop: SerialLink, changes: dict[str, object], field: str
) -> None:
    import dataclasses

    gripper = SerialGripper(loop)
    good = GripperStateMsg(0.0, (0.1, 0.2, 0.3), (0.001, -0.002), 0.5, STATE_BERRY, 0, "")
    _latest(loop, dataclasses.replace(good, **changes))  # type: ignore[arg-type]
    with pytest.raises(DeviceFault, match=f"gripper: non-finite telemetry: {field}"):
        gripper.read()
    _latest(loop, good)
    assert wait_for(lambda: gripper.read().finger_opening == pytest.approx(0.5))


def test_non_finite_telemetry_from_the_firmware_stops_the_stream(rig: Rig) -> None:
    rig.ideal.q = np.array([0.0, math.nan, 0.05])  # a broken encoder
    assert wait_for(lambda: _raises_device_fault(rig.arm.read_state))


def _raises_device_fault(read: object) -> bool:
    try:
        read()  # type: ignore[operator]
    except DeviceFault as exc:
        return "non-finite joint telemetry: position q2" in str(exc)
    return False


def _trajectory(t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A smooth back-and-forth from home, within the limits [rad, rad, m]: ``home + amp *
    (1 - cos(w t))^2 / 4``, which starts at rest with zero acceleration (as a jerk-limited
    motion does), so the firmware's step check accepts it from the first setpoint on even
    when the first few are lost."""
    amp, w = np.array([0.5, 0.5, 0.03]), 2 * math.pi * 0.5
    home = np.array(ARM.home)
    c, s = math.cos(w * t), math.sin(w * t)
    f = (1 - c) ** 2 / 4
    fd = w * (1 - c) * s / 2
    fdd = w * w * (s * s + (1 - c) * c) / 2
    return home + amp * f, amp * fd, amp * fdd


def test_lost_setpoints_are_filled_without_a_jump() -> None:
    ideal = IdealArm()
    with lossy_serial_arm(ideal, 0.05, seed=11) as (emu, arm):
        n = 200
        for i in range(n):
            arm.send_setpoint(*_trajectory(i / 250))
            time.sleep(0.001)
        last = arm.setpoints_sent
        assert wait_for(lambda: emu.setpoints_applied + emu.setpoints_refused >= last - 5)
        filled = emu.setpoints_filled
    assert filled > 0
    q = np.array([p for p, _, _ in ideal.setpoints])
    steps = np.abs(np.diff(q, axis=0))
    assert np.all(steps <= np.array(MOTION.max_joint_velocity) / 250 * 1.01)


# ----- fault campaign ------------------------------------------------------------------------


@dataclass
class Incident:
    reason: str
    stopped: bool = False


def _recover(arm: SerialArm, link: SerialLink, incident: Incident) -> None:
    """What the controller does on a hardware error: stop, reset, resume."""
    for _ in range(20):
        try:
            if not link.wait_connected(5.0):
                continue
            arm.wait_state(1.0)
            arm.stop()
            incident.stopped = True
            arm.enable()
            arm.home()
            arm.wait_state(1.0)
            return
        except HardwareError:
            time.sleep(0.02)
    raise AssertionError(f"no recovery after {incident.reason}")


def test_fault_campaign_over_setpoint_streaming() -> None:
    """Bit errors 1e-4, 1 % dropped frames, a 200 ms stall and one unplug while streaming at
    250 Hz: nothing outside the limits reaches the firmware, the link recovers, every fault
    ends with the arm stopped and a recorded reason, and the run completes."""
    ideal, hand = IdealArm(), IdealGripper()
    faults = WireFaults(
        bit_error_rate=1e-4,
        drop_rate=0.01,
        stall_at=(0.8,),
        stall_duration=0.2,
        disconnect_at=(1.8,),
        disconnect_duration=0.4,
        seed=2024,
    )
    n, period = 750, 1 / 250
    incidents: list[Incident] = []
    refused = attempted_bad = 0
    with (
        FirmwareEmulator(ideal, hand, limits=LIMITS, faults=faults) as emu,
        SerialLink(emu.device_path) as lnk,
    ):
        arm = SerialArm(lnk, ARM, MOTION)
        arm.enable()
        arm.home()
        start = time.monotonic()
        restart = 0  # the cycle the motion (re)started at home
        for i in range(n):
            p, v, a = _trajectory((i - restart) * period)
            try:
                state = arm.read_state()
                if state.fault:
                    raise DeviceFault(state.fault)
                if i % 50 == 25:  # a planner bug: a setpoint beyond the limits
                    attempted_bad += 1
                    try:
                        arm.send_setpoint(p + np.array([10.0, 0.0, 0.0]), v, a)
                    except SetpointRefused:
                        refused += 1
                arm.send_setpoint(p, v, a)
            except HardwareError as exc:
                incidents.append(Incident(f"{type(exc).__name__}: {exc}"))
                _recover(arm, lnk, incidents[-1])
                restart = i + 1  # homed again: the motion starts over from home
            time.sleep(max(0.0, start + (i + 1) * period - time.monotonic()))
        assert lnk.connected
        arm.stop()
        stats, host_rejected = lnk.stats, lnk.decoder.rejected_total
    # nothing outside the limits reached the firmware
    assert attempted_bad > 0 and refused == attempted_bad
    assert emu.violations == []
    assert all(LIMITS.violation(*sp) is None for sp in ideal.setpoints)
    # the faults happened and the link recovered
    assert emu.stalls == 1 and emu.unplugs == 1
    assert emu.decoder.rejected_total > 0 and host_rejected > 0
    assert stats.disconnects == 1 and stats.reconnects >= 1
    # every fault ended safe, with a reason
    assert len(incidents) >= 2
    assert all(inc.stopped and inc.reason for inc in incidents)
    assert any("LinkClosed" in inc.reason for inc in incidents)  # the unplug
    assert any("LinkTimeout" in inc.reason for inc in incidents)  # the stall
    assert "host_heartbeat_lost" in [r.reason for r in emu.fault_log]
    assert ideal.stop_calls >= len(incidents) + 1


# ----- the simulated robot behind the firmware -----------------------------------------------


def test_simulated_robot_over_the_serial_drivers() -> None:
    from sim_drivers.robot import SimRobot

    robot = SimRobot.from_seed(0)
    emu = FirmwareEmulator(
        robot.arm, robot.gripper, advance=robot.advance, sim_time=lambda: robot.time, limits=LIMITS
    )
    with emu, SerialLink(emu.device_path) as lnk:
        arm, gripper = SerialArm(lnk, ARM, MOTION), SerialGripper(lnk)
        arm.enable()
        arm.home()
        start = arm.wait_state().position
        np.testing.assert_allclose(start, ARM.home, atol=1e-3)
        # raise the vertical axis 10 mm with a smooth (cosine) profile over 0.4 s
        n, rise = 100, 0.010
        for k in range(1, n + 1):
            s = 0.5 - 0.5 * math.cos(math.pi * k / n)
            sd = 0.5 * math.pi / (n / 250) * math.sin(math.pi * k / n)
            arm.send_setpoint(start + np.array([0, 0, rise * s]), np.array([0, 0, rise * sd]), ZERO)
            time.sleep(0.004)
        target = start + np.array([0.0, 0.0, rise])
        assert wait_for(lambda: abs(arm.read_state().position[2] - target[2]) < 2e-4, 5.0)
        gripper.close()
        assert wait_for(lambda: gripper.read().finger_opening < 0.5, 5.0)
        assert emu.violations == [] and robot.arm.fault is None


def test_realsense_without_pyrealsense2_gives_a_clear_error() -> None:
    import importlib.util

    from drivers.realsense import RealSenseCamera

    if importlib.util.find_spec("pyrealsense2") is not None:
        pytest.skip("pyrealsense2 is installed")
    with pytest.raises(HardwareError, match="pip install pyrealsense2"):
        RealSenseCamera()
