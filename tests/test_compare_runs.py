"""``benchmarks/compare_runs.py``: two evaluation runs side by side (paired picks per
scene, the two-proportion test per stage), on hand-made results.json files."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

BENCH = Path(__file__).resolve().parent.parent / "benchmarks"
spec = importlib.util.spec_from_file_location("_test_compare_runs", BENCH / "compare_runs.py")
compare_runs = importlib.util.module_from_spec(spec)
spec.loader.exec_module(compare_runs)


def _row(seed, success, bottom=0, damaged=0, t=5.0):
    stage = {"bottom": success} if bottom else {}
    return {"seed": seed, "success": success, "obstacles": {"bottom": bottom, "central": 0,
            "top": 0}, "stage_success": stage, "damaged": damaged,
            "manipulation_time_s": t}


def test_compare_two_runs(tmp_path, capsys):
    a = [_row(1, True), _row(1, False, bottom=1), _row(2, False, bottom=2, damaged=1)]
    b = [_row(1, True, t=7.0), _row(1, True, bottom=1, t=5.0), _row(2, False, bottom=1)]
    for name, rows in (("a", a), ("b", b)):
        (tmp_path / f"{name}.json").write_text(json.dumps({"attempts": {"paper": rows}}))
    assert compare_runs.main([str(tmp_path / "a.json"), str(tmp_path / "b.json")]) == 0
    out = capsys.readouterr().out
    assert "A: 1/3" in out and "B: 2/3" in out
    # scene 1: 1 -> 2, scene 2: 0 -> 0
    assert "paired: +0.50 picks per scene" in out and "1 scenes up, 0 down, of 2" in out
    assert "| bottom (attempts with obstacles there) | 0.0 % (0/2) | 50.0 % (1/2) |" in out
    # scene 2: 1 damaged -> 0
    assert "paired: -0.50 damaged berries per scene" in out and "0 scenes up, 1 down" in out
    assert "damage per attempt: A 0.33, B 0.00" in out
    assert "mean time of a success: A 5.0 s, B 6.0 s" in out
