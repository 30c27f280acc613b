"""Where an attempt's time goes: the phase stopwatch (``states.phases``) and the time budget
of ``harvester report`` / ``harvester evaluate`` (``harvester.app.report.phase_means``),
checked number by number."""

from __future__ import annotations

import math

import pytest

from harvester.app.report import compute, format_report, phase_means, phase_times
from harvester.records import AttemptStore, FailureReason, Outcome
from harvester.stages import PHASES
from states.machine import STAGES
from states.phases import PHASE_OF, PhaseClock


def test_the_clock_splits_time_between_phases_and_a_take_starts_again() -> None:
    c = PhaseClock()
    assert c.enter("detect", 1.0) is None
    assert c.enter("align", 1.5) == "detect"
    was = c.enter("sensor_wait", 2.0)  # a wait inside align
    assert was == "align"
    c.enter(was, 2.25)
    assert c.take(3.0) == {"detect": 0.5, "align": 1.25, "sensor_wait": 0.25}
    # the running phase keeps running after a take, from the take's time
    c.enter(None, 4.0)
    assert c.take(9.0) == {"align": 1.0}
    assert c.take(10.0) == {}


def test_a_clock_that_goes_back_counts_nothing_negative() -> None:
    c = PhaseClock()
    c.enter("cut", 5.0)
    assert c.take(4.0) == {"cut": 0.0}


def test_every_state_with_work_in_an_attempt_has_a_known_phase() -> None:
    assert set(PHASE_OF.values()) <= set(PHASES)
    assert set(PHASE_OF) <= set(STAGES)
    for state in ("align", "separate.bottom_push", "separate.upward_zigzag",
                  "separate.drag", "cut", "retreat", "abort"):
        assert state in PHASE_OF


def _store_with_phases(path, phases_per_attempt):
    with AttemptStore(path) as store:
        run = store.start_run("sim:murano:1", "paper")
        for outcome, phases in phases_per_attempt:
            a = store.start_attempt(run, 0, {"centre": [0.0, 0.4, 0.3]}, None)
            store.record_stage(a, "whole", outcome, 0, None if phases is None
                               else {"phases": phases})
            failed = outcome is Outcome.FAILURE
            store.finish_attempt(a, outcome, FailureReason.BERRY_LOST if failed else None,
                                 "whole" if failed else None, 1.0)
        return store.attempts()


def test_the_report_gives_the_mean_of_each_phase_for_successes_and_failures(tmp_path) -> None:
    S, F = Outcome.SUCCESS, Outcome.FAILURE
    records = _store_with_phases(tmp_path / "a.db", [
        (S, {"detect": 0.5, "align": 2.0, "bottom": 1.0, "retreat": 3.0, "sensor_wait": 0.5}),
        (S, {"detect": 1.5, "align": 3.0, "top": 2.0, "retreat": 2.0, "sensor_wait": 1.5}),
        (F, {"align": 4.0, "central": 1.0, "sensor_wait": 1.5}),
        (F, None),  # made before phases were kept: left out of the budget
    ])
    rep = compute(records)
    b = rep["mean_phase_time_s"]
    assert b["success"]["attempts"] == 2 and b["failure"]["attempts"] == 1
    s, f = b["success"]["mean_s"], b["failure"]["mean_s"]
    assert s == {"detect": 1.0, "align": 2.5, "bottom": 0.5, "central": 0.0, "top": 1.0,
                 "cut": 0.0, "retreat": 2.5, "sensor_wait": 1.0, "total": 8.5}
    assert f["align"] == 4.0 and f["central"] == 1.0 and f["total"] == 6.5
    text = format_report(rep)
    assert "Time per phase" in text
    row = next(line for line in text.splitlines() if line.strip().startswith("total"))
    assert row.split() == ["total", "6.50", "8.50"]


def test_no_attempt_with_phases_gives_dashes_not_zeros() -> None:
    b = phase_means([(True, None), (False, None)])
    assert b["success"] == {"attempts": 0, "mean_s": {p: None for p in (*PHASES, "total")}}


@pytest.mark.parametrize("bad", [
    {"align": math.nan}, {"align": -1.0}, {"align": "2"}, {"align": math.inf},
    {"unknown_phase": 1.0}, {"align": [1.0]}, {"align": None}, {"align": True},
])
def test_a_damaged_phase_entry_is_ignored_not_fatal(tmp_path, bad) -> None:
    (rec,) = _store_with_phases(tmp_path / "b.db", [(Outcome.SUCCESS, {**bad, "cut": 0.25})])
    assert phase_times(rec) == {"cut": 0.25}


def test_phases_that_are_not_a_mapping_are_no_phases(tmp_path) -> None:
    (rec,) = _store_with_phases(tmp_path / "c.db", [(Outcome.SUCCESS, [1, 2, 3])])
    assert phase_times(rec) is None


# ----- a stalled close is known when the fingers stop (states.actions.finger_stalled) ---------

from states.actions import finger_stalled  # noqa: E402


def _closing(times, openings):
    return finger_stalled(times, openings, window=0.15, delta=0.01)


def test_fingers_still_closing_are_not_stalled() -> None:
    t = [0.01 * k for k in range(30)]
    assert not _closing(t, [1.0 - 0.025 * k for k in range(30)])


def test_fingers_that_moved_and_then_stopped_are_stalled_after_the_window() -> None:
    t = [0.01 * k for k in range(40)]
    o = [max(0.4, 1.0 - 0.025 * k) for k in range(40)]  # stop at 0.4 at t = 0.24 s
    stopped = next(k for k, v in enumerate(o) if v == 0.4)
    for k in range(stopped, 40):
        assert _closing(t[:k + 1], o[:k + 1]) == (t[k] - t[stopped] >= 0.15 - 1e-12)


def test_fingers_that_never_started_wait_out_the_timeout() -> None:
    t = [0.01 * k for k in range(100)]
    assert not _closing(t, [1.0] * 100)  # a command delay or a finger held from the start
    # a delayed start, then closing, is no stall either
    o = [1.0] * 30 + [1.0 - 0.025 * k for k in range(1, 31)]
    assert not _closing(t[:60], o)


def test_a_creeping_finger_under_the_delta_counts_as_stopped_and_a_zero_window_never_stalls(
) -> None:
    t = [0.01 * k for k in range(60)]
    o = [1.0 - 0.025 * k for k in range(20)] + [0.5 - 0.0005 * k for k in range(40)]
    assert _closing(t, o)
    assert not finger_stalled(t, o, window=0.0, delta=0.01)
    assert not finger_stalled(t[:1], o[:1], window=0.15, delta=0.01)


def test_one_small_step_then_a_stop_is_a_stall_whatever_the_wire_rounds() -> None:
    """Fingers part-closed by the drag (0.5) that close one step (0.01) and stop: the same
    stall over the simulated drivers (float64) and over the wire (float32)."""
    t = [0.01 * k for k in range(20)]
    for o1 in (0.49, float(__import__("numpy").float32(0.49))):
        o = [0.5] + [o1] * 19
        assert _closing(t, o)


def test_a_reset_forgets_time_that_belongs_to_no_attempt() -> None:
    c = PhaseClock()
    c.enter("retreat", 0.0)  # a fault braking outside an attempt, say
    c.reset()
    assert c.current is None and c.take(5.0) == {}
    c.enter("detect", 6.0)
    assert c.take(7.5) == {"detect": 1.5}
