"""The coordinator of several arms on one row: its pure rules, its messages, its
transports (issue #20, part 3)."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from harvester.app.coordinator import core
from harvester.app.coordinator.core import (
    DONE,
    TARGET,
    WAIT,
    Candidate,
    Rules,
    Section,
    arrived,
    choose,
    claim,
    compatible,
    detected,
    finish,
    gap,
    park,
    share,
    swept,
)
from harvester.app.coordinator.service import Coordinator
from harvester.app.coordinator.transport import InProcess

RULES = Rules(clearance=0.25, margin=0.06, match_radius=0.03, column=0.10)


def cand(x: float, low: float = 0.30, y: float = 0.45) -> Candidate:
    return Candidate((x, y, low + 0.02), low)


def test_swept_gap_and_compatible_are_exact() -> None:
    assert swept([0.2, -0.1, 0.05], 0.06) == pytest.approx((-0.16, 0.26))
    assert gap((0.0, 0.1), (0.35, 0.5)) == pytest.approx(0.25)
    assert gap((0.35, 0.5), (0.0, 0.1)) == pytest.approx(0.25)
    assert gap((0.0, 0.4), (0.3, 0.5)) == pytest.approx(-0.1)
    assert compatible((0.0, 0.125), [(0.375, 0.5)], 0.25)  # exactly the clearance
    assert not compatible((0.0, 0.125), [(0.37, 0.5)], 0.25)
    assert compatible((0.0, 0.125), [], 0.25)


def test_one_arm_works_left_to_right_lowest_first_in_a_slice() -> None:
    s = detected(Section(), 0, [cand(0.15, 0.40), cand(0.02, 0.35), cand(0.08, 0.25),
                                cand(-0.2, 0.45)])
    c = choose(s, 0, tool_x=-0.35, punnet_x=-0.35, rules=RULES)
    assert (c.kind, c.index) == (TARGET, 3)  # the slice [-0.2, -0.1) first
    assert c.reserved == pytest.approx((-0.41, -0.14))
    s = claim(s, 0, cand(-0.2, 0.45), c)
    s = finish(s, 0, True)
    c = choose(s, 0, tool_x=-0.35, punnet_x=-0.35, rules=RULES)
    assert c.index == 2  # slice [0, 0.1): 0.08 (low 0.25) below 0.02 (low 0.35)


def test_a_target_too_close_to_the_other_arm_waits_a_far_one_is_given() -> None:
    s = detected(Section(), 1, [cand(0.5)])
    s = claim(s, 1, cand(0.5), choose(s, 1, tool_x=0.8, punnet_x=0.8, rules=RULES))
    assert s.working[1].reserved == pytest.approx((0.44, 0.86))
    near_one = detected(s, 0, [cand(0.2)])  # would reserve (-0.41, 0.26): gap 0.18
    assert choose(near_one, 0, -0.35, -0.35, RULES).kind == WAIT
    both = detected(s, 0, [cand(0.2), cand(0.0)])  # 0.0 reserves (-0.41, 0.06): gap 0.38
    c = choose(both, 0, -0.35, -0.35, RULES)
    assert (c.kind, c.index) == (TARGET, 1)
    assert gap(c.reserved, s.working[1].reserved) >= RULES.clearance


def test_an_idle_arm_in_the_way_is_asked_to_move() -> None:
    s = park(Section(), 1, 0.30, RULES)  # arm 1 idle at 0.30 (it aborted there)
    s = detected(s, 0, [cand(0.1)])
    c = choose(s, 0, -0.35, -0.35, RULES)
    assert (c.kind, c.move) == (WAIT, True)


def test_an_arm_that_has_left_blocks_for_good_and_is_no_reason_to_wait() -> None:
    # arm 1 finished and stays parked at 0.65 (its end of the row): a berry of arm 0's
    # at 0.30 would reserve (-0.41, 0.36), 0.23 from arm 1's (0.59, 0.71); waiting for
    # arm 1 to move would be waiting for ever
    s = core.leave(Section(), 1, 0.65, RULES)
    assert s.left == frozenset({1}) and s.parked[1] == pytest.approx((0.59, 0.71))
    s = detected(s, 0, [cand(0.30)])
    assert choose(s, 0, -0.35, -0.35, RULES).kind == DONE
    # the same place held by an arm that is only idle (it may move): wait
    idle = detected(park(Section(), 1, 0.65, RULES), 0, [cand(0.30)])
    assert choose(idle, 0, -0.35, -0.35, RULES).kind == WAIT
    # a berry clear of it is still given; an arm that asks again is back on the row
    s = detected(s, 0, [cand(0.30), cand(0.10)])
    assert (choose(s, 0, -0.35, -0.35, RULES).kind, choose(s, 0, -0.35, -0.35, RULES).index) \
        == (TARGET, 1)
    assert core.back(s, 1).left == frozenset()


def test_the_service_marks_an_arm_that_leaves_and_forgets_it_when_it_asks_again() -> None:
    c = Coordinator(RULES)
    assert c.handle({"kind": "leave", "arm": 1, "finished": None, "tool_x": 0.65,
                     "away": False})["kind"] == "ok"
    assert c.section.left == frozenset({1})
    reply = c.handle({"kind": "choose", "arm": 0, "finished": None, "tool_x": -0.35,
                      "punnet_x": -0.35, "candidates": [[0.30, 0.45, 0.32, 0.30]]})
    assert reply["kind"] == DONE
    c.handle({"kind": "choose", "arm": 1, "finished": None, "tool_x": 0.65,
              "punnet_x": 0.95, "candidates": []})
    assert c.section.left == frozenset()


def test_an_aborted_target_is_handed_to_the_other_arm_first_and_never_back() -> None:
    p = cand(0.25)
    s = detected(Section(), 0, [p])
    s = claim(s, 0, p, choose(s, 0, -0.35, -0.35, RULES))
    s = finish(s, 0, False)
    s = park(s, 0, -0.35, RULES)
    assert s.aborted == ((0, p.position),)
    # arm 1 sees it again (a little moved) beside a berry of its own, lower and further
    # left: the hand-over comes first
    s = detected(s, 1, [cand(0.62, 0.2), Candidate((0.255, 0.45, 0.32), 0.30)])
    c = choose(s, 1, 0.95, 0.95, RULES)
    assert (c.kind, c.index, c.handed_over) == (TARGET, 1, True)
    # arm 0, seeing it again, is not given it back
    again = detected(s, 0, [p])
    assert choose(again, 0, -0.35, -0.35, RULES).kind == DONE


def test_a_berry_the_other_arm_works_on_makes_this_one_wait_not_finish() -> None:
    p = cand(0.25)
    s = detected(Section(), 1, [p])
    s = claim(s, 1, p, choose(s, 1, 0.95, 0.95, RULES))
    s = detected(s, 0, [p])
    assert choose(s, 0, -0.35, -0.35, RULES).kind == WAIT
    s = park(finish(s, 1, True), 1, 0.95, RULES)
    assert choose(s, 0, -0.35, -0.35, RULES).kind == DONE  # picked: nothing left


def test_shared_berries_are_split_to_even_the_loads() -> None:
    # arm 0 alone sees 3 berries, arm 1 alone 1; both see 4 in the middle: arm 0 gets the
    # leftmost one of them, arm 1 the other 3 (4 each)
    middle = [cand(x) for x in (0.10, 0.15, 0.20, 0.25)]
    s = detected(Section(), 0, [cand(-0.3), cand(-0.2), cand(-0.1), *middle])
    s = detected(s, 1, [*middle, cand(0.7)])
    owners = share(s, 0, RULES)
    assert [owners[i] for i in range(7)] == [0, 0, 0, 0, 1, 1, 1]
    assert share(s, 1, RULES) == {0: 0, 1: 1, 2: 1, 3: 1, 4: 1}


def test_arrival_shrinks_a_claim_and_never_grows_it() -> None:
    p = cand(0.5)
    s = detected(Section(), 1, [p])
    s = claim(s, 1, p, choose(s, 1, tool_x=0.2, punnet_x=0.95, rules=RULES))
    assert s.working[1].reserved == pytest.approx((0.14, 1.01))
    s2 = arrived(s, 1, tool_x=0.51, punnet_x=0.95, rules=RULES)
    assert s2.working[1].reserved == pytest.approx((0.44, 1.01))
    s3 = arrived(s, 1, tool_x=0.0, punnet_x=0.95, rules=RULES)  # outside: no growth
    assert s3.working[1].reserved == pytest.approx((0.14, 1.01))


def test_finish_keeps_the_claims_interval_until_the_arm_parks() -> None:
    p = cand(0.5)
    s = detected(Section(), 1, [p])
    s = claim(s, 1, p, choose(s, 1, 0.95, 0.95, RULES))
    s = finish(s, 1, True)
    assert core.reservation(s, 1) == pytest.approx((0.44, 1.01))
    assert core.reservation(park(s, 1, 0.95, RULES), 1) == pytest.approx((0.89, 1.01))


# ----- property: no assignment ever brings two arms closer than the clearance ----------

xs = st.floats(min_value=-0.4, max_value=1.4, allow_nan=False)
lows = st.floats(min_value=0.2, max_value=0.5, allow_nan=False)
ops = st.lists(
    st.tuples(st.integers(0, 2),  # which arm
              st.sampled_from(["ask", "finish_ok", "finish_bad", "arrive"]),
              st.lists(st.tuples(xs, lows), max_size=6),  # its candidates when it asks
              st.floats(0.0, 1.0)),  # where in its interval its tool is
    max_size=40)


def _inside(interval: tuple[float, float], u: float, margin: float) -> float:
    lo, hi = interval[0] + margin, interval[1] - margin
    return lo + u * max(hi - lo, 0.0) if hi >= lo else (interval[0] + interval[1]) / 2


@settings(max_examples=300, deadline=None)
@given(ops, st.floats(0.0, 0.4), st.floats(0.0, 0.1))
def test_no_assignment_puts_two_arms_closer_than_the_clearance(
        operations, clearance, margin) -> None:
    rules = Rules(clearance=clearance, margin=margin)
    s = Section()
    homes = {0: -0.35, 1: 0.95, 2: 1.9}
    for arm, x in homes.items():  # the arms start far apart, each at its punnet
        s = park(s, arm, x, rules)
    for arm, op, cands, u in operations:
        here = core.reservation(s, arm)
        assert here is not None
        tool_x = _inside(here, u, margin)  # the tool stays inside what it holds
        if op == "ask" and arm not in s.working:
            s = detected(park(s, arm, tool_x, rules), arm,
                         [Candidate((x, 0.45, low), low) for x, low in cands])
            c = choose(s, arm, tool_x, homes[arm], rules)
            if c.kind == TARGET:
                s = claim(s, arm, s.detections[arm][c.index], c)
        elif op in ("finish_ok", "finish_bad") and arm in s.working:
            s = finish(s, arm, op == "finish_ok")
            s = park(s, arm, tool_x, rules)
        elif op == "arrive" and arm in s.working:
            s = arrived(s, arm, tool_x, homes[arm], rules)
        # every claim keeps the clearance to every other arm's interval, and its working
        # point (the target, inside its claim by the margin) to every other working point
        for a, ca in s.working.items():
            assert ca.reserved[0] <= ca.position[0] - margin + 1e-9
            assert ca.position[0] + margin <= ca.reserved[1] + 1e-9
            for b in set(s.working) | set(s.parked):
                if b != a:
                    assert gap(ca.reserved, core.reservation(s, b)) >= clearance - 1e-9
            for b, cb in s.working.items():
                if b != a:
                    assert abs(ca.position[0] - cb.position[0]) >= clearance + 2 * margin - 1e-9


# ----- messages and transports -------------------------------------------------------


def _ask(arm: int, xs_: list[float], tool_x: float, punnet_x: float,
         finished: bool | None = None) -> dict:
    return {"kind": "choose", "arm": arm, "finished": finished, "tool_x": tool_x,
            "punnet_x": punnet_x, "candidates": [[x, 0.45, 0.32, 0.30] for x in xs_]}


def test_coordinator_messages_through_the_in_process_transport() -> None:
    coordinator = Coordinator(RULES, expect=[0, 1])
    t = InProcess(coordinator)
    # nobody gets a target before every expected arm has told what it sees
    assert t.request(_ask(0, [-0.3, 0.2], -0.35, -0.35))["kind"] == "wait"
    got = t.request(_ask(1, [0.2, 0.7], 0.95, 0.95))
    assert (got["kind"], got["index"]) == ("target", 0)  # the shared berry: arm 1's share
    got = t.request(_ask(0, [-0.3, 0.2], -0.35, -0.35))
    assert (got["kind"], got["index"]) == ("target", 0)
    # arm 1 aborts on 0.2; arm 0, done with -0.3, is handed it
    assert t.request({"kind": "arrived", "arm": 1, "tool_x": 0.2, "punnet_x": 0.95}) == {
        "kind": "ok"}
    assert t.request(_ask(1, [0.7], 0.95, 0.95, finished=False))["index"] == 0
    got = t.request(_ask(0, [0.2], -0.35, -0.35, finished=True))
    assert got == {"kind": "target", "index": 0, "handed_over": True, "move": False}
    assert coordinator.counts["hand_overs"] == 1
    assert t.request({"kind": "leave", "arm": 0, "finished": True, "tool_x": -0.35}) == {
        "kind": "ok"}
    assert t.request({"kind": "nonsense"})["kind"] == "error"
    assert t.request({"kind": "choose"})["kind"] == "error"


def test_rules_reject_nonsense() -> None:
    with pytest.raises(ValueError):
        Rules(clearance=-1.0)
    with pytest.raises(ValueError):
        Rules(match_radius=0.0)


def test_zenoh_transport_between_two_sessions_on_loopback() -> None:
    zenoh = pytest.importorskip("zenoh")
    import socket

    from harvester.app.coordinator.transport import (
        ZenohCoordinator,
        ZenohTransport,
        zenoh_config,
    )

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    endpoint = f"tcp/127.0.0.1:{port}"
    server = zenoh.open(zenoh_config(listen=endpoint))
    arm = zenoh.open(zenoh_config(connect=endpoint))
    try:
        serving = ZenohCoordinator(server, Coordinator(RULES), prefix="test/row")
        t = ZenohTransport(arm, prefix="test/row", timeout_s=5.0)
        t.connect()
        got = t.request(_ask(0, [-0.3, 0.1], -0.35, -0.35))
        assert got == {"kind": "target", "index": 0, "handed_over": False, "move": False}
        assert t.request({"kind": "nonsense"})["kind"] == "error"
        serving.close()
        with pytest.raises(TimeoutError):
            ZenohTransport(arm, prefix="test/row", timeout_s=0.5).connect(timeout_s=1.0)
    finally:
        arm.close()
        server.close()
