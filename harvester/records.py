"""Attempt records in a local SQLite database (DESIGN.md sec. 6).

Every attempt is written as it happens, one committed transaction per event, in WAL mode
with ``synchronous=FULL``: a commit returns only once the write-ahead log is on disk, so a
crash or power loss loses at most the event being written. An attempt left
``in_progress`` by a crash is marked ``interrupted`` by :meth:`AttemptStore.mark_interrupted`
when the controller starts again.

Failure reasons are named (:class:`FailureReason`); where one corresponds to a category of
the paper's Table 2 it carries that category (``paper_category``), so field logs can be
compared with the paper.

Opening a database changes nothing until it is known to be ours: a missing or empty file
is initialised; any other must be an SQLite file with this schema's tables and version row
that passes ``PRAGMA quick_check``. Anything else (another program's database, a newer
schema, a damaged or truncated file, a read-only file or folder when writing) is a
:class:`RecordsError` naming the file, and the file is left as it was.
``AttemptStore(path, readonly=True)`` reads an existing database without writing to it.

Schema version 2 adds the ``images`` table (:class:`AttemptImage`: a picture of each attempt,
JPEG). A version-1 database is migrated in place, in one transaction, when it is opened for
writing; opened read-only it is read as it is (no images).
"""

from __future__ import annotations

import enum
import json
import os
import sqlite3
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from harvester.errors import DataError
from harvester.stages import RECORDED_STAGES

SCHEMA_VERSION = 2

#: Stages with a recorded outcome: ``align`` (closed-loop alignment; its detail holds the
#: corrections), the paper's three separation stages, and the whole attempt.
STAGES = RECORDED_STAGES


class FailureReason(enum.Enum):
    """Why an attempt failed. ``value`` is the stored name."""

    # Before manipulation (Table 2).
    TARGET_MOVED = "target_moved"  # target position changed after picking other berries
    LOCALISATION = "localisation"  # inaccurate localisation (front obstacles)
    UNREACHABLE = "unreachable"
    # Bottom layer.
    TARGET_PUSHED = "target_pushed"  # the push moved the target with the obstacles
    # Central layers.
    BERRY_NOT_ENTERED = "berry_not_entered"
    OBSTACLE_CAPTURED = "obstacle_captured"
    GRIPPER_STUCK = "gripper_stuck"
    # Top layer and cut.
    FINGERS_NOT_CLOSED = "fingers_not_closed"
    CUT_FAILED = "cut_failed"
    BERRY_LOST = "berry_lost"
    # Controller and hardware.
    SENSOR_FAULT = "sensor_fault"
    DRIVER_FAULT = "driver_fault"
    EMERGENCY_STOP = "emergency_stop"
    INTERRUPTED = "interrupted"
    OPERATOR_ABORT = "operator_abort"  # the engineer aborted the attempt (debug mode)
    BAD_FRAME = "bad_frame"  # a camera frame that could not be used (FrameError): aborted
    CONTROLLER_ERROR = "controller_error"  # an unexpected exception (a bug): fault

    @property
    def paper_category(self) -> str | None:
        """``"<stage>.<n>"`` of the paper's Table 2, or ``None``."""
        return _PAPER_CATEGORY.get(self)


_PAPER_CATEGORY = {
    FailureReason.TARGET_MOVED: "before.1",
    FailureReason.LOCALISATION: "before.2",
    FailureReason.TARGET_PUSHED: "bottom.1",
    FailureReason.OBSTACLE_CAPTURED: "central.3",
    FailureReason.BERRY_NOT_ENTERED: "central.2",
    FailureReason.FINGERS_NOT_CLOSED: "top.1",
}


class Outcome(enum.Enum):
    IN_PROGRESS = "in_progress"
    SUCCESS = "success"
    FAILURE = "failure"
    SKIPPED = "skipped"  # a stage with nothing to do (no obstacles there)
    INTERRUPTED = "interrupted"


