"""Attempt records: written as they happen, WAL mode, crash leaves them readable."""

from __future__ import annotations

import contextlib
import os
import shutil
import sqlite3
import subprocess
import sys
import textwrap

import cv2
import numpy as np
import pytest

from harvester.records import (
    _SCHEMA,
    SCHEMA_VERSION,
    AttemptImage,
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


# ----- what is not ours is refused, and left as it was ---------------------------------------


def _foreign(path):
    con = sqlite3.connect(path)
    con.execute("CREATE TABLE notes (id INTEGER PRIMARY KEY, text TEXT)")
    con.execute("INSERT INTO notes (text) VALUES ('not yours')")
    con.commit()
    con.close()
    return path.read_bytes()


def _store_with_rows(path, n=300):
    with AttemptStore(path) as store:
        run = store.start_run("sim", "paper")
        for i in range(n):
            a = store.start_attempt(run, i, {"centre": [0.1, 0.4, 0.3], "pad": "x" * 200})
            store.finish_attempt(a, Outcome.SUCCESS, manipulation_time_s=1.0)
    return path


def test_records_error_is_a_one_line_data_error():
    from harvester.errors import DataError, UserError

    assert issubclass(RecordsError, DataError) and issubclass(RecordsError, UserError)


def test_a_foreign_sqlite_file_is_refused_and_not_changed(tmp_path):
    db = tmp_path / "other.db"
    before = _foreign(db)
    for readonly in (False, True):
        with pytest.raises(RecordsError, match=r"other\.db: not an attempt database"):
            AttemptStore(db, readonly=readonly)
    assert db.read_bytes() == before  # no tables added, still in rollback-journal mode
    assert sorted(p.name for p in tmp_path.iterdir()) == ["other.db"]
    con = sqlite3.connect(db)
    assert con.execute("PRAGMA journal_mode").fetchone()[0] == "delete"
    assert [r[0] for r in con.execute("SELECT name FROM sqlite_master")] == ["notes"]


def test_a_future_schema_is_refused_without_writing(tmp_path):
    db = tmp_path / "h.db"
    AttemptStore(db).close()
    con = sqlite3.connect(db)
    con.execute(f"UPDATE meta SET value = '{SCHEMA_VERSION + 1}' WHERE key = 'schema_version'")
    con.commit()
    con.close()
    before = db.read_bytes()
    with pytest.raises(RecordsError, match=rf"schema version {SCHEMA_VERSION + 1}, .* newer"):
        AttemptStore(db)
    assert db.read_bytes() == before


def test_a_truncated_database_is_refused(tmp_path):
    db = _store_with_rows(tmp_path / "h.db")
    data = db.read_bytes()
    assert len(data) > 40_000
    db.write_bytes(data[: len(data) // 2])
    with pytest.raises(RecordsError, match=r"h\.db: (damaged|not a usable)"):
        AttemptStore(db)
    with pytest.raises(RecordsError, match=r"h\.db: (damaged|not a usable)"):
        AttemptStore(db, readonly=True)
    tiny = tmp_path / "tiny.db"
    tiny.write_bytes(data[:50])
    with pytest.raises(RecordsError, match=r"tiny\.db: not a usable attempt database"):
        AttemptStore(tiny)


def test_an_empty_file_is_initialised(tmp_path):
    db = tmp_path / "h.db"
    db.touch()
    with AttemptStore(db) as store:
        assert store.attempts() == []
    with AttemptStore(db, readonly=True) as store:
        assert store.attempts() == []


def test_commits_are_synchronous_full(tmp_path):
    with AttemptStore(tmp_path / "h.db") as store:
        assert store._db.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
        assert store._db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"


def test_readonly_reads_without_writing(tmp_path):
    with pytest.raises(RecordsError, match=r"none\.db: no such attempt database"):
        AttemptStore(tmp_path / "none.db", readonly=True)
    assert not (tmp_path / "none.db").exists()
    db = _store_with_rows(tmp_path / "h.db", 3)
    before = db.read_bytes()
    with AttemptStore(db, readonly=True) as store:
        assert len(store.attempts()) == 3
        with pytest.raises(sqlite3.OperationalError, match="readonly"):
            store.start_run("sim", "paper")
    assert db.read_bytes() == before


@contextlib.contextmanager
def read_only(path):
    """``path`` made read-only for this process: by its mode, or (root ignores modes) by
    the immutable attribute."""
    if os.geteuid() != 0:
        mode = path.stat().st_mode
        path.chmod(0o555 if path.is_dir() else 0o444)
        try:
            yield
        finally:
            path.chmod(mode)
        return
    if shutil.which("chattr") is None or subprocess.run(
        ["chattr", "+i", str(path)], capture_output=True
    ).returncode:
        pytest.skip("root, and no immutable attribute here")
    try:
        yield
    finally:
        subprocess.run(["chattr", "-i", str(path)], check=True)


def test_a_read_only_file_or_folder_is_refused_for_writing_but_can_be_read(tmp_path):
    folder = tmp_path / "ro"
    folder.mkdir()
    db = _store_with_rows(folder / "h.db", 2)
    with read_only(db):
        with pytest.raises(RecordsError, match=r"h\.db: read-only"):
            AttemptStore(db)
        with AttemptStore(db, readonly=True) as store:
            assert len(store.attempts()) == 2
    for name in ("h.db-wal", "h.db-shm"):
        (folder / name).unlink(missing_ok=True)
    with read_only(folder):
        with pytest.raises(RecordsError, match=r"folder .*ro is read-only"):
            AttemptStore(db)
        with pytest.raises(RecordsError, match=r"folder .*ro is read-only"):
            AttemptStore(folder / "new.db")
        with AttemptStore(db, readonly=True) as store:  # no -shm can be made: immutable
            assert len(store.attempts()) == 2


def _picture(width=1280, height=720):
    """A test card: a left-to-right ramp in red, top-to-bottom in green, blue constant."""
    u = np.linspace(0, 255, width)[None, :].repeat(height, 0)
    v = np.linspace(0, 255, height)[:, None].repeat(width, 1)
    return np.stack([u, v, np.full_like(u, 60)], axis=2).round().astype(np.uint8)


def _decode(data: bytes) -> np.ndarray:
    rgb = cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), 1), cv2.COLOR_BGR2RGB)
    return rgb.astype(float)


