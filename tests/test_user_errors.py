"""Every user error of the command line is one line, ``harvester: error: ...``, exit status 2,
and comes before any work is done; a bug (a bare ``ValueError``) still shows its traceback."""

from __future__ import annotations

import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from harvester.app.cli import main
from harvester.records import AttemptStore

ROOT = Path(__file__).resolve().parents[1]


def one_line(capsys, argv: list[str]) -> str:
    """Run ``harvester argv``: it must fail with one line on stderr; that line."""
    assert main(argv) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("harvester: error: "), captured.err
    return lines[0]


@pytest.fixture
def foreign(tmp_path):
    db = tmp_path / "other.db"
    con = sqlite3.connect(db)
    con.execute("CREATE TABLE notes (text TEXT)")
    con.commit()
    con.close()
    return db


@pytest.fixture
def blocked(tmp_path):
    """A path under a regular file: nothing can be written there, not even by root."""
    file = tmp_path / "a-file"
    file.write_text("x")
    return file / "sub"


def test_run_on_a_foreign_database_is_one_line_and_leaves_it_alone(foreign):
    before = foreign.read_bytes()
    proc = subprocess.run(
        [sys.executable, "-m", "harvester.app.cli", "run", "--db", str(foreign)],
        capture_output=True, text=True, cwd=ROOT, timeout=120,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        f"harvester: error: {foreign}: not an attempt database (tables notes, no schema "
        "version): left unchanged"
    ]
    assert foreign.read_bytes() == before
    assert sorted(p.name for p in foreign.parent.iterdir()) == ["other.db"]


def test_run_and_debug_on_unusable_databases(tmp_path, capsys, blocked):
    future = tmp_path / "future.db"
    AttemptStore(future).close()
    with sqlite3.connect(future) as con:
        con.execute("UPDATE meta SET value = '7' WHERE key = 'schema_version'")
    corrupt = tmp_path / "corrupt.db"
    corrupt.write_bytes(b"SQLite format 3\x00" + b"\xff" * 2000)
    for db, what in (
        (future, "schema version 7"),
        (corrupt, "not a usable attempt database"),
        (blocked / "h.db", "no such folder"),
        (tmp_path, "a folder, not an attempt database"),
    ):
        for command in ("run", "debug"):
            line = one_line(capsys, [command, "--db", str(db)])
            assert f"{db}: " in line and what in line


def test_report_and_plot_open_the_database_read_only(tmp_path, capsys, foreign):
    db = tmp_path / "h.db"
    with AttemptStore(db) as store:
        store.start_run("sim", "paper")
    before = db.read_bytes()
    assert main(["report", "--db", str(db), "--json"]) == 0
    capsys.readouterr()
    assert db.read_bytes() == before
    for argv in (["report", "--db"], ["plot", "attempt", "1", "--out", str(tmp_path / "a.png"),
                                      "--db"]):
        line = one_line(capsys, [*argv, str(foreign)])
        assert "not an attempt database" in line
        line = one_line(capsys, [*argv, str(tmp_path / "none.db")])
        assert line == f"harvester: error: {tmp_path / 'none.db'}: no such attempt database"
    assert not (tmp_path / "none.db").exists()
    assert sorted(p.name for p in tmp_path.iterdir() if "other" in p.name) == ["other.db"]


def test_unwritable_outputs_are_one_line_naming_the_path(tmp_path, capsys, blocked):
    db = tmp_path / "h.db"
    with AttemptStore(db) as store:
        store.start_attempt(store.start_run("sim", "paper"), 0, {})
    folder = tmp_path / "folder"
    folder.mkdir()
    cases = [
        (["report", "--db", str(db), "--png", str(blocked / "r.png")], blocked / "r.png"),
        (["report", "--db", str(db), "--png", str(folder)], folder),
        (["plot", "attempt", "1", "--db", str(db), "--out", str(blocked / "p.png")],
         blocked / "p.png"),
        (["evaluate", "--scenes", "1", "--out", str(blocked)], blocked),
        (["sim", "show", "--out", str(blocked)], blocked),
        (["sim", "dataset", "--frames", "1", "--out", str(blocked)], blocked),
        (["train-detector", "--sim", "1", "--out", str(blocked / "w.pt")], blocked / "w.pt"),
        (["calibrate", "extrinsics", "--out", str(blocked / "c.toml")], blocked / "c.toml"),
        (["debug", "--db", str(db), "--pictures", str(blocked)], blocked),
    ]
    for argv, path in cases:
        line = one_line(capsys, argv)
        assert f" {path}: cannot write there: " in line, line


