"""The harvest state machine on fake devices: sequences of states, aborts, faults, records."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import structlog
from fakes.cycle import Sphere, rig

from harvester.config import Config
from harvester.records import AttemptStore, Outcome
from states.context import Context
from states.machine import TAGS, TRANSITIONS, HarvestMachine, has_tag, mermaid
from states.policies import get_policy

CONFIG = Config()


def make(tmp_path, spheres, policy="paper", config=CONFIG, **kw):
    r = rig(spheres, config, **kw)
    store = AttemptStore(tmp_path / "h.db", clock=r.world.clock)
    run = store.start_run("fake", policy)
    ctx = Context.create(config, r.devices, get_policy(policy), store, run, structlog.get_logger())
    return r, store, HarvestMachine(ctx)


def with_store(capacity):
    return dataclasses.replace(
        CONFIG, gripper=dataclasses.replace(CONFIG.gripper, store_capacity=capacity))


def punnet_visits(m):
    """A list that collects, per motion, whether it ends at the punnet."""
    punnet = np.array(m.ctx.config.harvest.punnet)
    visits = []
    m.ctx.before_motion = lambda ctx, path: visits.append(
        bool(np.linalg.norm(path[-1] - punnet) < 1e-6))
    return visits


def berry(x, y, z, r=0.015):
    return Sphere(np.array([x, y, z]), r)


def compact(history):
    out = []
    for s in history:
        if not out or out[-1] != s:
            out.append(s)
    return out


def test_two_isolated_berries_are_picked_in_order(tmp_path):
    r, store, m = make(tmp_path, [berry(0.06, 0.40, 0.32), berry(-0.04, 0.42, 0.28)])
    assert m.run() == "done"
    cycle = ["detect", "align", "separate.bottom_push", "separate.upward_zigzag", "cut", "retreat"]
    assert compact(m.ctx.history) == ["idle", *cycle, *cycle, "detect", "unload"]
    assert [res.success for res in m.ctx.results] == [True, True]
    # Lowest first.
    assert m.ctx.results[0].target_centre[2] < m.ctx.results[1].target_centre[2]
    recs = store.attempts()
    assert [a.outcome for a in recs] == [Outcome.SUCCESS, Outcome.SUCCESS]
    assert set(recs[0].stages) == {"align", "bottom", "central", "top", "whole"}
    assert recs[0].plan["bottom"]["kind"] == "none"
    assert all(s.picked for s in r.world.spheres)


def test_blind_gripper_aborts_and_the_next_target_is_tried(tmp_path):
    # the IR sensors must see every berry (by default only where they span it: test_sensing)
    always = dataclasses.replace(
        CONFIG, harvest=dataclasses.replace(CONFIG.harvest, presence_check="always"))
    r, store, m = make(tmp_path, [berry(0.06, 0.40, 0.32), berry(-0.04, 0.42, 0.28)],
                       config=always, blind=True)
    assert m.run() == "done"
    assert compact(m.ctx.history).count("abort") == 2
    recs = store.attempts()
    assert [a.failure_reason for a in recs] == ["berry_not_entered"] * 2
    assert [a.failure_stage for a in recs] == ["central"] * 2
    assert recs[0].stages["bottom"].outcome is Outcome.SUCCESS
    # The arm ended safe: below the canopy, at the travel height (from the detections:
    # below the lowest berry's bottom layer, above safe_z).
    assert CONFIG.harvest.safe_z < m.ctx.travel_height() < 0.28 - 0.015
    assert r.arm.tool()[2] <= m.ctx.travel_height() + 1e-6


def test_berries_go_to_the_store_and_to_the_punnet_once_at_the_end(tmp_path):
    r, _, m = make(tmp_path, [berry(0.06, 0.40, 0.32), berry(-0.04, 0.42, 0.28)])
    visits = punnet_visits(m)
    assert m.run() == "done"
    assert [res.success for res in m.ctx.results] == [True, True]
    assert visits.count(True) == 1 and visits[-1]  # only the unload at the end
    assert r.gripper.stored == 0  # emptied there
    assert np.allclose(r.arm.tool(), CONFIG.harvest.punnet, atol=1e-6)


def test_a_full_store_is_emptied_at_the_punnet_before_the_next_target(tmp_path):
    r, _, m = make(tmp_path, [berry(0.06, 0.40, 0.32), berry(-0.04, 0.42, 0.28)],
                       config=with_store(1))
    visits = punnet_visits(m)
    assert m.run() == "done"
    assert [res.success for res in m.ctx.results] == [True, True]
    assert visits.count(True) == 2  # after each pick (the store takes one)
    assert compact(m.ctx.history)[-2:] == ["detect", "unload"]
    assert r.gripper.stored == 0


def test_without_a_store_every_berry_goes_to_the_punnet_in_the_cup(tmp_path):
    r, _, m = make(tmp_path, [berry(0.06, 0.40, 0.32), berry(-0.04, 0.42, 0.28)],
                       config=with_store(0))
    visits = punnet_visits(m)
    assert m.run() == "done"
    assert [res.success for res in m.ctx.results] == [True, True]
    assert visits.count(True) == 2 and r.gripper.stored == 0
    assert r.world.held is None  # released from the cup at the punnet


def test_a_berry_the_store_does_not_take_goes_to_the_punnet_in_the_cup(tmp_path):
    r, _, m = make(tmp_path, [berry(0.0, 0.40, 0.30)])
    r.gripper.store = lambda: None  # a store that never takes the berry
    visits = punnet_visits(m)
    assert m.run() == "done"
    (res,) = m.ctx.results
    assert res.success and visits.count(True) == 1 and r.world.held is None


def test_fingers_that_cannot_close_abort_in_the_top_stage(tmp_path):
    _, store, m = make(tmp_path, [berry(0.0, 0.40, 0.30)], block_fingers=True)
    assert m.run() == "done"
    (rec,) = store.attempts()
    assert rec.failure_reason == "fingers_not_closed" and rec.failure_stage == "top"


def test_estop_ends_in_fault_and_records_the_attempt(tmp_path):
    r, store, m = make(tmp_path, [berry(0.0, 0.40, 0.30)], estop_after=60)
    assert m.run() == "fault"
    assert m.ctx.history[-1] == "fault"
    (rec,) = store.attempts()
    assert rec.outcome is Outcome.FAILURE and rec.failure_reason == "emergency_stop"
    # Only an explicit reset leaves the fault state.
    assert m.step() == "fault"
    r.arm.estop = False
    m.reset()
    assert m.state == "idle"


def test_dropped_frames_are_retried(tmp_path):
    _, _, m = make(tmp_path, [berry(0.0, 0.40, 0.30)], drop_first=2)
    assert m.run() == "done"
    assert m.ctx.results[0].success


def test_none_policy_rises_straight(tmp_path):
    obstacle = Sphere(np.array([0.0, 0.408, 0.255]), 0.015, ripe=False)
    _, store, m = make(tmp_path, [berry(0.0, 0.40, 0.30), obstacle], policy="none")
    m.run()
    (rec,) = store.attempts()
    assert rec.plan["bottom"]["kind"] == "none"
    assert np.array(rec.occupancy)[3, 1, 1]  # the obstacle was seen, and ignored


def test_paper_policy_pushes_the_obstacle_below(tmp_path):
    obstacle = Sphere(np.array([0.0, 0.408, 0.255]), 0.015, ripe=False)
    _, store, m = make(tmp_path, [berry(0.0, 0.40, 0.30), obstacle])
    m.run()
    (rec,) = store.attempts()
    assert rec.plan["bottom"]["kind"] == "single"  # only C_C occupied: along the gripper path


def test_diagram_comes_from_the_machine():
    text = mermaid()
    for t in TRANSITIONS:
        assert f": {t['trigger']}" in text
    assert "separate__upward_zigzag --> separate__drag : swallowed_drag" in text


def test_state_groups_are_tags_of_the_machine_states(tmp_path):
    _, _, m = make(tmp_path, [berry(0.0, 0.40, 0.30)])
    states = m.machine.states
    assert [n for n, s in states.items() if "attempt" in s.tags] == [
        "align", "separate", "cut", "retreat"
    ]
    assert [n for n, s in states.items() if "terminal" in s.tags] == ["fault", "done"]
    # a parent's tags hold for its children
    assert has_tag(m.machine, "separate.drag", "attempt")
    assert has_tag(m.machine, "separate.bottom_push", "running")
    assert not has_tag(m.machine, "detect", "attempt")
    assert not has_tag(m.machine, "interrupted", "running")
    by_trigger = {t["trigger"]: t for t in TRANSITIONS}
    assert by_trigger["abort"]["source"] == [n for n, t in TAGS.items() if "attempt" in t]
    assert by_trigger["interrupt"]["source"] == [n for n, t in TAGS.items() if "running" in t]
    assert not m.finished
    text = mermaid(m)
    assert "    done --> [*]" in text and "    fault --> [*]" in text


def test_a_chooser_that_says_wait_looks_again_through_the_machine(tmp_path):
    """A coordinator's "wait" comes back through the machine (``detect`` again, with its
    ``on_enter``), so a stop requested while the arm waits is taken at the next look,
    not after the whole wait."""
    from states.context import AGAIN

    _, _, m = make(tmp_path, [berry(0.06, 0.40, 0.32)])
    looks: list[str] = []

    def wait_then_pick(ctx, candidates):
        looks.append("look")
        if len(looks) < 3:
            return AGAIN
        return candidates[0] if candidates else None

    entered: list[str] = []
    m.ctx.chooser = wait_then_pick
    m.on_enter = lambda state, ctx: entered.append(state)
    assert m.run() == "done"
    assert m.ctx.history[:5] == ["idle", "detect", "detect", "detect", "align"]
    assert entered[:5] == ["idle", "detect", "detect", "detect", "align"]
    assert [res.success for res in m.ctx.results] == [True]

    (tmp_path / "stop").mkdir()
    _, _, m = make(tmp_path / "stop", [berry(0.06, 0.40, 0.32)])
    asked: list[int] = []

    def wait_for_ever(ctx, candidates):
        asked.append(1)
        if len(asked) == 2:
            ctx.stop_requested.set()  # say, the daemon's control socket
        return AGAIN

    m.ctx.chooser = wait_for_ever
    assert m.run() == "done"
    assert "interrupted" in m.ctx.history and len(asked) == 2
    assert m.ctx.results == []


def _open_heights(r, m):
    """The tool height at each ``gripper.open()`` and the store count then."""
    opened = []
    real_open = r.gripper.open

    def spy_open():
        opened.append((float(r.arm.tool()[2]), r.gripper.stored))
        real_open()

    r.gripper.open = spy_open
    return opened


def _with_release(mode):
    return dataclasses.replace(
        CONFIG, harvest=dataclasses.replace(CONFIG.harvest, release_before_descent=mode))


@pytest.mark.parametrize(("mode", "at_the_cut"), [("always", True), ("never", False)])
def test_where_the_fingers_open_after_the_cut(tmp_path, mode, at_the_cut):
    """With the release the first open once the berry is in the store is up at the cut
    (above the berry's bottom: the way down starts only after it); without it, only below
    the target's entry point."""
    r, _, m = make(tmp_path, [berry(0.0, 0.40, 0.30)], config=_with_release(mode))
    opened = _open_heights(r, m)
    assert m.run() == "done"
    (res,) = m.ctx.results
    assert res.success
    z = next(z for z, n in opened if n == 1)
    assert (z > 0.30 - 0.015) is at_the_cut


def test_release_when_obstacles_follows_the_targets_rois_lower_layers(tmp_path):
    from states.retreat import release_first

    _, _, m = make(tmp_path, [berry(0.0, 0.40, 0.30)], config=_with_release("when_obstacles"))
    ctx = m.ctx
    assert release_first(ctx)  # no attempt: release, to be safe

    class Target:
        occupancy = np.zeros((4, 3, 3), dtype=bool)

    class Attempt:
        target = Target()

    ctx.attempt = Attempt()
    assert not release_first(ctx)
    Target.occupancy[0, 1, 1] = True  # layer 1 (the top stage): nothing to scoop up
    assert not release_first(ctx)
    Target.occupancy[2, 1, 1] = True  # the target's own column in a central layer
    assert not release_first(ctx)
    Target.occupancy[2, 0, 1] = True  # a central obstacle
    assert release_first(ctx)
    Target.occupancy[2, 0, 1] = False
    Target.occupancy[3, 1, 1] = True  # below the target (layer 4)
    assert release_first(ctx)
    ctx.attempt = None
