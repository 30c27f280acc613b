"""``harvester evaluate --validate``: the simulator against the paper's field figures, on a
fixed hand-made set of attempts with exact expected values."""

from __future__ import annotations

import dataclasses
import json

import pytest

from harvester.app.cli import build_parser, main
from harvester.app.evaluation import field, harvest, validation
from harvester.app.evaluation.harvest import AttemptResult
from harvester.app.evaluation.validation import format_validation, to_json, validate
from harvester.app.stats import wilson
from harvester.config import Config
from sim_drivers.version import describe

SIM = {"version": 7, "digest": "0123456789abcdef"}


def _a(obstacles: tuple[int, int, int], stages: dict[str, bool], success: bool,
       t: float, policy: str = "none") -> AttemptResult:
    return AttemptResult(
        seed=10001, policy=policy, success=success,
        failure_reason=None if success else "obstacle_captured",
        failure_stage=None if success else next((s for s, ok in stages.items() if not ok),
                                                "whole"),
        obstacles=dict(zip(("bottom", "central", "top"), obstacles, strict=True)),
        stage_success=stages, manipulation_time_s=t, damaged=0)


ALL = {"bottom": True, "central": True, "top": True}


def murano_none(first_succeeds: bool = True) -> list[AttemptResult]:
    """Five attempts with obstacles (one success) and one without (a success the paper
    would not have counted)."""
    first = ALL if first_succeeds else {**ALL, "top": False}
    return [
        _a((2, 2, 2), first, first_succeeds, 6.0),
        _a((1, 2, 1), {"bottom": True, "central": False}, False, 4.0),
        _a((3, 0, 2), ALL | {"top": False}, False, 5.0),
        _a((4, 0, 0), {"bottom": False}, False, 2.0),
        _a((2, 0, 0), ALL | {"top": False}, False, 3.0),
        _a((0, 0, 0), ALL, True, 3.0),
    ]


def murano_paper() -> list[AttemptResult]:
    return [
        _a((1, 1, 1), ALL | {"top": False}, False, 7.0, "paper"),
        _a((0, 1, 1), ALL | {"top": False}, False, 6.0, "paper"),
        _a((1, 0, 0), ALL, True, 8.0, "paper"),
    ]


def malling_paper() -> list[AttemptResult]:
    return [_a((1, 0, 0), ALL, True, 5.0, "paper"), _a((0, 0, 0), ALL, False, 1.0, "paper")]


def attempts(first_succeeds: bool = True) -> dict[tuple[str, str], list[AttemptResult]]:
    return {("murano", "none"): murano_none(first_succeeds), ("murano", "paper"): murano_paper(),
            ("malling_centenary", "none"): [], ("malling_centenary", "paper"): malling_paper()}


def rows_of(report: validation.ValidationReport) -> dict[tuple[str, str, str], object]:
    return {(r.cultivar, r.policy, r.figure): r for r in report.rows}


def pct(k: int, n: int) -> tuple[float, float]:
    lo, hi = wilson(k, n)
    return 100 * lo, 100 * hi


def test_field_figures_are_the_papers() -> None:
    assert field.PAPER_FIGURES is harvest.PAPER_FIGURES
    assert field.FIELD_ATTEMPTS == 100
    none = field.field_figures("murano", "none")
    assert (none["success_whole"], none["success_central"], none["success_top"]) == (
        22.2, 52.8, 42.3)
    assert "success_bottom" not in none  # only a bar in Fig. 12
    assert (none["obstacles_whole_failure"], none["obstacles_whole_success"]) == (4.8, 5.9)
    assert none["manipulation_time_s_failure"] == 5.3
    paper = field.field_figures("murano", "paper")
    assert (paper["success_central"], paper["success_top"], paper["success_whole"]) == (
        70.0, 75.5, 45.6)
    assert paper["obstacles_bottom_failure"] == 4.2 and paper["obstacles_top_success"] == 2.6
    england = field.field_figures("malling_centenary", "paper")
    assert england["success_whole"] == 65.1 and england["obstacles_whole_success"] == 8.0
    assert [k for k in england if k.startswith("success_")] == ["success_whole"]
    assert field.field_figures("malling_centenary", "none") == {}
    assert field.TABLE1[("murano", "none")].setting == "Norway test without separation"
    assert set(field.CALIBRATION_TOLERANCES) <= set(none)
    assert field.CALIBRATION_TOLERANCES == {
        "success_whole": 6.0, "success_central": 10.0, "success_top": 10.0,
        "obstacles_whole_failure": 1.5, "obstacles_whole_success": 1.5}