_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS runs (
    id INTEGER PRIMARY KEY,
    started_at REAL NOT NULL,
    backend TEXT NOT NULL,
    policy TEXT NOT NULL,
    info TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS attempts (
    id INTEGER PRIMARY KEY,
    run_id INTEGER NOT NULL REFERENCES runs(id),
    target_id INTEGER NOT NULL,
    target TEXT NOT NULL,
    started_at REAL NOT NULL,
    ended_at REAL,
    outcome TEXT NOT NULL,
    failure_reason TEXT,
    failure_stage TEXT,
    manipulation_time_s REAL,
    occupancy TEXT,
    plan TEXT
);
CREATE TABLE IF NOT EXISTS stages (
    attempt_id INTEGER NOT NULL REFERENCES attempts(id),
    stage TEXT NOT NULL,
    outcome TEXT NOT NULL,
    obstacles INTEGER NOT NULL DEFAULT 0,
    detail TEXT,
    recorded_at REAL NOT NULL,
    PRIMARY KEY (attempt_id, stage)
);
"""

#: Added by schema version 2.
_IMAGES = """
CREATE TABLE IF NOT EXISTS images (
    attempt_id INTEGER NOT NULL REFERENCES attempts(id),
    kind TEXT NOT NULL,
    width INTEGER NOT NULL,
    height INTEGER NOT NULL,
    jpeg BLOB NOT NULL,
    thumb BLOB NOT NULL,
    recorded_at REAL NOT NULL,
    PRIMARY KEY (attempt_id, kind)
);
"""

#: The tables of the schema (all of them must be there).
TABLES = frozenset({"meta", "runs", "attempts", "stages", "images"})

#: The tables of each schema version this controller reads.
_VERSION_TABLES = {1: TABLES - {"images"}, 2: TABLES}

#: Largest widths [px] of an image's full view and thumbnail, and their JPEG quality.
IMAGE_WIDTH = 960
THUMB_WIDTH = 240
JPEG_QUALITY = 80


class RecordsError(DataError):
    """The database cannot be used (not ours, another schema version, damaged, not
    writable); one line naming the file."""


def _json(value: Any) -> str:
    def default(o: Any) -> Any:
        if isinstance(o, np.ndarray):
            return o.tolist()
        if isinstance(o, (np.integer, np.floating, np.bool_)):
            return o.item()
        if isinstance(o, enum.Enum):
            return o.value
        raise TypeError(f"cannot store {type(o).__name__} in a record")

    return json.dumps(value, default=default, separators=(",", ":"))


def _fit_width(rgb: np.ndarray, width: int) -> np.ndarray:
    """``rgb`` scaled down (area-averaged) to at most ``width`` pixels wide."""
    h, w = rgb.shape[:2]
    if w <= width:
        return rgb
    return cv2.resize(rgb, (width, max(1, round(h * width / w))), interpolation=cv2.INTER_AREA)


def _jpeg(rgb: np.ndarray) -> bytes:
    ok, data = cv2.imencode(
        ".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]
    )
    if not ok:
        raise ValueError(f"cannot encode a {rgb.shape} image as JPEG")
    return data.tobytes()


@dataclass(frozen=True)
class StageRecord:
    stage: str
    outcome: Outcome
    obstacles: int
    detail: dict[str, Any] | None


@dataclass(frozen=True)
class AttemptImage:
    """A picture of an attempt, stored with it. ``kind`` ``"aligned"`` is the camera frame at
    the end of closed-loop alignment with the target box and its occupied RoI blocks drawn
    over it (like the paper's Fig. 9(d)). ``jpeg`` is the full view (at most 960 px wide),
    ``thumb`` a thumbnail (at most 240 px wide); ``width`` and ``height`` are the full
    view's size in pixels."""

    attempt_id: int
    kind: str
    width: int
    height: int
    jpeg: bytes
    thumb: bytes


@dataclass(frozen=True)
class AttemptRecord:
    id: int
    run_id: int
    target_id: int
    target: dict[str, Any]
    started_at: float
    ended_at: float | None
    outcome: Outcome
    failure_reason: str | None
    failure_stage: str | None
    manipulation_time_s: float | None
    occupancy: Any
    plan: Any
    stages: dict[str, StageRecord]


class AttemptStore:
    """The attempt database. One per process; not shared between threads."""

    def __init__(
        self, path: str | Path, clock: Any = time.time, *, readonly: bool = False
    ) -> None:
        self.path = str(path)
        self.readonly = readonly
        self._clock = clock
        self.schema_version = SCHEMA_VERSION  # the file's, once _inspect has read it
        file = Path(path)
        fresh = not file.exists() or (file.is_file() and file.stat().st_size == 0)
        if readonly and fresh:
            raise RecordsError(f"{self.path}: no such attempt database")
        if not readonly:
            self._check_writable(file, fresh)
        self._db = self._connect(file, readonly, fresh)
        try:
            if self._inspect() is None:  # an SQLite file without any table: ours to set up
                if readonly:
                    raise RecordsError(f"{self.path}: an empty database, no attempts recorded")
                fresh = True
            if not readonly:
                self._db.execute("PRAGMA journal_mode=WAL")
                self._db.execute("PRAGMA synchronous=FULL")
                self._db.execute("PRAGMA foreign_keys=ON")
                if fresh:
                    self._db.executescript(
                        "BEGIN IMMEDIATE;" + _SCHEMA + _IMAGES + "INSERT OR IGNORE INTO meta"
                        f" (key, value) VALUES ('schema_version', '{SCHEMA_VERSION}'); COMMIT;"
                    )
                    self._inspect()
                elif self.schema_version < SCHEMA_VERSION:
                    self._migrate()
        except sqlite3.DatabaseError as exc:
            self._db.close()
            raise RecordsError(f"{self.path}: not a usable attempt database ({exc})") from None
        except RecordsError:
            self._db.close()
            raise

    def _check_writable(self, file: Path, fresh: bool) -> None:
        """Refuse, before SQLite touches anything, what cannot be written: a folder, a
        read-only file, a folder where the database (or its ``-wal``, ``-shm``) cannot be
        created."""
        if file.is_dir():
            raise RecordsError(f"{self.path}: a folder, not an attempt database")
        folder = file.parent
        if not folder.is_dir():
            raise RecordsError(f"{self.path}: no such folder {folder}")
        if not fresh and not os.access(file, os.W_OK):
            raise RecordsError(f"{self.path}: read-only: cannot record attempts in it")
        if not os.access(folder, os.W_OK | os.X_OK):
            raise RecordsError(
                f"{self.path}: the folder {folder} is read-only (the database and its "
                "-wal and -shm files must be writable there)"
            )

    def _connect(self, file: Path, readonly: bool, fresh: bool) -> sqlite3.Connection:
        uri = file.absolute().as_uri()
        try:
            if not readonly:  # "rwc" only for a new file: never create one by accident
                return sqlite3.connect(
                    f"{uri}?mode={'rwc' if fresh else 'rw'}", uri=True, isolation_level=None
                )
            try:
                db = sqlite3.connect(f"{uri}?mode=ro", uri=True, isolation_level=None)
                db.execute("SELECT count(*) FROM sqlite_master").fetchone()
            except sqlite3.OperationalError:
                # A WAL database in a folder we cannot write: with no -wal file beside it
                # nothing is being written (a writer keeps one while it is open).
                if Path(f"{file}-wal").exists():
                    raise
                db = sqlite3.connect(f"{uri}?mode=ro&immutable=1", uri=True,
                                     isolation_level=None)
            db.execute("PRAGMA query_only=ON")
            return db
        except sqlite3.DatabaseError as exc:
            raise RecordsError(f"{self.path}: not a usable attempt database ({exc})") from None

    def _inspect(self) -> int | None:
        """The schema version of the open database (``None``: no table at all), after
        checking that it is ours and undamaged; reads only."""
        names = {
            r[0] for r in self._db.execute("SELECT name FROM sqlite_master WHERE type='table'")
        }
        if not names:
            return None
        try:
            row = self._db.execute("SELECT value FROM meta WHERE key='schema_version'").fetchone()
        except sqlite3.OperationalError:
            row = None
        if row is None or not str(row[0]).isdigit():
            shown = ", ".join(sorted(names)[:5]) + (", ..." if len(names) > 5 else "")
            raise RecordsError(
                f"{self.path}: not an attempt database (tables {shown}, no schema version): "
                "left unchanged"
            )
        version = int(row[0])
        if version not in _VERSION_TABLES:
            newer = " (written by a newer controller)" if version > SCHEMA_VERSION else ""
            raise RecordsError(
                f"{self.path}: schema version {version}, this controller writes "
                f"{SCHEMA_VERSION}{newer}: left unchanged"
            )
        missing = _VERSION_TABLES[version] - names
        if missing:
            raise RecordsError(f"{self.path}: damaged: no table {', '.join(sorted(missing))}")
        check = self._db.execute("PRAGMA quick_check").fetchone()[0]
        if check != "ok":
            raise RecordsError(f"{self.path}: damaged: {check}")
        self.schema_version = version
        return version

    def _migrate(self) -> None:
        """Bring an older database (checked by :meth:`_inspect`) to this schema version, in
        one transaction: version 1 gains the ``images`` table."""
        try:
            with self._tx() as db:
                db.execute(_IMAGES)
                db.execute(
                    "UPDATE meta SET value = ? WHERE key = 'schema_version' AND value = '1'",
                    (str(SCHEMA_VERSION),),
                )
        except sqlite3.DatabaseError as exc:
            raise RecordsError(
                f"{self.path}: cannot migrate schema version {self.schema_version} to "
                f"{SCHEMA_VERSION} ({exc}): left unchanged"
            ) from None
        self.schema_version = SCHEMA_VERSION

    # ---------------------------------------------------------------- writing

    @contextmanager
    def _tx(self) -> Iterator[sqlite3.Connection]:
        self._db.execute("BEGIN IMMEDIATE")
        try:
            yield self._db
        except BaseException:
            self._db.execute("ROLLBACK")
            raise
        self._db.execute("COMMIT")

    def start_run(self, backend: str, policy: str, info: Mapping[str, Any] | None = None) -> int:
        with self._tx() as db:
            cur = db.execute(
                "INSERT INTO runs (started_at, backend, policy, info) VALUES (?, ?, ?, ?)",
                (self._clock(), backend, policy, _json(dict(info or {}))),
            )
        return int(cur.lastrowid)

    def start_attempt(
        self, run_id: int, target_id: int, target: Mapping[str, Any], occupancy: Any = None
    ) -> int:
        with self._tx() as db:
            cur = db.execute(
                "INSERT INTO attempts (run_id, target_id, target, started_at, outcome, occupancy)"
                " VALUES (?, ?, ?, ?, ?, ?)",
                (
                    run_id,
                    target_id,
                    _json(dict(target)),
                    self._clock(),
                    Outcome.IN_PROGRESS.value,
                    None if occupancy is None else _json(occupancy),
                ),
            )
        return int(cur.lastrowid)

    def set_plan(self, attempt_id: int, plan: Any) -> None:
        with self._tx() as db:
            db.execute("UPDATE attempts SET plan = ? WHERE id = ?", (_json(plan), attempt_id))

    def record_stage(
        self,
        attempt_id: int,
        stage: str,
        outcome: Outcome,
        obstacles: int = 0,
        detail: Mapping[str, Any] | None = None,
    ) -> None:
        """Record (or overwrite) the outcome of one stage of an attempt."""
        if stage not in STAGES:
            raise ValueError(f"unknown stage {stage!r} (expected one of {', '.join(STAGES)})")
        with self._tx() as db:
            db.execute(
                "INSERT OR REPLACE INTO stages"
                " (attempt_id, stage, outcome, obstacles, detail, recorded_at)"
                " VALUES (?, ?, ?, ?, ?, ?)",
                (
                    attempt_id,
                    stage,
                    outcome.value,
                    int(obstacles),
                    None if detail is None else _json(dict(detail)),
                    self._clock(),
                ),
            )

    def finish_attempt(
        self,
        attempt_id: int,
        outcome: Outcome,
        failure_reason: FailureReason | None = None,
        failure_stage: str | None = None,
        manipulation_time_s: float | None = None,
    ) -> None:
        if outcome is Outcome.FAILURE and failure_reason is None:
            raise ValueError("a failed attempt needs a failure reason")
        with self._tx() as db:
            db.execute(
                "UPDATE attempts SET ended_at = ?, outcome = ?, failure_reason = ?,"
                " failure_stage = ?, manipulation_time_s = ? WHERE id = ?",
                (
                    self._clock(),
                    outcome.value,
                    None if failure_reason is None else failure_reason.value,
                    failure_stage,
                    manipulation_time_s,
                    attempt_id,
                ),
            )

    def mark_interrupted(self) -> list[int]:
        """Mark every attempt still ``in_progress`` (a crash, a power loss) as interrupted;
        returns their ids."""
        with self._tx() as db:
            ids = [
                int(r[0])
                for r in db.execute(
                    "SELECT id FROM attempts WHERE outcome = ?", (Outcome.IN_PROGRESS.value,)
                )
            ]
            db.execute(
                "UPDATE attempts SET outcome = ?, failure_reason = ?, ended_at = ?"
                " WHERE outcome = ?",
                (
                    Outcome.INTERRUPTED.value,
                    FailureReason.INTERRUPTED.value,
                    self._clock(),
                    Outcome.IN_PROGRESS.value,
                ),
            )
        return ids

    def save_image(self, attempt_id: int, kind: str, rgb: np.ndarray) -> None:
        """Store (or replace) the picture ``kind`` of an attempt: ``rgb`` ``(H, W, 3)``
        ``uint8`` as a JPEG at most :data:`IMAGE_WIDTH` wide and a thumbnail at most
        :data:`THUMB_WIDTH` wide."""
        image = np.asarray(rgb)
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8 or not image.size:
            raise ValueError(f"an image is (H, W, 3) uint8, got {image.shape} {image.dtype}")
        if not kind:
            raise ValueError("an image needs a kind (e.g. 'aligned')")
        full = _fit_width(image, IMAGE_WIDTH)
        jpeg, thumb = _jpeg(full), _jpeg(_fit_width(full, THUMB_WIDTH))
        with self._tx() as db:
            db.execute(
                "INSERT OR REPLACE INTO images"
                " (attempt_id, kind, width, height, jpeg, thumb, recorded_at)"
                " VALUES (?, ?, ?, ?, ?, ?, ?)",
                (attempt_id, kind, full.shape[1], full.shape[0], jpeg, thumb, self._clock()),
            )

    # ---------------------------------------------------------------- reading

    def images(self, attempt_id: int) -> list[AttemptImage]:
        """The pictures of an attempt, by kind (none in a version-1 database)."""
        return self._images("WHERE attempt_id = ? ORDER BY kind", (attempt_id,))

    def image(self, attempt_id: int, kind: str = "aligned") -> AttemptImage | None:
        """One picture of an attempt, or ``None``."""
        found = self._images("WHERE attempt_id = ? AND kind = ?", (attempt_id, kind))
        return found[0] if found else None

    def _images(self, where: str, args: tuple[Any, ...]) -> list[AttemptImage]:
        if self.schema_version < 2:
            return []
        try:
            rows = self._db.execute(
                "SELECT attempt_id, kind, width, height, jpeg, thumb FROM images " + where, args
            ).fetchall()
        except sqlite3.DatabaseError as exc:
            raise RecordsError(f"{self.path}: cannot be read ({exc})") from None
        return [AttemptImage(r[0], r[1], r[2], r[3], bytes(r[4]), bytes(r[5])) for r in rows]

    def attempts(self, run_id: int | None = None) -> list[AttemptRecord]:
        try:
            return self._attempts(run_id)
        except sqlite3.DatabaseError as exc:
            raise RecordsError(f"{self.path}: cannot be read ({exc})") from None

    def _attempts(self, run_id: int | None) -> list[AttemptRecord]:
        query = (
            "SELECT id, run_id, target_id, target, started_at, ended_at, outcome, failure_reason,"
            " failure_stage, manipulation_time_s, occupancy, plan FROM attempts"
        )
        args: tuple[Any, ...] = ()
        if run_id is not None:
            query += " WHERE run_id = ?"
            args = (run_id,)
        rows = self._db.execute(query + " ORDER BY id", args).fetchall()
        stages: dict[int, dict[str, StageRecord]] = {}
        for a_id, stage, outcome, obstacles, detail in self._db.execute(
            "SELECT attempt_id, stage, outcome, obstacles, detail FROM stages"
        ):
            stages.setdefault(a_id, {})[stage] = StageRecord(
                stage, Outcome(outcome), obstacles, None if detail is None else json.loads(detail)
            )
        return [
            AttemptRecord(
                id=r[0],
                run_id=r[1],
                target_id=r[2],
                target=json.loads(r[3]),
                started_at=r[4],
                ended_at=r[5],
                outcome=Outcome(r[6]),
                failure_reason=r[7],
                failure_stage=r[8],
                manipulation_time_s=r[9],
                occupancy=None if r[10] is None else json.loads(r[10]),
                plan=None if r[11] is None else json.loads(r[11]),
                stages=stages.get(r[0], {}),
            )
            for r in rows
        ]

    def close(self) -> None:
        self._db.close()

    def __enter__(self) -> AttemptStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
