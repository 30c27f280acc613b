"""One contract that every ``Arm`` and every ``Gripper`` implementation passes (DESIGN.md
sec. 7: the controller tells them apart only through behaviour).

The implementations, each a case id:

* ``sim``: the simulated devices of the ``sim`` backend (a :class:`SimRobot`); their time
  is the simulation's, advanced by the backend's ``sleep`` (each setpoint advances it one
  control period by itself);
* ``hil``: the serial drivers against the firmware emulator of that simulated robot, in
  lockstep (the ``hil`` backend);
* ``serial``: the serial drivers (``drivers.arm.SerialArm``, ``drivers.gripper.
  SerialGripper``) over a pseudo-terminal against the firmware emulator in front of the
  ideal devices, in real time;
* ``ideal``: those ideal devices (``IdealArm``, ``IdealGripper``) called directly;
* ``fake-cycle``: the state-machine test doubles of :mod:`fakes.cycle`;
* ``fake-recording``: the recording arm of :mod:`fakes.devices` on its fake clock.

Where an implementation legitimately does less than the contract it says so in a
capability flag of its case (:class:`ArmCase`); the test then checks what that
implementation does instead. Nothing is skipped. Waits are short: the real-time cases wait
tenths of a second.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from contextlib import ExitStack
from dataclasses import dataclass

import numpy as np
import pytest
from fakes.cycle import FakeArm, FakeGripper, FakeWorld
from fakes.devices import FakeClock, RecordingArm
from test_sim_helpers import cosine_move

from drivers.arm import SerialArm
from drivers.gripper import SerialGripper
from drivers.link import SerialLink
from harvester.config import ArmConfig, Config, MotionConfig
from harvester.hardware import Arm, CutterState, Gripper, GripperReading, JointState
from sim_drivers.backend import create as create_sim
from sim_drivers.firmware import FirmwareEmulator, IdealArm, IdealGripper, Limits
from sim_drivers.hil import create_hil

CONFIG = Config()
PERIOD = 1.0 / CONFIG.motion.control_rate_hz
#: a small joint move within the limits (rad, rad, m): 0.4 s at the control rate
MOVE = np.array([0.05, -0.05, 0.02])
MOVE_TIME = 0.4
SCENE = {"seed": 3, "cultivar": "malling_centenary"}  # nothing near the gripper at home


@dataclass
class Rig:
    """One implementation under test with its own time: ``wait(dt)`` lets ``dt`` seconds of
    the device's time pass, ``pace()`` is what passes between two setpoints of a stream
    (nothing where sending a setpoint advances the device's time itself)."""

    arm: Arm | None
    gripper: Gripper | None
    wait: Callable[[float], None]
    pace: Callable[[], None]


def _no_wait(_dt: float = 0.0) -> None:
    """The device's state changes only through its commands (no time of its own)."""


def _one_period() -> None:
    time.sleep(PERIOD)


def _backend(stack: ExitStack, create: Callable[..., object]) -> Rig:
    devices = create(CONFIG, **SCENE)
    stack.callback(devices.close)
    return Rig(devices.arm, devices.gripper, devices.sleep, _no_wait)


def sim_rig(stack: ExitStack) -> Rig:
    return _backend(stack, create_sim)


def hil_rig(stack: ExitStack) -> Rig:
    return _backend(stack, create_hil)


def serial_rig(stack: ExitStack) -> Rig:
    ideal, hand = IdealArm(), IdealGripper(travel_time=0.2, cut_time=0.1)
    limits = Limits.from_config(ArmConfig(), MotionConfig())
    emulator = stack.enter_context(FirmwareEmulator(ideal, hand, limits=limits))
    link = stack.enter_context(SerialLink(emulator.device_path))
    arm, gripper = SerialArm(link, CONFIG.arm, CONFIG.motion), SerialGripper(link)
    arm.wait_state()  # connected: the first telemetry has arrived
    gripper.wait_reading()
    return Rig(arm, gripper, time.sleep, _one_period)


def ideal_rig(_stack: ExitStack) -> Rig:
    return Rig(IdealArm(), IdealGripper(travel_time=0.2, cut_time=0.1), time.sleep, _no_wait)


def cycle_fake_rig(_stack: ExitStack) -> Rig:
    world, arm = FakeWorld([]), FakeArm(CONFIG)
    return Rig(arm, FakeGripper(world, arm), world.sleep, _no_wait)


def recording_rig(_stack: ExitStack) -> Rig:
    clock = FakeClock()
    return Rig(RecordingArm(CONFIG.arm.home, clock), None, clock.advance, _no_wait)


@dataclass(frozen=True)
class ArmCase:
    """An ``Arm`` implementation and what it can be held to.

    ``stop_brakes``: ``stop()`` brings an arm that is moving to rest. False for the
    recording fake, which follows every setpoint exactly, records the stop call and
    otherwise ignores it: it reports the last commanded velocity and holds the last
    commanded position (the motion tests count its stop calls)."""

    name: str
    make: Callable[[ExitStack], Rig]
    stop_brakes: bool = True


@dataclass(frozen=True)
class GripperCase:
    """A ``Gripper`` implementation; every one passes the whole gripper contract."""

    name: str
    make: Callable[[ExitStack], Rig]


ARM_CASES = [
    ArmCase("sim", sim_rig),
    ArmCase("hil", hil_rig),
    ArmCase("serial", serial_rig),
    ArmCase("ideal", ideal_rig),
    ArmCase("fake-cycle", cycle_fake_rig),
    ArmCase("fake-recording", recording_rig, stop_brakes=False),
]
GRIPPER_CASES = [
    GripperCase("sim", sim_rig),
    GripperCase("hil", hil_rig),
    GripperCase("serial", serial_rig),
    GripperCase("ideal", ideal_rig),
    GripperCase("fake-cycle", cycle_fake_rig),
]


def _rig(case: ArmCase | GripperCase) -> Iterator[Rig]:
    with ExitStack() as stack:
        yield case.make(stack)


@pytest.fixture(params=ARM_CASES, ids=lambda c: c.name)
def arm_case(request: pytest.FixtureRequest) -> ArmCase:
    return request.param


@pytest.fixture
def arm_rig(arm_case: ArmCase) -> Iterator[Rig]:
    yield from _rig(arm_case)


@pytest.fixture(params=GRIPPER_CASES, ids=lambda c: c.name)
def gripper_rig(request: pytest.FixtureRequest) -> Iterator[Rig]:
    yield from _rig(request.param)


def eventually(rig: Rig, predicate: Callable[[], bool], within: float = 1.0,
               step: float = 0.01) -> bool:
    """Whether ``predicate`` holds within ``within`` seconds of the device's time."""
    waited = 0.0
    while not predicate():
        if waited >= within:
            return False
        rig.wait(step)
        waited += step
    return True


def _armed(rig: Rig) -> Arm:
    arm = rig.arm
    assert arm is not None
    arm.enable()
    arm.home()
    assert eventually(rig, lambda: (s := arm.read_state()).enabled and s.homed)
    return arm


def _stream(rig: Rig, arm: Arm, start: np.ndarray, target: np.ndarray,
            count: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Send the first ``count`` (all by default) setpoints of a cosine move from ``start``
    to ``target``; returns the last position and velocity sent."""
    sent = list(cosine_move(start, target, MOVE_TIME, PERIOD))[:count]
    for p, v, a in sent:
        arm.send_setpoint(p, v, a)
        rig.pace()
    return sent[-1][0], sent[-1][1]


# ----- Arm ------------------------------------------------------------------------------


def test_arm_is_an_arm_and_reads_a_joint_state(arm_rig: Rig) -> None:
    arm = arm_rig.arm
    assert isinstance(arm, Arm)
    s = arm.read_state()
    assert isinstance(s, JointState)
    for v in (s.position, s.velocity):
        assert isinstance(v, np.ndarray) and v.shape == (3,) and np.all(np.isfinite(v))
    assert isinstance(s.timestamp, float) and math.isfinite(s.timestamp)
    assert s.fault is None and not s.estop


def test_enable_and_home_leave_it_enabled_and_homed(arm_rig: Rig) -> None:
    arm = _armed(arm_rig)
    s = arm.read_state()
    assert s.fault is None and not s.estop
    np.testing.assert_allclose(s.position, CONFIG.arm.home, atol=1e-3)
    arm.disable()
    assert eventually(arm_rig, lambda: not arm.read_state().enabled)


def test_a_setpoint_stream_moves_it_to_the_setpoint(arm_rig: Rig) -> None:
    arm = _armed(arm_rig)
    start = arm.read_state().position
    target = start + MOVE
    _stream(arm_rig, arm, start, target)
    assert eventually(arm_rig, lambda: np.allclose(arm.read_state().position, target,
                                                   atol=1e-4))
    s = arm.read_state()
    assert s.enabled and s.fault is None


def test_stop_leaves_a_moving_arm_at_rest(arm_case: ArmCase, arm_rig: Rig) -> None:
    arm = _armed(arm_rig)
    start = arm.read_state().position
    last_p, last_v = _stream(arm_rig, arm, start, start + MOVE, count=40)  # mid-move
    assert np.linalg.norm(last_v) > 0.1
    arm.stop()
    if not arm_case.stop_brakes:
        s = arm.read_state()
        np.testing.assert_array_equal(s.position, last_p)
        np.testing.assert_array_equal(s.velocity, last_v)
        return
    assert eventually(arm_rig, lambda: np.all(np.abs(arm.read_state().velocity) < 1e-3))
    before = arm.read_state().position
    arm_rig.wait(0.05)
    after = arm.read_state()
    np.testing.assert_allclose(after.position, before, atol=1e-5)
    assert np.all(np.abs(after.velocity) < 1e-3) and after.fault is None
    # it stopped on the way, short of where the move would have gone
    assert np.all(np.abs(after.position - start) <= np.abs(MOVE) + 1e-4)


# ----- Gripper --------------------------------------------------------------------------


def _opening(rig: Rig) -> float:
    assert rig.gripper is not None
    return rig.gripper.read().finger_opening


def test_gripper_is_a_gripper_and_reads_its_sensors(gripper_rig: Rig) -> None:
    gripper = gripper_rig.gripper
    assert isinstance(gripper, Gripper)
    r = gripper.read()
    assert isinstance(r, GripperReading)
    assert isinstance(r.ir, np.ndarray) and r.ir.ndim == 1 and np.all(np.isfinite(r.ir))
    assert r.berry_offset.shape == (2,) and np.all(np.isfinite(r.berry_offset))
    assert isinstance(r.finger_opening, float) and 0.0 <= r.finger_opening <= 1.0
    assert isinstance(r.cutter, CutterState)
    assert isinstance(r.timestamp, float) and math.isfinite(r.timestamp)
    assert not r.berry_present and r.fault is None


def test_fingers_close_and_open_fully_with_nothing_inside(gripper_rig: Rig) -> None:
    gripper = gripper_rig.gripper
    gripper.close()
    assert eventually(gripper_rig, lambda: _opening(gripper_rig) < 0.02)
    gripper.open()
    assert eventually(gripper_rig, lambda: _opening(gripper_rig) > 0.98)


def test_a_partial_close_holds_there(gripper_rig: Rig) -> None:
    gripper_rig.gripper.close(0.3)
    assert eventually(gripper_rig, lambda: abs(_opening(gripper_rig) - 0.3) < 0.02)
    gripper_rig.wait(0.2)
    assert abs(_opening(gripper_rig) - 0.3) < 0.02


def test_a_cut_with_nothing_in_the_slot_completes(gripper_rig: Rig) -> None:
    gripper_rig.gripper.cut()
    assert eventually(gripper_rig, lambda: gripper_rig.gripper.read().cutter
                      is CutterState.DONE)