def test_simulated_figures_count_the_attempts_with_obstacles() -> None:
    sim = validation.sim_figures(murano_none())
    m = validation.Measured
    assert sim["success_whole"] == m(20.0, 5, 1)  # the attempt without obstacles left out
    assert sim["success_bottom"] == m(80.0, 5, 4)
    assert sim["success_central"] == m(50.0, 2, 1)
    # a stage never reached (central failed first) has no result there, as in aggregate
    assert sim["success_top"] == m(50.0, 2, 1)
    assert sim["obstacles_top_failure"] == m(2.0, 1)
    assert sim["obstacles_whole_failure"] == m(3.75, 4)
    assert sim["obstacles_whole_success"] == m(6.0, 1)
    assert sim["obstacles_bottom_failure"] == m(4.0, 1)
    assert sim["obstacles_bottom_success"] == m(2.0, 4)
    assert sim["obstacles_central_failure"] == m(2.0, 1)
    assert sim["obstacles_top_success"] == m(2.0, 1)
    assert sim["manipulation_time_s_failure"] == m(3.5, 4)
    assert sim["manipulation_time_s_success"] == m(6.0, 1)
    assert validation.sim_figures([])["success_whole"] == m(None, 0, 0)


def test_validation_rows_tolerances_and_intervals() -> None:
    report = validate(attempts(), range(10001, 10003), SIM)
    rows = rows_of(report)
    assert len(report.rows) == 13 + 13 + 11  # malling/none: no field figures
    whole = rows[("murano", "none", "success_whole")]
    assert (whole.field, whole.sim, whole.k, whole.n) == (22.2, 20.0, 1, 5)
    assert whole.interval == pytest.approx(pct(1, 5), abs=1e-12)
    assert (whole.tolerance, whole.holds, whole.field_in_interval) == (6.0, True, None)
    top = rows[("murano", "none", "success_top")]
    assert (top.sim, top.k, top.n, top.tolerance, top.holds) == (50.0, 1, 2, 10.0, True)
    obs = rows[("murano", "none", "obstacles_whole_failure")]
    assert (obs.field, obs.sim, obs.k, obs.n, obs.interval) == (4.8, 3.75, None, 4, None)
    assert (obs.tolerance, obs.holds) == (1.5, True)
    bottom = rows[("murano", "none", "obstacles_bottom_failure")]
    assert (bottom.tolerance, bottom.holds) == (None, None)  # not a calibration target
    assert report.calibration_holds and report.failing == ()
    # predictions: the field rate inside the simulated 95 % interval, or not
    p = rows[("murano", "paper", "success_whole")]
    assert (p.sim, p.k, p.n, p.tolerance, p.holds) == (pytest.approx(100 / 3), 1, 3, None, None)
    assert p.interval == pytest.approx(pct(1, 3)) and p.field_in_interval is True
    t = rows[("murano", "paper", "success_top")]
    assert (t.k, t.n, t.interval[0], t.field_in_interval) == (0, 2, 0.0, False)
    assert t.interval[1] == pytest.approx(100 * wilson(0, 2)[1])
    c = rows[("murano", "paper", "success_central")]
    assert (c.k, c.n, c.interval[1], c.field_in_interval) == (2, 2, 100.0, True)
    e = rows[("malling_centenary", "paper", "success_whole")]
    assert (e.sim, e.k, e.n, e.field_in_interval) == (100.0, 1, 1, True)
    assert rows[("malling_centenary", "paper", "obstacles_whole_failure")].sim is None
    counts = {(c.cultivar, c.policy): (c.attempts, c.with_obstacles) for c in report.counts}
    assert counts == {("murano", "none"): (6, 5), ("murano", "paper"): (3, 3),
                      ("malling_centenary", "none"): (0, 0),
                      ("malling_centenary", "paper"): (2, 1)}
    assert report.seeds == (10001, 10002) and report.simulator == SIM


