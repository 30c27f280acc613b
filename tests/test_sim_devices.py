"""Simulated arm and gripper through their Protocols, ground truth and fault injection.

``robot`` (``tests/conftest.py``): a fresh, homed robot on the standard scene."""

from __future__ import annotations

import numpy as np
import pytest
from test_sim_helpers import go_below, move_joints, move_line

from harvester.hardware import (
    Arm,
    CutterState,
    DeviceFault,
    EmergencyStop,
    Gripper,
    HardwareError,
)
from sim_drivers.params import BenchLayout
from sim_drivers.physics import World
from sim_drivers.robot import SimRobot
from sim_drivers.scene import Berry, Scene, Truss, berry_mass


def _lone_ripe(world: World) -> int:
    pos = world.berry_positions()
    return max(
        world.scene.ripe_berries,
        key=lambda b: min(np.linalg.norm(pos[b.id] - p) for i, p in pos.items() if i != b.id),
    ).id


def _swallow(robot: SimRobot, centre: np.ndarray) -> None:
    """Rise from below with open fingers until the berry sits in the cup."""
    top = centre + np.array([0.0, 0.0, 0.038])
    below = go_below(robot, top, 0.12)
    move_line(robot, below, top, 0.08)
    robot.advance(0.3)


def test_protocols_and_ready(robot: SimRobot) -> None:
    assert isinstance(robot.arm, Arm) and isinstance(robot.gripper, Gripper)
    s = robot.arm.read_state()
    assert s.enabled and s.homed and s.fault is None
    assert np.allclose(s.position, robot.config.arm.home, atol=1e-4)


def test_arm_follows_setpoints_with_lag(robot: SimRobot) -> None:
    target = np.array([0.3, 1.0, 0.10])
    move_joints(robot, target, 0.6)
    lagging = robot.arm.read_state().position
    assert not np.allclose(lagging, target, atol=1e-4)  # servo lag at the end of the move
    robot.advance(0.2)
    assert np.allclose(robot.arm.read_state().position, target, atol=1e-4)
    assert np.allclose(robot.world.tool_pos, robot.arm.fk(robot.arm.q))


def test_exceeding_a_limit_faults_the_arm(robot: SimRobot) -> None:
    q = robot.arm.q_cmd.copy()
    with pytest.raises(DeviceFault):
        robot.arm.send_setpoint(q + [0, 0, 0.5], np.zeros(3), np.zeros(3))  # past q3 max
    assert robot.arm.read_state().fault == "joint_limit_q3"
    with pytest.raises(DeviceFault):
        robot.arm.send_setpoint(q, np.zeros(3), np.zeros(3))
    robot.arm.enable()
    robot.arm.send_setpoint(q, np.zeros(3), np.zeros(3))
    with pytest.raises(DeviceFault):
        robot.arm.send_setpoint(q, np.array([10.0, 0, 0]), np.zeros(3))
    assert robot.arm.read_state().fault == "velocity_limit_q1"


def test_injected_arm_fault_and_estop(robot: SimRobot) -> None:
    robot.faults.arm_fault = "overcurrent_q2"
    assert robot.arm.read_state().fault == "overcurrent_q2"
    with pytest.raises(DeviceFault):
        robot.arm.send_setpoint(robot.arm.q, np.zeros(3), np.zeros(3))
    robot.arm.enable()
    robot.arm.press_estop()
    assert robot.arm.read_state().estop
    with pytest.raises(EmergencyStop):
        robot.arm.send_setpoint(robot.arm.q, np.zeros(3), np.zeros(3))


def test_stop_decelerates_smoothly(robot: SimRobot) -> None:
    q = robot.arm.q_cmd.copy()
    v = np.array([0.0, 0.0, 0.2])
    for _ in range(50):
        q = q + v * robot.arm.period
        robot.arm.send_setpoint(q, v, np.zeros(3))
    t0 = robot.time
    robot.arm.stop()
    assert robot.time - t0 > 0.05  # not an instantaneous halt
    assert np.allclose(robot.arm.read_state().velocity, 0.0, atol=1e-3)


