"""Failure forensics: what a failed attempt's record keeps (the gripper's readings when it
was aborted, at the central stage's end) and ``harvester report --failures``, which groups
failures by mechanism."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_machine import berry, make
from test_report import occ

from harvester.app.cli import main
from harvester.app.report import failure_mechanism, format_mechanisms, load, mechanisms
from harvester.records import AttemptStore, FailureReason, Outcome

F = Outcome.FAILURE


def _failed(store, run, reason, stage, occupancy=None, evidence=None, top=None,
            bottom_detail=None):
    a = store.start_attempt(run, 0, {"centre": [0.0, 0.4, 0.3]},
                            occ() if occupancy is None else occupancy)
    store.set_plan(a, {"top": top, "bottom": {"kind": "none"}})
    if bottom_detail is not None:
        store.record_stage(a, "bottom", Outcome.SUCCESS, 0, bottom_detail)
    store.record_stage(a, "whole", F, 0, None if evidence is None else {"evidence": evidence})
    store.finish_attempt(a, F, reason, stage, 5.0)
    return a


@pytest.fixture
def records(tmp_path):
    path = tmp_path / "f.db"
    with AttemptStore(path) as store:
        run = store.start_run("fake", "paper")
        fnc = FailureReason.FINGERS_NOT_CLOSED
        _failed(store, run, fnc, "top", occ(l1="L_C"), {"abort": {"opening": 0.62}})
        _failed(store, run, fnc, "top", occ(l1="L_C,C_C"), {"abort": {"opening": 0.3}},
                top={"direction": [0.0, -0.05]})
        _failed(store, run, fnc, "top", occ(), {"abort": {"opening": 0.12}})
        _failed(store, run, fnc, "top", occ(), {"abort": {"opening": 0.15}})
        _failed(store, run, fnc, "top", occ())  # an old record: no evidence
        _failed(store, run, FailureReason.BERRY_NOT_ENTERED, "central",
                bottom_detail={"realigned_mm": 14.0})
        _failed(store, run, FailureReason.BERRY_NOT_ENTERED, "central",
                bottom_detail={"realigned_mm": 2.0})
        _failed(store, run, FailureReason.BERRY_LOST, "whole")
        _failed(store, run, FailureReason.TARGET_MOVED, "before")
        ok = store.start_attempt(run, 0, {"centre": [0.0, 0.4, 0.3]}, occ())
        store.finish_attempt(ok, Outcome.SUCCESS, None, None, 4.0)
    return path, load(path)


def test_each_failure_gets_its_mechanism(records):
    _, recs = records
    got = [failure_mechanism(r) for r in recs if r.outcome is F]
    assert got == [
        "fingers stopped wide open (a berry-sized body between them); layer 1 occupied, "
        "no drag planned",
        "fingers stopped half closed (a body beside the target); after a drag",
        "fingers stopped nearly closed (a stem, peduncle or small flower); layer 1 free",
        "fingers stopped nearly closed (a stem, peduncle or small flower); layer 1 free",
        "fingers stopped; layer 1 free",
        "berry not in the cup; the push moved the target more than 10 mm",
        "berry not in the cup at the central stage's end",
        "berry lost during the retreat",
        "target_moved",
    ]


def test_mechanisms_are_grouped_most_frequent_first(records):
    _, recs = records
    groups = mechanisms(recs, examples=1)
    assert len(groups) == 8 and sum(g["count"] for g in groups) == 9
    first = groups[0]
    assert first["mechanism"].startswith("fingers stopped nearly closed")
    assert (first["count"], first["stages"], len(first["attempts"])) == (2, {"top": 2}, 1)
    assert first["share"] == pytest.approx(2 / 9)
    text = format_mechanisms(groups)
    assert "2   22.2 %  fingers stopped nearly closed" in text
    assert format_mechanisms([]).endswith("(no failures)")


def test_report_failures_command(records, capsys):
    path, _ = records
    assert main(["report", "--db", str(path), "--failures"]) == 0
    out = capsys.readouterr().out
    assert "Failures by mechanism" in out and "berry lost during the retreat" in out
    assert main(["report", "--db", str(path), "--failures", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert [g["count"] for g in data["failure_mechanisms"]] == [2, 1, 1, 1, 1, 1, 1, 1]
    assert main(["report", "--db", str(path)]) == 0
    assert "Failures by mechanism" not in capsys.readouterr().out


def test_a_stalled_close_keeps_what_the_gripper_read(tmp_path):
    """Fake devices whose fingers stop at 0.3 open: the record keeps that opening and the
    central stage's end, and the report names the mechanism."""
    _, store, m = make(tmp_path, [berry(0.0, 0.40, 0.30)], block_fingers=True)
    assert m.run() == "done"
    (rec,) = store.attempts()
    assert rec.failure_reason == "fingers_not_closed"
    evidence = rec.stages["whole"].detail["evidence"]
    assert evidence["abort"]["opening"] == 0.3
    assert evidence["central_end"]["berry_present"] is True
    assert evidence["central_end"]["opening"] == 1.0
    assert len(evidence["abort"]["tool_mm"]) == 3
    assert np.isfinite(evidence["abort"]["tool_mm"]).all()
    assert failure_mechanism(rec) == (
        "fingers stopped half closed (a body beside the target); layer 1 free")


def test_a_success_keeps_no_evidence(tmp_path):
    _, store, m = make(tmp_path, [berry(0.0, 0.40, 0.30)])
    assert m.run() == "done"
    (rec,) = store.attempts()
    assert rec.outcome is Outcome.SUCCESS
    assert "evidence" not in rec.stages["whole"].detail