def test_tolerances_that_do_not_hold_are_named() -> None:
    report = validate(attempts(first_succeeds=False), [10001], SIM)
    rows = rows_of(report)
    assert rows[("murano", "none", "success_whole")].sim == 0.0
    assert rows[("murano", "none", "obstacles_whole_success")].sim is None  # no success
    assert rows[("murano", "none", "obstacles_whole_failure")].sim == 4.2  # 21 / 5
    assert not report.calibration_holds
    assert report.failing == ("murano/none success_whole", "murano/none success_top",
                              "murano/none obstacles_whole_success")
    text = format_validation(report)
    assert text.splitlines()[-1] == ("Verdict: calibration tolerances do not hold: murano/none "
                                     "success_whole, murano/none success_top, murano/none "
                                     "obstacles_whole_success.")
    # without the calibration setting nothing can hold
    missing = validate({("murano", "paper"): murano_paper()}, [10001], SIM)
    assert not missing.calibration_holds and len(missing.failing) == 5


def test_a_value_on_the_tolerance_edge_holds() -> None:
    row = validation.compare("murano", "none", "success_whole", 22.2,
                             validation.Measured(16.2, 500, 81))
    assert row.holds is True
    row = validation.compare("murano", "none", "success_whole", 22.2,
                             validation.Measured(16.0, 25, 4))
    assert row.holds is False


def test_the_table_names_the_simulator_the_subset_and_the_verdict() -> None:
    report = validate(attempts(), [10001, 10002], SIM)
    text = format_validation(report)
    assert "simulator (version 7, parameters 0123456789abcdef)" in text
    assert "murano/none n=5 of 6" in text and "at least one obstacle" in text
    assert "seeds 10001..10002; attempts graded from the ground truth" in text
    assert "not fresh" not in text
    assert ("| murano | none | success_whole | 22.2 % | 20.0 % | 1/5 | "
            f"{pct(1, 5)[0]:.1f}-{pct(1, 5)[1]:.1f} % | ±6 | yes | - |") in text
    assert "| murano | paper | success_top | 75.5 % | 0.0 % | 0/2 | 0.0-" in text
    assert "| murano | none | obstacles_whole_failure | 4.8 | 3.8 | n=4 | - | ±1.5 | yes | - |" \
        in text
    assert "| manipulation_time_s_success | 4.8 s | 6.0 s | n=1 |" in text
    assert text.splitlines()[-1] == "Verdict: calibration tolerances hold."
    assert "not fresh" in format_validation(validate(attempts(), [5], SIM))
    real = format_validation(validate(attempts(), [10001]))
    sim = describe()
    assert f"version {sim['version']}, parameters {sim['digest']}" in real


def test_json_keeps_every_row() -> None:
    data = json.loads(json.dumps(to_json(validate(attempts(first_succeeds=False), [10001],
                                                  SIM))))
    assert data["simulator"] == SIM and data["seeds"] == [10001]
    assert data["calibration_holds"] is False and len(data["failing"]) == 3
    assert data["verdict"].startswith("calibration tolerances do not hold: ")
    assert len(data["rows"]) == 37 and data["field_attempts"] == 100
    row = next(r for r in data["rows"] if r["figure"] == "success_whole"
               and r["policy"] == "none")
    assert (row["k"], row["n"], row["holds"], row["interval"][0]) == (0, 5, False, 0.0)


