"""`harvester run` on the simulated robot: the summary schema and the records behind it."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from harvester.app.compose import backend_names, load_backend, summarise
from harvester.config import ConfigError
from harvester.records import AttemptStore, FailureReason, Outcome
from states.context import AttemptSummary

KEYS = {
    "attempts",
    "successes",
    "success_rate",
    "stages",
    "failure_reasons",
    "mean_manipulation_time_s",
}


def test_backends_are_entry_points():
    assert "sim" in backend_names()
    assert callable(load_backend("sim"))
    with pytest.raises(ConfigError, match="unknown backend 'nope'"):
        load_backend("nope")


def _result(success, stages, obstacles, reason=None, t=5.0):
    return AttemptSummary(0, np.zeros(3), success, reason, None, t, stages, obstacles)


def test_summary_arithmetic():
    s, f = Outcome.SUCCESS, Outcome.FAILURE
    results = [
        _result(True, {"bottom": s, "central": s, "top": s}, {"bottom": 2, "central": 0, "top": 1}),
        _result(
            False,
            {"bottom": s, "central": f},
            {"bottom": 1, "central": 3, "top": 0},
            FailureReason.OBSTACLE_CAPTURED,
            3.0,
        ),
        _result(False, {}, {"bottom": 0, "central": 0, "top": 0}, FailureReason.TARGET_MOVED, 1.0),
    ]
    out = summarise(results)
    assert out["attempts"] == 3 and out["successes"] == 1
    assert out["success_rate"] == pytest.approx(1 / 3)
    assert out["stages"] == {
        "bottom": {"attempts": 2, "successes": 2},
        "central": {"attempts": 1, "successes": 0},
        "top": {"attempts": 1, "successes": 1},
    }
    assert out["failure_reasons"] == {"obstacle_captured": 1, "target_moved": 1}
    assert out["mean_manipulation_time_s"] == pytest.approx(3.0)


@pytest.mark.slow
def test_run_json_on_the_simulator(tmp_path):
    db = tmp_path / "h.db"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "harvester.app.cli",
            "run",
            "--seed",
            "3",
            "--cultivar",
            "malling_centenary",
            "--json",
            "--db",
            str(db),
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    summary = json.loads(proc.stdout)  # stdout is exactly one JSON object
    assert KEYS <= set(summary)
    assert summary["final_state"] == "done" and summary["attempts"] >= 1
    assert "detect" in proc.stderr  # progress goes to stderr
    with AttemptStore(db) as store:
        records = store.attempts()
    assert len(records) == summary["attempts"]
    assert all(r.outcome in (Outcome.SUCCESS, Outcome.FAILURE) for r in records)
    assert all("whole" in r.stages for r in records)
    failures = sum(summary["failure_reasons"].values())
    assert failures == summary["attempts"] - summary["successes"]
