"""``harvester evaluate``: the paper's comparison in simulation."""

from __future__ import annotations

import dataclasses
import json

import pytest

from harvester.app.cli import main
from harvester.app.evaluation.harvest import (
    AttemptResult,
    aggregate,
    format_comparison,
    run_evaluation,
    to_json,
)
from harvester.config import Config


def _attempt(success: bool, obstacles: dict[str, int], stage_success: dict[str, bool],
             t: float, reason: str | None = None, stage: str | None = None,
             damaged: int = 0, where: dict[str, int] | None = None) -> AttemptResult:
    return AttemptResult(seed=1, policy="paper", success=success, failure_reason=reason,
                         failure_stage=stage, obstacles=obstacles, stage_success=stage_success,
                         manipulation_time_s=t, damaged=damaged, damage_where=where or {})


def test_aggregate_follows_the_papers_counting() -> None:
    ok = {"bottom": True, "central": True, "top": True}
    attempts = [
        _attempt(True, {"bottom": 2, "central": 0, "top": 1}, ok, 10.0),
        _attempt(True, {"bottom": 0, "central": 0, "top": 0}, ok, 6.0, damaged=1,
                 where={"retreat: moving": 1}),
        _attempt(False, {"bottom": 1, "central": 3, "top": 2},
                 {"bottom": True, "central": False}, 5.0, "obstacle_captured", "central"),
        _attempt(False, {"bottom": 0, "central": 1, "top": 4},
                 {"bottom": True, "central": True, "top": False}, 9.0,
                 "fingers_not_closed", "top", damaged=2,
                 where={"separate.drag: before its first motion": 1, "retreat: moving": 1}),
    ]
    f = aggregate(attempts)
    assert (f["attempts"], f["successes"], f["success_rate"]) == (4, 2, 0.5)
    # a stage counts only the attempts with obstacles in it that reached it: the central
    # failure (top obstacles 2) has no top result and is not a top failure
    assert f["stages"]["bottom"] == {"attempts": 2, "successes": 2, "success_rate": 1.0}
    assert f["stages"]["central"] == {"attempts": 2, "successes": 1, "success_rate": 0.5}
    assert f["stages"]["top"] == {"attempts": 2, "successes": 1, "success_rate": 0.5}
    assert f["mean_obstacles"]["success"] == {"bottom": 1.0, "central": 0.0, "top": 0.5,
                                              "whole": 1.5}
    assert f["mean_obstacles"]["failure"] == {"bottom": 0.5, "central": 2.0, "top": 3.0,
                                              "whole": 5.5}
    assert f["mean_manipulation_time_s"] == {"success": 8.0, "failure": 7.0}
    assert f["failure_reasons"] == {"central": {"obstacle_captured": 1},
                                    "top": {"fingers_not_closed": 1}}
    assert f["damaged_per_attempt"] == 0.75
    assert f["damage_where"] == {"retreat: moving": 2,
                                 "separate.drag: before its first motion": 1}
    text = format_comparison("murano", [1, 2], {"paper": f, "none": f})
    assert "simulation results" in text and "45.6 %" in text and "22.2 %" in text
    assert ("| whole-process success | 50.0 % (2/4; 15.0-85.0 %) | 45.6 % "
            "| 50.0 % (2/4; 15.0-85.0 %) | 22.2 % |") in text
    assert "| top success (attempts with obstacles there) | 50.0 % (1/2; 9.5-90.5 %) |" in text
    assert "  paper:    2 (0.50 per attempt) retreat: moving" in text


def test_results_json_keeps_the_scored_fields_only() -> None:
    a = dataclasses.replace(_attempt(True, {"bottom": 0, "central": 0, "top": 0}, {}, 1.0),
                            record=object(), image=object())
    saved = a.saved()
    assert "record" not in saved and "image" not in saved
    assert saved == {f.name: getattr(a, f.name) for f in dataclasses.fields(a)
                     if f.name not in ("record", "image")}
    assert a == dataclasses.replace(a, record=None, image=None)  # not part of the score