@pytest.mark.parametrize("extra", [["--policy", "paper"], ["--cultivar", "murano"]])
def test_validate_takes_no_cultivar_or_policy(capsys, extra) -> None:
    assert main(["evaluate", "--validate", *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["harvester: error: --validate runs every cultivar and policy: it takes no "
                   "--cultivar or --policy"]


def test_help_names_the_fresh_seeds_and_the_exit_status() -> None:
    sub = build_parser()._subparsers._group_actions[0].choices["evaluate"]
    text = " ".join(sub.format_help().split())
    assert f"default {validation.VALIDATION_FIRST_SEED}: fresh seeds" in text
    assert f"seeds below {validation.CALIBRATION_SEEDS_BELOW}" in text
    assert "Exit status 0 when murano/none is within its calibration tolerances, 1" in text
    args = build_parser().parse_args(["evaluate"])
    assert (args.cultivar, args.first_seed, args.scenes, args.validate) == (
        None, None, None, False)


@pytest.mark.parametrize("holds", [True, False])
def test_validate_command_on_fixed_attempts(tmp_path, capsys, monkeypatch, holds) -> None:
    """The command's wiring, with the simulator replaced by the hand-made attempts."""
    fixed = attempts(first_succeeds=holds)
    seen = []

    def fake(cultivar, seeds, policies, config, workers=1, progress=None, log_dir=None):
        seen.append((cultivar, list(seeds), list(policies)))
        # the simulator is checked with the controller it was calibrated with
        assert config.harvest.presence_check == "always"
        assert config.separation.swallow_rise == validation.FIELD_SWALLOW_RISE == 0.020
        assert config.separation.drag_opening == validation.FIELD_DRAG_OPENING == 0.3
        return {p: fixed[(cultivar, p)] for p in policies}

    monkeypatch.setattr(harvest, "run_evaluation", fake)
    rc = main(["evaluate", "--validate", "--scenes", "2", "--workers", "1",
               "--out", str(tmp_path)])
    assert rc == (0 if holds else 1)
    assert seen == [("murano", [10001, 10002], ["none", "paper"]),
                    ("malling_centenary", [10001, 10002], ["none", "paper"])]
    printed = capsys.readouterr().out
    expected = format_validation(validate(fixed, [10001, 10002]))
    assert printed.strip() == expected
    assert (tmp_path / "validation.md").read_text().strip() == expected
    data = json.loads((tmp_path / "validation.json").read_text())
    assert data["calibration_holds"] is holds and data["seeds"] == [10001, 10002]
    for cultivar in ("murano", "malling_centenary"):
        saved = json.loads((tmp_path / cultivar / "results.json").read_text())
        assert saved["cultivar"] == cultivar and set(saved["attempts"]) == {"none", "paper"}
        assert (tmp_path / cultivar / "comparison.png").read_bytes()[:4] == b"\x89PNG"


def test_the_field_controller_changes_only_the_presence_check_and_the_fingers():
    base = Config()
    got = validation.field_controller(base)
    assert got.harvest == dataclasses.replace(base.harvest, presence_check="always",
                                              rise_on_the_way=False,
                                              release_before_descent="never")
    assert got.separation == dataclasses.replace(base.separation, swallow_rise=0.020,
                                                 drag_opening=0.3)
    assert dataclasses.replace(got, harvest=base.harvest, separation=base.separation) == base
    assert base.harvest.presence_check == "when_visible"  # the defaults are not that
    assert base.harvest.release_before_descent == "when_obstacles"


@pytest.mark.slow
def test_validate_on_one_scene_per_setting(tmp_path, capsys) -> None:
    (tmp_path / "c.toml").write_text("[harvest]\nmax_attempts = 2\n")
    rc = main(["evaluate", "--config", str(tmp_path / "c.toml"), "--validate", "--scenes",
               "1", "--workers", "2", "--out", str(tmp_path / "out")])
    assert rc in (0, 1)
    printed = capsys.readouterr().out
    data = json.loads((tmp_path / "out" / "validation.json").read_text())
    assert data["seeds"] == [10001] and data["calibration_holds"] is (rc == 0)
    assert data["simulator"] == describe() and data["verdict"] in printed
    settings = {(c["cultivar"], c["policy"]) for c in data["counts"]}
    assert settings == {(c, p) for c in ("murano", "malling_centenary")
                        for p in ("none", "paper")}
    saved = json.loads((tmp_path / "out" / "murano" / "results.json").read_text())
    assert saved["seeds"] == [10001] and "max_attempts = 2" in saved["config"]