def test_a_picture_that_cannot_be_saved_is_a_data_error(tmp_path):
    from harvester.app.charts import png_figure
    from harvester.errors import DataError

    with pytest.raises(DataError, match="cannot write the picture"):
        with png_figure(tmp_path / "none" / "x.png", (1, 1)):
            pass


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["sim", "accuracy", "--frames", "0"], "--frames: expected an integer 1..50, got 0"),
        (["sim", "accuracy", "--frames", "-3"], "--frames: expected an integer 1..50, got -3"),
        (["sim", "accuracy", "--frames", "51"], "--frames: expected an integer 1..50, got 51"),
        (["evaluate", "--scenes", "0"], "--scenes: expected an integer 1..100000, got 0"),
        (["evaluate", "--scenes", str(10**12)], "--scenes: expected an integer 1..100000"),
        (["evaluate", "--workers", "0"], "--workers: expected an integer at least 1, got 0"),
        (["evaluate", "--first-seed", "-1"], "--first-seed: expected an integer at least 0"),
        (["run", "--seed", "-1"], "--seed: expected an integer at least 0, got -1"),
        (["debug", "--seed", "-2"], "--seed: expected an integer at least 0, got -2"),
        (["sim", "show", "--seed", "-1"], "--seed: expected an integer at least 0"),
        (["sim", "firmware", "--seed", "-1"], "--seed: expected an integer at least 0"),
        (["calibrate", "check", "--seed", "-1"], "--seed: expected an integer at least 0"),
        (["report", "--run", "0"], "--run: expected an integer at least 1, got 0"),
        (["train-detector", "--sim", "0"], "--sim: expected an integer at least 1, got 0"),
        (["train-detector", "--sim", "1", "--epochs", "0"], "--epochs: expected an integer"),
        (["train-detector", "--sim", "1", "--batch", "-1"], "--batch: expected an integer"),
        (["train-detector", "--sim", "1", "--max-steps", "0"], "--max-steps: expected"),
        (["train-detector", "--sim", "1", "--threads", "0"], "--threads: expected"),
        (["train-detector", "--sim", "1", "--heldout", "-1"], "--heldout: expected"),
        (["sim", "dataset", "--frames", "0", "--out", "x"], "--frames: expected an integer"),
        (["sim", "dataset", "--frames", "1", "--workers", "-1", "--out", "x"], "--workers:"),
        (["sim", "detectors", "--frames", "0"], "--frames: expected an integer"),
    ],
)
def test_out_of_range_integers_are_one_line(capsys, argv, message):
    assert message in one_line(capsys, argv)


def test_more_held_out_frames_than_there_are_is_one_line(capsys):
    assert "--frames: expected an integer 1..60, got 61" in one_line(
        capsys, ["sim", "detectors", "--frames", "61"]
    )
    assert "--heldout: expected an integer 0..60, got 61" in one_line(
        capsys, ["train-detector", "--sim", "1", "--heldout", "61"]
    )


def test_cultivar_and_policy_choices_come_from_their_registries():
    from harvester.app.cli import build_parser
    from sim_drivers.params import CULTIVARS
    from states.policies import POLICIES

    args = build_parser().parse_args(["run", "--cultivar", "malling_centenary"])
    assert args.cultivar == "malling_centenary"
    for argv in (["run", "--cultivar", "nope"], ["run", "--policy", "nope"]):
        with pytest.raises(SystemExit) as exit_:
            build_parser().parse_args(argv)
        assert exit_.value.code == 2
    help_text = build_parser()._subparsers._group_actions[0].choices["run"].format_help()
    assert "{" + ",".join(CULTIVARS) + "}" in help_text
    assert "{" + ",".join(POLICIES) + "}" in help_text


def test_a_bare_value_error_is_a_bug_and_shows_its_traceback(monkeypatch):
    import states.machine

    def broken() -> str:
        raise ValueError("a bug, not the user's fault")

    monkeypatch.setattr(states.machine, "mermaid", broken)
    with pytest.raises(ValueError, match="a bug"):
        main(["diagram"])


def test_usage_errors_are_the_one_error_tree():
    from harvester.app.cli import main as cli_main
    from harvester.app.cli import plan
    from harvester.errors import UsageError

    with pytest.raises(UsageError):
        plan.parse_layer_option("9=L_C")
    assert cli_main.__module__ == "harvester.app.cli.main"
