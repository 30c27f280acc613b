"""Two arms on one row in simulation (issue #20, part 3): the row, its shared cuts, the
lockstep of the arms' controllers, the clearance check, a short two-arm harvest, and the
``--arms`` options of the command line."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import numpy as np
import pytest

from harvester.app.cli import main
from harvester.app.evaluation.arms import (
    RowJob,
    RowRun,
    figures,
    ratio_interval,
    run_row,
    time_ratio_cap,
)
from harvester.config import Config
from sim_drivers.row import Lockstep, RowLayout, SimRow, Track, clearance_report, row_scene
from sim_drivers.scene import generate_scene, shifted
from sim_drivers.version import describe, parameter_digest


def test_shifted_scene_moves_everything_along_the_row_only() -> None:
    scene = generate_scene(3, "murano")
    moved = shifted(scene, 0.6)
    for a, b in zip(scene.berries, moved.berries, strict=True):
        assert np.allclose(np.array(b.peduncle) - np.array(a.peduncle), [0.6, 0.0, 0.0])
    for a, b in zip(scene.leaves, moved.leaves, strict=True):
        assert np.allclose(np.subtract(b.centre, a.centre), [0.6, 0.0, 0.0])
    assert moved.bench == scene.bench and [b.id for b in moved.berries] == [
        b.id for b in scene.berries]


def test_the_row_is_longer_and_leaves_the_default_digest_alone() -> None:
    layout = RowLayout()
    scene = row_scene(5, "murano", layout)
    assert len({t.plant for t in scene.trusses}) == 7  # 4 plants for one arm's section
    xs = [b.centre[0] for b in scene.berries]
    assert min(xs) < -0.2 and max(xs) > layout.arm_spacing + 0.2
    assert describe()["digest"] == parameter_digest()  # the default, untouched
    assert parameter_digest(layout.params()) != parameter_digest()


def test_a_cut_in_one_arms_world_is_gone_from_the_others() -> None:
    row = SimRow(5, "murano", RowLayout(), [Config(), Config()])
    w0, w1 = (r.world for r in row.robots)
    bid = row.scene.ripe_berries[0].id
    assert w0.detach({bid}) == {bid}
    assert bid in w1.cut_ids and bid in w1.retired
    assert w1.remove({bid}) == set()  # already gone: nothing twice
    geom = int(w1.model.body_geomadr[w1.berry_body[bid]])
    assert w1.model.geom_contype[geom] == 0 and w1.model.geom_conaffinity[geom] == 0
    assert bid not in w0.retired  # the cutting world keeps its own falling berry


def test_lockstep_runs_one_thread_at_a_time_earliest_clock_first() -> None:
    clocks = [0.0, 0.0]
    order: list[tuple[int, float]] = []
    lock = Lockstep([lambda: clocks[0], lambda: clocks[1]])

    def job(k: int, step: float, n: int):
        def run():
            for _ in range(n):
                order.append((k, clocks[k]))
                clocks[k] += step
                lock.step_done(k)
            return k
        return run

    assert lock.run([job(0, 0.3, 4), job(1, 0.5, 3)]) == [0, 1]
    times = [t for _, t in order]
    assert times == sorted(times)  # every action happens in simulated-time order
    assert order[:4] == [(0, 0.0), (1, 0.0), (0, 0.3), (1, 0.5)]


def test_lockstep_hands_a_failure_to_the_caller() -> None:
    lock = Lockstep([lambda: 0.0, lambda: 0.0])

    def bad():
        raise RuntimeError("arm 1 broke")

    with pytest.raises(RuntimeError, match="arm 1 broke"):
        lock.run([lambda: 1, bad])


def test_clearance_report_counts_control_cycles_closer_than_the_clearance() -> None:
    a, b = Track(), Track()
    for t in np.arange(0.0, 1.0001, 0.1):
        a.times.append(float(t))
        a.tool.append((float(t) * 0.5, 0.45, 0.3))  # 0 -> 0.5
        a.elbow.append((0.0, 0.3))
        b.times.append(float(t))
        b.tool.append((1.0 - float(t) * 0.3, 0.45, 0.3))  # 1.0 -> 0.7
        b.elbow.append((1.0, 0.3))
    # the gap 1.0 - 0.8 t is below 0.5 from t = 0.625 on: grid points 0.7, 0.8, 0.9, 1.0
    rep = clearance_report([a, b], clearance=0.5, period=0.1)
    assert (rep.cycles, rep.violations, rep.spells) == (11, 4, 1)
    assert rep.min_row_distance == pytest.approx(0.2)
    assert rep.min_elbow_distance == pytest.approx(1.0)
    assert clearance_report([a], 0.5, 0.1).violations == 0


def test_two_arms_harvest_a_short_row_both_pick_and_keep_the_clearance() -> None:
    config = Config()
    config = dataclasses.replace(config,
                                 harvest=dataclasses.replace(config.harvest, max_attempts=3))
    run = run_row(RowJob("malling_centenary", 5, "paper", 2, config))
    assert run.clearance is not None
    assert run.clearance["violations"] == 0
    assert run.clearance["min_row_distance"] >= 0.25
    assert run.clearance["cycles"] >= run.section_time_s * 250 - 1
    assert all(p >= 1 for p in run.arm_picks)  # both arms pick
    assert run.cut >= run.picks
    assert run.section_time_s == pytest.approx(max(run.arm_times_s))


@pytest.mark.parametrize("args, message", [
    (["evaluate", "--arms", "3"], "--arms: expected an integer 1..2, got 3"),
    (["evaluate", "--arms", "0"], "--arms: expected an integer 1..2, got 0"),
    (["evaluate", "--arms", "2", "--validate"], "it takes no --arms"),
    (["evaluate", "--arms", "2", "--policy", "paper", "--policy", "none"],
     "give --policy once"),
    (["sim", "show", "--arms", "5"], "--arms: expected an integer 1..2, got 5"),
    (["evaluate", "--arms", "2", "--arm-spacing", "0"],
     "--arm-spacing: expected a finite number > 0 and <= 2, got 0.0"),
    (["evaluate", "--arms", "2", "--arm-spacing", "1e300"],
     "--arm-spacing: expected a finite number > 0 and <= 2, got 1e+300"),
    (["evaluate", "--arms", "2", "--arm-spacing", "nan"], "--arm-spacing: expected a finite"),
    (["evaluate", "--arms", "2", "--clearance", "-0.1"],
     "--clearance: expected a finite number >= 0 and <= 2, got -0.1"),
    (["evaluate", "--arm-spacing", "0.45"], "--arm-spacing and --clearance go with --arms 2"),
    (["evaluate", "--clearance", "0.2", "--validate"], "go with --arms 2"),
])
def test_bad_arms_arguments_are_one_line_and_exit_2(capsys, args, message) -> None:
    assert main(args) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and message in lines[0]
    assert captured.out == ""


def test_arms_not_a_number_is_argparse_exit_2() -> None:
    proc = subprocess.run([sys.executable, "-m", "harvester.app.cli", "evaluate", "--arms",
                           "two"], capture_output=True, text=True)
    assert proc.returncode == 2 and proc.stdout == ""
    assert "--arms: invalid int value: 'two'" in proc.stderr


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_two_arms_over_zenoh_sessions_give_the_same_harvest_as_in_process() -> None:
    pytest.importorskip("zenoh")
    config = Config()
    config = dataclasses.replace(config,
                                 harvest=dataclasses.replace(config.harvest, max_attempts=2))
    job = RowJob("malling_centenary", 8, "paper", 2, config)
    here = run_row(job)
    wire = run_row(dataclasses.replace(job, transport="zenoh", zenoh_port=_free_port()))
    assert wire == here  # the same messages, the same deterministic harvest
    assert wire.clearance["violations"] == 0


def _evaluate_row_8(tmp_path, attempts: int, *extra: str) -> dict:
    """``harvester evaluate --arms 2`` on malling_centenary seed 8 (``attempts`` per
    harvest, ``extra`` options); its ``results.json``."""
    import json

    cfg = tmp_path / "short.toml"
    cfg.write_text(f"[harvest]\nmax_attempts = {attempts}\n")
    out = tmp_path / "out"
    assert main(["--config", str(cfg), "evaluate", "--arms", "2", "--scenes", "1",
                 "--first-seed", "8", "--cultivar", "malling_centenary", "--workers", "1",
                 *extra, "--out", str(out)]) == 0
    return json.loads((out / "results.json").read_text())


def test_evaluate_arms_2_prints_the_comparison_and_writes_results_json(tmp_path, capsys):
    data = _evaluate_row_8(tmp_path, 2)
    text = capsys.readouterr().out
    assert "One arm vs two on 1 seeded malling_centenary rows (seeds 8..8" in text
    assert "two arms / one arm:" in text and "clearance violations: 0 in" in text
    assert data["kind"] == "arms" and data["seeds"] == [8]
    assert data["simulator"]["digest"] == describe()["digest"]
    assert data["simulator"]["row_digest"] == parameter_digest(RowLayout().params())
    f = data["figures"]
    assert f["clearance_violations"] == 0 and f["control_cycles_checked"] > 0
    one, two = f["arms1"], f["arms2"]
    assert one["picks_per_minute"] == pytest.approx(60 * one["picks"] / one["section_time_s"])
    if one["picks"]:
        assert f["ratio"] == pytest.approx(two["picks_per_minute"] / one["picks_per_minute"])
    else:
        assert f["ratio"] is None
    assert f["time_ratio"] == pytest.approx(one["section_time_s"] / two["section_time_s"])
    assert [r["arms"] for r in data["rows"]["1"]] == [1]
    assert data["rows"]["2"][0]["clearance"]["violations"] == 0


def test_evaluate_arms_2_takes_the_bases_spacing_and_the_clearance(tmp_path, capsys):
    data = _evaluate_row_8(tmp_path, 1, "--arm-spacing", "0.45", "--clearance", "0.3")
    assert "bases 0.45 m apart, clearance 0.30 m along the row" in capsys.readouterr().out
    assert data["simulator"]["arm_spacing"] == 0.45 and data["clearance"] == 0.3
    assert data["simulator"]["row_digest"] == parameter_digest(RowLayout(2, 0.45).params())
    assert data["simulator"]["row_digest"] != parameter_digest(RowLayout().params())


def _row(seed: int, arms: int, picks: int, time: float, halves: list[float]) -> RowRun:
    return RowRun(seed=seed, arms=arms, picks=picks, attempts=10, section_time_s=time,
                  arm_times_s=halves, arm_picks=[picks, 0], arm_attempts=[5, 5], cut=picks,
                  clearance=None, hand_overs=0, waited_s=0.0)


def test_the_ratio_has_a_paired_row_interval_and_the_halves_cap_the_time() -> None:
    one = [_row(1, 1, 4, 100.0, [60.0, 40.0]), _row(2, 1, 2, 80.0, [20.0, 60.0])]
    two = [_row(1, 2, 4, 60.0, [60.0, 40.0]), _row(2, 2, 2, 60.0, [20.0, 60.0])]
    runs = {1: one, 2: two}
    # each row's longer half: 60 + 60 s of one arm's 180 s
    assert time_ratio_cap(one) == pytest.approx(1.5)
    # resampled rows: row 1 twice (ratio 5/3), row 2 twice (4/3), one of each (3/2)
    assert ratio_interval(runs) == pytest.approx((4 / 3, 5 / 3))
    f = figures(runs)
    assert f["ratio"] == pytest.approx(1.5)
    assert f["ratio_ci95"] == pytest.approx((4 / 3, 5 / 3)) and f["time_ratio_cap"] == 1.5
    # the same row three times: no spread; one row, or no pick at all: no interval
    assert ratio_interval({1: [one[0]] * 3, 2: [two[0]] * 3}) == pytest.approx((5 / 3, 5 / 3))
    assert ratio_interval({1: one[:1], 2: two[:1]}) is None
    none = [_row(k, 1, 0, 50.0, [25.0, 25.0]) for k in (1, 2)]
    assert ratio_interval({1: none, 2: two}) is None
    assert time_ratio_cap([]) is None