def test_an_attempts_images_round_trip_as_a_960_view_and_a_240_thumbnail(tmp_path):
    db = tmp_path / "h.db"
    card = _picture()
    with AttemptStore(db) as store:
        assert store.schema_version == SCHEMA_VERSION == 2
        a = store.start_attempt(store.start_run("sim", "paper"), 0, {})
        b = store.start_attempt(store.start_run("sim", "paper"), 1, {})
        assert store.images(a) == [] and store.image(a) is None
        store.save_image(a, "aligned", card)
        store.save_image(a, "aligned", card)  # saved again: replaced, not added
        store.save_image(a, "cut", card[:100, :200])  # small: kept at its size
        with pytest.raises(ValueError, match=r"\(H, W, 3\) uint8"):
            store.save_image(b, "aligned", card[..., 0])
        with pytest.raises(sqlite3.IntegrityError):  # no such attempt
            store.save_image(999, "aligned", card)
    with AttemptStore(db, readonly=True) as store:  # read-only reads them too
        images = store.images(a)
        image = store.image(a)
        assert store.image(a, "nothing") is None and store.images(b) == []
    assert [i.kind for i in images] == ["aligned", "cut"] and images[0] == image
    assert isinstance(image, AttemptImage) and image.attempt_id == a
    assert (image.width, image.height) == (960, 540)
    full, thumb = _decode(image.jpeg), _decode(image.thumb)
    assert full.shape == (540, 960, 3) and thumb.shape == (135, 240, 3)
    # The picture itself, scaled (JPEG quality 80 loses a little).
    expected = cv2.resize(card, (960, 540), interpolation=cv2.INTER_AREA).astype(float)
    assert np.abs(full - expected).mean() < 2.0
    small = cv2.resize(card, (240, 135), interpolation=cv2.INTER_AREA).astype(float)
    assert np.abs(thumb - small).mean() < 3.0
    assert (images[1].width, images[1].height) == (200, 100)
    assert _decode(images[1].thumb).shape == (100, 200, 3)


def _version_1(path, attempts=2):
    """A database as the version-1 controller wrote it (the tables without ``images``)."""
    con = sqlite3.connect(path)
    con.execute("PRAGMA journal_mode=WAL")
    con.executescript(_SCHEMA + "INSERT INTO meta VALUES ('schema_version', '1');")
    con.execute("INSERT INTO runs VALUES (1, 0.0, 'sim', 'paper', '{}')")
    for i in range(attempts):
        con.execute(
            "INSERT INTO attempts (run_id, target_id, target, started_at, outcome)"
            " VALUES (1, ?, '{}', 0.0, 'success')", (i,)
        )
    con.commit()
    con.close()
    return path


def _tables(path):
    con = sqlite3.connect(path)
    try:
        names = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        version = con.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()[0]
        return names, version
    finally:
        con.close()


def test_a_version_1_database_is_read_as_it_is_and_migrated_when_written(tmp_path):
    db = _version_1(tmp_path / "v1.db")
    before = db.read_bytes()
    with AttemptStore(db, readonly=True) as store:  # read-only: no images, nothing written
        assert store.schema_version == 1
        assert len(store.attempts()) == 2
        assert store.images(1) == [] and store.image(1) is None
    assert db.read_bytes() == before and "images" not in _tables(db)[0]
    with AttemptStore(db) as store:  # read-write: migrated in place, the rows kept
        assert store.schema_version == 2
        assert [r.target_id for r in store.attempts()] == [0, 1]
        store.save_image(1, "aligned", _picture(320, 240))
        assert store._db.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
    assert _tables(db) == (set(_tables(db)[0]) | {"images"}, "2")
    with AttemptStore(db, readonly=True) as store:
        assert store.schema_version == 2 and store.image(1).width == 320
    # The migration is one transaction: a failure inside it leaves version 1 as it was.
    again = _version_1(tmp_path / "again.db")
    con = sqlite3.connect(again)
    con.execute("CREATE TRIGGER no_update BEFORE UPDATE ON meta BEGIN SELECT RAISE(ABORT, 'no');"
                " END")
    con.commit()
    con.close()
    with pytest.raises(RecordsError, match=r"cannot migrate schema version 1 to 2 \(no\)"):
        AttemptStore(again)
    assert _tables(again) == ({"meta", "runs", "attempts", "stages"}, "1")
    with AttemptStore(again, readonly=True) as store:
        assert len(store.attempts()) == 2


def test_a_version_2_database_without_its_images_table_is_damaged(tmp_path):
    db = tmp_path / "h.db"
    AttemptStore(db).close()
    con = sqlite3.connect(db)
    con.execute("DROP TABLE images")
    con.commit()
    con.close()
    for readonly in (False, True):
        with pytest.raises(RecordsError, match=r"h\.db: damaged: no table images"):
            AttemptStore(db, readonly=readonly)