def test_polling_reads_let_time_pass(robot: SimRobot) -> None:
    robot.gripper.close()
    t0 = robot.time
    while robot.gripper.read().finger_opening > 0.0:
        assert robot.time - t0 < 2.0
    assert robot.time - t0 == pytest.approx(robot.config.gripper.close_time_s, abs=0.02)


def test_one_read_of_each_device_per_control_cycle_costs_nothing(robot: SimRobot) -> None:
    """A monitored motion (setpoint, arm state, gripper reading per cycle) runs at the
    control rate; only reading a device again without time passing (polling) costs time."""
    q = robot.arm.q_cmd.copy()
    t0 = robot.time
    for _ in range(10):
        robot.arm.send_setpoint(q, np.zeros(3), np.zeros(3))
        robot.arm.read_state()
        robot.gripper.read()
    assert robot.time - t0 == pytest.approx(10 * robot.arm.period)
    robot.gripper.read()  # the gripper again, nothing in between: one period of polling
    assert robot.time - t0 == pytest.approx(11 * robot.arm.period)


def test_swallow_close_cut_keeps_the_berry_in_the_cup(robot: SimRobot) -> None:
    bid = _lone_ripe(robot.world)
    c = robot.world.berry_position(bid)
    assert not robot.gripper.read().berry_present
    _swallow(robot, c)
    reading = robot.gripper.read()
    assert reading.berry_present
    assert np.linalg.norm(reading.berry_offset) < 0.005
    assert robot.truth.inside_gripper() == [bid]
    robot.gripper.close()
    robot.advance(0.6)
    assert robot.gripper.read().finger_opening <= robot.config.gripper.closed_tolerance
    robot.gripper.cut()
    robot.advance(0.4)
    assert robot.gripper.read().cutter is CutterState.DONE
    assert robot.truth.cut() == [bid]
    robot.advance(0.5)
    assert bid in robot.truth.inside_gripper()
    assert robot.truth.damaged(target=bid) == []


def test_the_closed_cup_carries_the_cut_berry_and_delivers_it_when_opened(robot: SimRobot) -> None:
    bid = _lone_ripe(robot.world)
    c = robot.world.berry_position(bid)
    _swallow(robot, c)
    robot.gripper.close()
    robot.advance(0.6)
    robot.gripper.cut()
    robot.advance(0.4)
    assert bid in robot.world.held
    # A brisk move down and sideways: the berry stays in the cup, the physics stays sane.
    here = robot.arm.tool_position
    move_line(robot, here, here + np.array([0.06, -0.05, -0.08]), 0.15)
    assert bid in robot.truth.inside_gripper()
    assert robot.gripper.read().berry_present
    assert np.all(np.isfinite(robot.world.data.qpos))
    robot.gripper.open()
    robot.advance(0.5)
    # released: delivered, out of the simulation, its free body parked for the next cut
    w = robot.world
    assert bid not in w.held and bid in w.retired and bid not in w.loose_of
    assert bid not in robot.truth.inside_gripper() and not robot.gripper.read().berry_present
    assert bid in robot.truth.cut()
    robot.advance(2.0)  # nothing left to blow up (MuJoCo warns and resets when it does)
    assert np.all(np.isfinite(w.data.qpos)) and np.all(np.abs(w.data.qvel) < 50)


def test_a_stored_berry_leaves_the_cup_and_the_store_empties_over_the_punnet(
    robot: SimRobot,
) -> None:
    bid = _lone_ripe(robot.world)
    _swallow(robot, robot.world.berry_position(bid))
    g = robot.gripper
    g.store()  # nothing cut yet: nothing to store
    robot.advance(0.4)
    assert g.read().stored == 0 and g.read().berry_present
    g.close()
    robot.advance(0.6)
    g.cut()
    robot.advance(0.4)
    assert bid in robot.world.held
    g.store()
    robot.advance(g.geometry.store_time - 0.05)
    assert g.read().stored == 0  # not yet
    robot.advance(0.1)
    reading = g.read()
    assert reading.stored == 1 and not reading.berry_present
    assert bid not in robot.world.held and bid in robot.world.retired
    assert bid not in robot.truth.inside_gripper()
    assert g.stored == [bid] and g.stored_mass == pytest.approx(robot.world.scene.berry(bid).mass)
    g.open()  # the fingers open on an empty cup: the store keeps its berry
    robot.advance(0.5)
    assert g.read().stored == 1
    g.unload()
    robot.advance(g.geometry.unload_time + 0.01)
    assert g.read().stored == 0 and g.unloaded == [bid] and g.stored_mass == 0.0