@pytest.mark.slow
def test_evaluate_on_a_few_scenes_matches_the_records(tmp_path, capsys) -> None:
    config = Config()
    config = dataclasses.replace(
        config, harvest=dataclasses.replace(config.harvest, max_attempts=2)
    )
    attempts = run_evaluation("malling_centenary", [1, 2], ["paper", "none"], config, workers=2)
    for policy, rows in attempts.items():
        assert {a.seed for a in rows} <= {1, 2} and all(a.policy == policy for a in rows)
        assert 1 <= len(rows) <= 4
        f = aggregate(rows)
        assert f["successes"] == sum(a.success for a in rows)
        for stage in ("bottom", "central", "top"):  # with obstacles there, and reached
            with_obs = [a for a in rows if a.obstacles[stage] > 0 and stage in a.stage_success]
            assert f["stages"][stage]["attempts"] == len(with_obs)
        failed = [a for a in rows if not a.success]
        assert sum(sum(r.values()) for r in f["failure_reasons"].values()) == len(failed)
        assert all(sum(a.damage_where.values()) == a.damaged for a in rows)
        assert sum(f["damage_where"].values()) == sum(a.damaged for a in rows)
    data = to_json("malling_centenary", [1, 2], config, attempts)
    assert data["seeds"] == [1, 2] and "max_attempts = 2" in data["config"]
    json.dumps(data)  # serialisable as written by --out
    # the command prints the same comparison and writes the same figures
    (tmp_path / "c.toml").write_text("[harvest]\nmax_attempts = 2\n")
    rc = main(["evaluate", "--config", str(tmp_path / "c.toml"), "--cultivar",
               "malling_centenary", "--scenes", "2", "--workers", "2", "--out",
               str(tmp_path / "out")])
    assert rc == 0
    printed = capsys.readouterr().out
    saved = json.loads((tmp_path / "out" / "results.json").read_text())
    for policy in ("paper", "none"):
        assert saved["figures"][policy] == json.loads(json.dumps(aggregate(attempts[policy])))
    assert "whole-process success" in printed and "simulation results" in printed
    assert (tmp_path / "out" / "comparison.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert all("image" not in a and "record" not in a
               for rows in saved["attempts"].values() for a in rows)
    page = (tmp_path / "out" / "index.html").read_text()
    assert page.startswith("<!DOCTYPE html>") and "id='table2'" in page
    assert "http" not in page
    pictures = sorted(p.name for p in (tmp_path / "out" / "attempts").iterdir())
    assert all(f"attempts/{name}" in page for name in pictures)
    # --no-page: the same results, no page and no pictures
    rc = main(["evaluate", "--config", str(tmp_path / "c.toml"), "--cultivar",
               "malling_centenary", "--scenes", "2", "--workers", "2", "--out",
               str(tmp_path / "bare"), "--no-page"])
    assert rc == 0
    assert json.loads((tmp_path / "bare" / "results.json").read_text())["figures"] == \
        saved["figures"]
    assert (tmp_path / "bare" / "comparison.png").exists()
    assert not (tmp_path / "bare" / "index.html").exists()
    assert not (tmp_path / "bare" / "attempts").exists()


@pytest.mark.slow
def test_a_neighbour_cut_with_the_target_is_graded_a_failure_in_simulation() -> None:
    """Murano seed 23 (simulator version 3), no separation, the controller of the
    calibration (fingers closing 20 mm above the target): one attempt cuts a body that
    came into the cup with the target. The controller records a success; the evaluation
    grades it as the field's observers would (harvester/app/evaluation/grading.py)."""
    from harvester.app.evaluation.validation import field_controller
    from harvester.records import Outcome

    rows = run_evaluation("murano", [23], ["none"], field_controller(Config()))["none"]
    regraded = [a for a in rows if a.record is not None and a.record.outcome is Outcome.SUCCESS
                and not a.success]
    assert [(a.failure_reason, a.failure_stage) for a in regraded] == [("obstacle_cut", "top")]
    assert regraded[0].stage_success == {"bottom": True, "central": True, "top": False}
    # the body cut off with the target is damage, and says where
    assert regraded[0].damage_where.get("cut with the target") == 1
    # every damaged berry is somewhere
    assert all(sum(a.damage_where.values()) == a.damaged for a in rows)
    assert all(a.success == (a.record is not None and a.record.outcome is Outcome.SUCCESS)
               for a in rows if a not in regraded)


@pytest.mark.parametrize("args", [
    ["evaluate", "--no-page"],
    ["evaluate", "--no-page", "--validate", "--out", "x"],
    ["evaluate", "--no-page", "--arms", "2", "--out", "x"],
])
def test_no_page_without_a_page_to_leave_out_is_one_line_and_exit_2(capsys, args) -> None:
    assert main(args) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert lines == [lines[0]] and "--no-page goes with --out" in lines[0]
    assert captured.out == ""


@pytest.mark.slow
def test_a_neighbour_caught_in_the_cup_is_let_go_at_the_cut_not_pulled_down() -> None:
    """Murano seed 7 (simulator version 5), layer 1's fitted threshold: going straight down
    after the cut pulls neighbours caught in the closed cup with the target down with it
    (damaged in the retreat); opening the fingers at the cut first, once the berry is in
    the store (``harvest.release_before_descent``), lets them go."""
    import dataclasses

    base = Config()
    config = dataclasses.replace(
        base, roi=dataclasses.replace(base.roi, thresholds=(7, 100, 100, 300)))

    def run(mode: str) -> list:
        c = dataclasses.replace(config, harvest=dataclasses.replace(
            config.harvest, release_before_descent=mode))
        return run_evaluation("murano", [7], ["paper"], c)["paper"]

    straight = run("never")
    released = run("when_obstacles")
    assert sum(a.damage_where.get("retreat: moving", 0) for a in straight) == 4
    assert sum(a.damage_where.get("retreat: moving", 0) for a in released) == 0
    assert sum(a.success for a in released) == sum(a.success for a in straight) == 6
    assert sum(a.damaged for a in released) < sum(a.damaged for a in straight)
