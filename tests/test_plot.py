"""`harvester plot attempt ID`: occupied RoI blocks and the 3D gripper path of one
attempt, from the stored plan waypoints (the paper's Fig. 11 (a-7))."""

from __future__ import annotations

import dataclasses
import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from harvester.app.cli import main
from harvester.perception.roi import block_bounds, count_blocks, layer_from_blocks
from harvester.planning.separation import plan_separation
from harvester.records import AttemptStore, FailureReason, Outcome
from states.align import plan_record

ROOT = Path(__file__).resolve().parents[1]
LO, HI = np.array([0.0, 0.40, 0.30]), np.array([0.03, 0.43, 0.34])


def test_block_bounds_follow_the_design():
    b = block_bounds(LO, HI)
    assert b.shape == (4, 3, 3, 2, 3)
    # Column L of row F in layer 4: x in [x0 - w, x0), y in [y0 - d, y0), z in [z0 - 2h, z0).
    assert np.allclose(b[3, 0, 0], [[-0.03, 0.37, 0.22], [0.0, 0.40, 0.30]])
    # Layer 1's central block starts 0.2 h above the box (the calyx blank).
    assert np.allclose(b[0, 1, 1], [[0.0, 0.40, 0.348], [0.03, 0.43, 0.38]])
    assert np.allclose(b[1, 1, 1, :, 2], [0.32, 0.34]) and np.allclose(
        b[2, 1, 1, :, 2], [0.30, 0.32]
    )
    # A point at each block's centre is counted in that very block by the RoI counter.
    centres = b.mean(axis=3).reshape(-1, 3)
    assert np.array_equal(count_blocks(centres, LO, HI), np.ones((4, 3, 3), dtype=np.int64))


@pytest.fixture
def db(tmp_path):
    layers = [
        frozenset({"C_C", "L_C", "L_F", "C_F"}),
        frozenset(),
        frozenset({"R_C"}),
        frozenset({"L_R", "C_R", "R_R"}),
    ]  # Fig. 11(a) above, Fig. 4(a) below
    occupancy = np.stack([layer_from_blocks(x) for x in layers])
    plan = plan_separation(layers, LO, HI)
    path = tmp_path / "h.db"
    with AttemptStore(path) as store:
        run = store.start_run("sim:murano:1", "paper")
        a = store.start_attempt(run, 0, {"centre": (LO + HI) / 2, "box": [LO, HI]}, occupancy)
        store.set_plan(a, plan_record(plan))
        store.finish_attempt(a, Outcome.SUCCESS, manipulation_time_s=6.0)
        b = store.start_attempt(run, 1, {"centre": (LO + HI) / 2, "box": [LO, HI]}, occupancy)
        store.finish_attempt(b, Outcome.FAILURE, FailureReason.TARGET_MOVED, "before", 1.0)
    return path


def _png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", data[16:24])


def test_plot_attempt_writes_the_picture(db, tmp_path, capsys):
    out = tmp_path / "a1.png"
    assert main(["plot", "attempt", "1", "--db", str(db), "--out", str(out)]) == 0
    assert capsys.readouterr().out.strip() == str(out)
    assert _png_size(out) == (1100, 520)
    # An attempt that ended before alignment has no plan: the blocks only, with a note.
    out2 = tmp_path / "a2.png"
    assert main(["plot", "attempt", "2", "--db", str(db), "--out", str(out2)]) == 0
    assert "no stored plan" in capsys.readouterr().err
    assert _png_size(out2) == (1100, 520)


def test_attempt_png_is_the_same_picture_in_memory(db, tmp_path):
    from harvester.app.plot import PlotError, attempt_png, load_attempt

    record = load_attempt(db, 1)
    data = attempt_png(record)
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and struct.unpack(">II", data[16:24]) == (1100, 520)
    bare = dataclasses.replace(record, target={}, plan=None)
    with pytest.raises(PlotError):
        attempt_png(bare)


def test_plot_unknown_attempt_is_one_line(db, tmp_path):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "harvester.app.cli",
            "plot",
            "attempt",
            "9",
            "--db",
            str(db),
            "--out",
            str(tmp_path / "x.png"),
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        f"harvester: error: {db}: no attempt 9 (attempts: 1..2)"
    ]
    assert not (tmp_path / "x.png").exists()
