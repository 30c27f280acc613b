"""Attempt records: written as they happen, WAL mode, crash leaves them readable."""

from __future__ import annotations

import sqlite3
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from harvester.records import (
    SCHEMA_VERSION,
    AttemptStore,
    FailureReason,
    Outcome,
    RecordsError,
)


def test_attempt_round_trip(tmp_path):
    db = tmp_path / "h.db"
    with AttemptStore(db) as store:
        run = store.start_run("sim", "paper", {"seed": 3})
        occ = np.zeros((4, 3, 3), dtype=bool)
        occ[3, 1, 1] = True
        a = store.start_attempt(run, 0, {"centre": np.array([0.1, 0.4, 0.3])}, occ)
        store.set_plan(a, {"bottom": "single"})
        store.record_stage(a, "bottom", Outcome.SUCCESS, obstacles=1, detail={"kind": "single"})
        store.record_stage(a, "central", Outcome.SKIPPED)
        store.finish_attempt(a, Outcome.FAILURE, FailureReason.FINGERS_NOT_CLOSED, "top", 4.5)
        (rec,) = store.attempts(run)
    assert rec.target == {"centre": [0.1, 0.4, 0.3]}
    assert np.array(rec.occupancy).shape == (4, 3, 3) and rec.occupancy[3][1][1] is True
    assert rec.plan == {"bottom": "single"}
    assert rec.outcome is Outcome.FAILURE and rec.failure_reason == "fingers_not_closed"
    assert rec.failure_stage == "top" and rec.manipulation_time_s == 4.5
    assert rec.stages["bottom"].obstacles == 1 and rec.stages["bottom"].detail == {"kind": "single"}
    assert rec.stages["central"].outcome is Outcome.SKIPPED
    assert FailureReason.FINGERS_NOT_CLOSED.paper_category == "top.1"
    assert FailureReason.SENSOR_FAULT.paper_category is None


def test_wal_and_schema_version(tmp_path):
    db = tmp_path / "h.db"
    AttemptStore(db).close()
    con = sqlite3.connect(db)
    assert con.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    con.execute("UPDATE meta SET value = '99' WHERE key = 'schema_version'")
    con.commit()
    con.close()
    with pytest.raises(
        RecordsError, match=f"schema version 99, this controller writes {SCHEMA_VERSION}"
    ):
        AttemptStore(db)
    bad = tmp_path / "bad.db"
    bad.write_bytes(b"not a database at all" * 100)
    with pytest.raises(RecordsError, match="not a usable attempt database"):
        AttemptStore(bad)


def test_bad_calls_are_rejected(tmp_path):
    with AttemptStore(tmp_path / "h.db") as store:
        a = store.start_attempt(store.start_run("sim", "none"), 0, {})
        with pytest.raises(ValueError, match="unknown stage"):
            store.record_stage(a, "middle", Outcome.SUCCESS)
        with pytest.raises(ValueError, match="failure reason"):
            store.finish_attempt(a, Outcome.FAILURE)


def test_killed_process_loses_nothing_and_restart_marks_interrupted(tmp_path):
    db = tmp_path / "h.db"
    script = textwrap.dedent(
        f"""
        import os, signal
        from harvester.records import AttemptStore, Outcome
        store = AttemptStore({str(db)!r})
        run = store.start_run("sim", "paper")
        done = store.start_attempt(run, 0, {{}})
        store.finish_attempt(done, Outcome.SUCCESS, manipulation_time_s=3.0)
        busy = store.start_attempt(run, 1, {{}})
        store.record_stage(busy, "bottom", Outcome.SUCCESS)
        os.kill(os.getpid(), signal.SIGKILL)
        """
    )
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True)
    assert proc.returncode == -9
    with AttemptStore(db) as store:
        assert store.mark_interrupted() == [2]
        first, second = store.attempts()
        assert first.outcome is Outcome.SUCCESS
        assert second.outcome is Outcome.INTERRUPTED and second.failure_reason == "interrupted"
        assert second.stages["bottom"].outcome is Outcome.SUCCESS
        assert store.mark_interrupted() == []