def test_a_full_store_takes_no_more(robot: SimRobot) -> None:
    bid = _lone_ripe(robot.world)
    g = robot.gripper
    g.stored = list(range(1000, 1000 + g.geometry.store_capacity))  # full
    _swallow(robot, robot.world.berry_position(bid))
    g.close()
    robot.advance(0.6)
    g.cut()
    robot.advance(0.4)
    g.store()
    robot.advance(g.geometry.store_time + 0.05)
    assert bid in robot.world.held and g.read().berry_present  # still in the cup
    assert g.read().stored == g.geometry.store_capacity


def test_with_the_fingers_open_the_cutter_cuts_nothing(robot: SimRobot) -> None:
    """The blade works between the closed fingertips: a cut with the fingers open (or held
    open by an obstacle) closes on nothing."""
    bid = _lone_ripe(robot.world)
    _swallow(robot, robot.world.berry_position(bid))
    robot.gripper.cut()
    robot.advance(0.4)
    assert robot.gripper.read().cutter is CutterState.DONE
    assert robot.truth.cut() == []
    assert not robot.world.is_detached(bid)


def test_a_cut_berry_the_cup_does_not_hold_falls_out_of_the_simulation(robot: SimRobot) -> None:
    bid = _lone_ripe(robot.world)
    _swallow(robot, robot.world.berry_position(bid))
    w = robot.world
    assert w.detach({bid}) == {bid}  # cut free with the cup open: nothing holds it
    robot.advance(0.4)
    assert bid not in w.held and bid in w.loose_of
    here = robot.arm.tool_position
    move_line(robot, here, here + np.array([0.0, -0.10, -0.10]), 0.2)  # the cup leaves it
    robot.advance(1.5)  # it falls to the ground
    assert bid in w.retired and bid not in w.loose_of
    assert np.all(np.abs(w.data.qvel) < 50)


def test_ir_offset_follows_the_berry(robot: SimRobot) -> None:
    bid = _lone_ripe(robot.world)
    c = robot.world.berry_position(bid)
    _swallow(robot, c)
    top = robot.world.tool_pos.copy()
    move_line(robot, top, top + np.array([0.008, 0.0, 0.0]), 0.05)
    robot.advance(0.3)
    r = robot.gripper.read()
    true_off = robot.world.berry_position(bid)[:2] - robot.world.tool_pos[:2]
    assert r.berry_present
    assert r.berry_offset[0] < -0.002  # the berry lags behind: it is on the -x side
    assert np.linalg.norm(r.berry_offset - true_off) < 0.004


def _pair_scene() -> Scene:
    """Two ripe berries (36 mm) hanging side by side from one node."""
    bench = BenchLayout()
    node = (0.0, 0.42, 0.42)
    support = ((0.0, 0.6, 0.64), (0.0, 0.545, 0.63), (0.0, 0.44, 0.63))
    truss = Truss(
        id=100,
        plant=0,
        support=support,
        points=((0.0, 0.44, 0.63), (0.0, 0.43, 0.55), (0.0, 0.42, 0.48), node),
    )
    berries = []
    for i, dx in enumerate((-0.019, 0.019)):
        ped = (node, (dx * 0.6, 0.42, 0.39), (dx, 0.42, 0.36))
        from sim_drivers.params import PhysicsParams

        berries.append(
            Berry(
                id=101 + i,
                kind="ripe",
                truss=100,
                truss_point=3,
                peduncle=ped,
                diameter=0.036,
                length=0.040,
                mass=berry_mass(0.036, 0.040, PhysicsParams()),
            )
        )
    return Scene(
        seed=0, cultivar="murano", bench=bench, trusses=(truss,), berries=tuple(berries), leaves=()
    )


