"""`harvester report`: the paper's Fig. 12, Table 1 and Table 2 from a fixture database
built with AttemptStore, checked number by number."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from harvester.app.cli import main
from harvester.app.report import compute, format_report, load
from harvester.perception.roi import layer_from_blocks
from harvester.records import AttemptStore, FailureReason, Outcome

ROOT = Path(__file__).resolve().parents[1]
S, F = Outcome.SUCCESS, Outcome.FAILURE


def occ(l1="", l2="", l3="", l4=""):
    return np.stack(
        [layer_from_blocks([b for b in layer.split(",") if b]) for layer in (l1, l2, l3, l4)]
    )


def _attempt(store, run, occupancy, stages, outcome, reason=None, stage=None, t=None):
    a = store.start_attempt(run, 0, {"centre": [0.0, 0.4, 0.3]}, occupancy)
    for name, (o, n) in stages.items():
        store.record_stage(a, name, o, n)
    if outcome is not Outcome.IN_PROGRESS:
        store.finish_attempt(a, outcome, reason, stage, t)
    return a


@pytest.fixture
def db(tmp_path):
    path = tmp_path / "fixture.db"
    with AttemptStore(path) as store:
        r1 = store.start_run("sim:murano:1", "paper")
        r2 = store.start_run("sim:murano:2", "paper")
        # A1 success: obstacles bottom 2, central 2 (C_C of layer 2 is the target's), top 1.
        _attempt(
            store,
            r1,
            occ(l1="C_C", l2="R_R,C_C", l3="L_F", l4="L_C,C_C"),
            {"bottom": (S, 2), "central": (S, 2), "top": (S, 1), "whole": (S, 0)},
            S,
            t=6.0,
        )
        # A2 fails in the central layers: bottom 1, central 3, top 0.
        _attempt(
            store,
            r1,
            occ(l3="L_C,C_F,R_C", l4="R_F"),
            {"bottom": (S, 1), "central": (F, 3), "whole": (F, 0)},
            F,
            FailureReason.OBSTACLE_CAPTURED,
            "central",
            4.0,
        )
        # A3 fails before manipulation (no stage records): bottom 3, top 2.
        _attempt(
            store,
            r1,
            occ(l1="C_C,L_C", l4="L_R,C_R,R_R"),
            {},
            F,
            FailureReason.TARGET_MOVED,
            "before",
            2.0,
        )
        # A4 success, no obstacles anywhere.
        _attempt(store, r1, occ(), {"bottom": (S, 0), "central": (S, 0), "top": (S, 0)}, S, t=5.0)
        # A5 fails in the top layer: central 1, top 3.
        _attempt(
            store,
            r1,
            occ(l1="C_C,C_F,R_F", l2="L_C"),
            {"bottom": (S, 0), "central": (S, 1), "top": (F, 3)},
            F,
            FailureReason.FINGERS_NOT_CLOSED,
            "top",
            8.0,
        )
        # A6 interrupted, A7 still in progress: counted apart.
        _attempt(
            store,
            r1,
            occ(l4="C_C"),
            {"bottom": (S, 1)},
            Outcome.INTERRUPTED,
            FailureReason.INTERRUPTED,
            "central",
            3.0,
        )
        _attempt(store, r1, occ(l4="C_C"), {}, Outcome.IN_PROGRESS)
        # A8 fails before manipulation: bottom 1.
        _attempt(store, r2, occ(l4="C_F"), {}, F, FailureReason.LOCALISATION, "before", 1.0)
        # A9 a driver fault; no stored occupancy: obstacles from the stage records (bottom 2).
        _attempt(store, r2, None, {"bottom": (S, 2)}, F, FailureReason.DRIVER_FAULT, "whole", 3.0)
    return path


def test_report_numbers_match_the_fixture(db):
    rep = compute(load(db))
    assert (rep["attempts"], rep["successes"]) == (7, 2)
    assert (rep["interrupted"], rep["in_progress"], rep["runs"]) == (1, 1, 2)
    rates = rep["success_rates"]
    assert {k: (v["successes"], v["attempts"]) for k, v in rates.items()} == {
        # a stage counts the attempts with obstacles there that reached it: A3 and A8
        # failed before manipulation and have no stage result
        "bottom": (3, 3),  # A1 A2 A9
        "central": (2, 3),  # A1 A5 of A1 A2 A5
        "top": (1, 2),  # A1 of A1 A5
        "whole": (2, 7),
    }
    assert rates["bottom"]["rate"] == pytest.approx(1.0)
    assert rates["whole"]["rate"] == pytest.approx(2 / 7)
    # each rate with its 95 % Wilson interval (tests/test_stats.py checks the numbers)
    assert (rates["central"]["lo"], rates["central"]["hi"]) == pytest.approx(
        (0.207660, 0.938508), abs=1e-6)
    assert (rates["whole"]["lo"], rates["whole"]["hi"]) == pytest.approx((0.082219, 0.641066),
                                                                          abs=1e-6)
    m = rep["mean_obstacles"]
    assert m["bottom"] == {"failure": None, "success": pytest.approx(5 / 3)}
    assert m["central"] == {"failure": pytest.approx(3.0), "success": pytest.approx(1.5)}
    assert m["top"] == {"failure": pytest.approx(3.0), "success": pytest.approx(1.0)}
    assert m["whole"] == {"failure": pytest.approx(16 / 5), "success": pytest.approx(2.5)}
    t = rep["mean_manipulation_time_s"]
    assert t == {"failure": pytest.approx(18 / 5), "success": pytest.approx(5.5)}
    reasons = rep["failure_reasons"]
    assert {k: v["failures"] for k, v in reasons.items()} == {
        "before": 2,
        "bottom": 0,
        "central": 1,
        "top": 1,
        "whole": 1,
    }
    assert list(reasons["before"]["reasons"]) == ["localisation", "target_moved"]
    assert reasons["before"]["reasons"]["target_moved"] == {
        "count": 1,
        "share": 0.5,
        "paper_category": "before.1",
    }
    assert reasons["central"]["reasons"]["obstacle_captured"]["paper_category"] == "central.3"
    assert reasons["top"]["reasons"]["fingers_not_closed"]["share"] == 1.0
    assert reasons["whole"]["reasons"]["driver_fault"]["paper_category"] is None
    assert compute([])["success_rates"]["top"] == {
        "attempts": 0, "successes": 0, "rate": None, "lo": None, "hi": None
    }
    # One run only.
    only = compute(load(db, [2]))
    assert (only["attempts"], only["successes"], only["runs"]) == (2, 0, 1)


def test_report_text_lays_out_the_three_tables(db):
    text = format_report(compute(load(db)))
    assert "7 finished attempts in 2 runs (1 interrupted, 1 in progress: not counted)" in text
    assert "  bottom layer             3         3   100.0 %    43.9-100.0 %" in text
    assert "  whole process            2         7    28.6 %      8.2-64.1 %" in text
    assert "  obstacles, bottom layer                 -            1.7" in text
    assert "  obstacles, central layers             3.0            1.5" in text
    assert "  manipulation time, s                  3.6            5.5" in text
    assert "  central layers (1 failure)" in text
    assert "    target_moved               1    50.0 %  [paper before.1]" in text


def test_report_cli_json_and_png(db, tmp_path, capsys):
    png = tmp_path / "rates.png"
    assert main(["report", "--db", str(db), "--json", "--png", str(png)]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["schema"] == 1 and rep["success_rates"]["central"]["successes"] == 2
    assert set(rep["success_rates"]["top"]) == {"attempts", "successes", "rate", "lo", "hi"}
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["report", "--db", str(db)]) == 0
    assert "Failure reasons by stage (Table 2)" in capsys.readouterr().out


def test_report_on_a_missing_database_is_one_line(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "harvester.app.cli", "report", "--db", str(tmp_path / "none.db")],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        f"harvester: error: {tmp_path / 'none.db'}: no such attempt database"
    ]


def test_stage_obstacles_count_as_the_machine_records_them():
    from types import SimpleNamespace

    from harvester.app.report import stage_obstacles

    occupancy = np.zeros((4, 3, 3), dtype=bool)
    occupancy[3, 0, 0] = occupancy[3, 1, 1] = True  # layer 4: two blocks, centre included
    occupancy[2, 1, 1] = True  # the target's own column in layer 3: not an obstacle
    occupancy[1, 0, 2] = occupancy[2, 2, 0] = True  # outer blocks of layers 2 and 3
    occupancy[0, 1, 1] = True  # layer 1 centre (above the calyx): an obstacle
    record = SimpleNamespace(occupancy=occupancy.tolist(), stages={})
    assert stage_obstacles(record) == {"bottom": 2, "central": 2, "top": 1}
    # without a stored occupancy, the counts recorded with the stages
    stage = SimpleNamespace(obstacles=3)
    assert stage_obstacles(SimpleNamespace(occupancy=None, stages={"central": stage})) == {
        "bottom": 0, "central": 3, "top": 0}