def test_a_blocked_finger_is_reported() -> None:
    r = SimRobot.from_scene(_pair_scene())
    r.ready()
    a, b = (r.world.berry_position(i) for i in (101, 102))
    _swallow(r, (a + b) / 2)
    assert sorted(r.truth.inside_gripper()) == [101, 102]
    r.gripper.close()
    r.advance(0.8)
    reading = r.gripper.read()
    assert reading.finger_opening > r.config.gripper.closed_tolerance
    assert r.gripper.blocked.any()
    assert max(h.peak_force for h in r.truth.hits().values()) > 1.0


def test_stuck_and_noisy_ir_cutter_jam_and_delay(robot: SimRobot) -> None:
    robot.faults.ir_stuck = {1: 1.0}
    r = robot.gripper.read()
    assert r.ir[1] == 1.0 and r.ir[0] < 0.2
    robot.faults.ir_stuck = {}
    robot.faults.ir_noise = 0.2
    a, b = robot.gripper.read().ir, robot.gripper.read().ir
    assert not np.allclose(a, b)
    robot.faults.ir_noise = 0.0
    robot.faults.cutter_jam = True
    robot.gripper.cut()
    robot.advance(0.5)
    assert robot.gripper.read().cutter is CutterState.JAMMED
    robot.faults.gripper_delay = 0.3
    robot.gripper.close()
    robot.advance(0.25)
    assert robot.gripper.read().finger_opening == 1.0
    robot.advance(0.5)
    assert robot.gripper.read().finger_opening == 0.0
    robot.faults.gripper_fault = "finger_motor_overtemp"
    assert robot.gripper.read().fault == "finger_motor_overtemp"


def test_setpoints_need_an_enabled_homed_arm() -> None:
    r = SimRobot.from_seed(3, "malling_centenary")
    with pytest.raises(HardwareError):
        r.arm.send_setpoint(r.arm.q, np.zeros(3), np.zeros(3))


def _advance_reference(r: SimRobot, dt: float) -> None:
    """The per-step loop of the time model, spelled out (no batching, no caches)."""
    step = r.world.model.opt.timestep
    for _ in range(round(dt / step)):
        r.arm.update(step)
        r.gripper.update(step)
        q = r.arm.q
        r.world.set_gripper(
            r.arm.fk(q), float(q[0] + q[1]), r.gripper.opening * r.params.gripper.open_angle
        )
        r.world.step(1)
    r._read_since_advance = set()


def test_advance_equals_the_per_step_reference(monkeypatch) -> None:
    """``SimRobot.advance`` (batched quiet stretches, skipped no-op updates) gives the same
    states as the straightforward per-step loop through a close, cut and release."""
    fast, ref = (
        SimRobot.from_seed(3, "malling_centenary"),
        SimRobot.from_seed(3, "malling_centenary"),
    )
    monkeypatch.setattr(ref, "advance", lambda dt: _advance_reference(ref, dt))
    ref.arm._advance = ref.advance

    def same() -> None:
        assert fast.time == ref.time
        assert np.array_equal(fast.world.data.qpos, ref.world.data.qpos)
        assert np.array_equal(fast.world.data.qvel, ref.world.data.qvel)
        assert np.array_equal(fast.world.data.mocap_pos, ref.world.data.mocap_pos)
        assert np.array_equal(fast.arm.q, ref.arm.q) and np.array_equal(fast.arm.qd, ref.arm.qd)
        assert np.array_equal(fast.gripper.opening, ref.gripper.opening)
        assert np.array_equal(fast.gripper.blocked, ref.gripper.blocked)
        assert fast.truth.hits() == ref.truth.hits()
        assert fast.truth.cut() == ref.truth.cut()

    bid = _lone_ripe(fast.world)
    c = fast.world.berry_position(bid)
    for r in (fast, ref):
        r.ready()
    same()
    for r in (fast, ref):
        _swallow(r, c)
    same()
    for r in (fast, ref):
        r.gripper.close()
        r.advance(0.5)
        r.gripper.cut()
        r.advance(0.4)
    same()
    for r in (fast, ref):
        r.gripper.open()
        r.advance(0.5)
        r.arm.home()
        r.advance(0.5)
    same()
    assert fast.truth.cut() == [bid]
