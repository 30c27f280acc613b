"""Soak run of the headless daemon: N simulated plant sections in one process, without
memory growth beyond a bound and without a missing record.

Run: ``.venv/bin/python benchmarks/soak_daemon.py [--sections 200] [--bound-mib 64]``.

It starts ``harvester daemon`` as a subprocess on the simulated robot (section ``i`` is
scene ``seed + i``), reads its JSON log, asks its control socket for ``status`` every few
seconds, and at the end checks:

* memory: the resident size the daemon logs after each section (``section_finished``
  ``rss_mib``, after its between-sections garbage collection), from section 2 on (the
  first holds the imports, caches and the first scene; its size is printed as the
  baseline). Growth is the median of the last ``w`` sections minus the median of the
  first ``w`` after it (``w`` = a quarter of them, at most 20), and the least-squares slope
  times the number of sections: both must stay under ``--bound-mib`` (64 MiB by default).
  Single sections can sit tens of MiB higher (allocator high-water marks of a bigger
  scene) and fall back: those are printed (largest minus baseline), not judged.
* records: one run per section, every attempt finished (success or failure) with its
  ``whole`` stage, attempt ids contiguous, and as many attempts in the database as the
  daemon's log reported.

Lighter mode (the default): ``harvest.max_attempts = 1``, one attempt per section, so a
section costs a few seconds of CPU instead of ~25 s for a whole section; 200 sections then
take about 20-30 minutes on one core. ``--max-attempts`` raises it. Exit status 0 when
every check passes.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from harvester.app.daemon.control import ControlError, request  # noqa: E402
from harvester.app.progress import Progress  # noqa: E402


def _vm(pid: int, key: str) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sections", type=int, default=200)
    ap.add_argument("--max-attempts", type=int, default=1)
    ap.add_argument("--bound-mib", type=float, default=64.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--cultivar", default="murano")
    ap.add_argument("--dir", help="work folder (default: a new temporary one)")
    args = ap.parse_args(argv)

    work = Path(args.dir or tempfile.mkdtemp(prefix="soak-"))
    work.mkdir(parents=True, exist_ok=True)
    config = work / "soak.toml"
    config.write_text(
        f'[harvest]\nmax_attempts = {args.max_attempts}\n[logging]\nformat = "json"\n'
    )
    db, control = work / "soak.db", work / "run" / "control.sock"
    for p in (db, Path(f"{db}-wal"), Path(f"{db}-shm")):
        p.unlink(missing_ok=True)
    cmd = [
        sys.executable, "-m", "harvester.app.cli", "--config", str(config), "daemon",
        "--db", str(db), "--control", str(control), "--sections", str(args.sections),
        "--seed", str(args.seed), "--cultivar", args.cultivar,
    ]  # fmt: skip
    print(f"soak: {args.sections} sections, max_attempts {args.max_attempts}, in {work}")
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, text=True)
    finished: list[dict] = []
    errors: list[dict] = []
    statuses = {"ok": 0, "failed": 0}
    hwm = [0.0]
    ending = threading.Event()  # the daemon has finished the row: its socket is going away

    def poll() -> None:
        while proc.poll() is None:
            time.sleep(5.0)
            try:
                answer = request(control, "status", timeout=5.0)
                statuses["ok" if answer.get("ok") else "failed"] += 1
            except ControlError:
                if not ending.is_set():
                    statuses["failed"] += 1
            hwm[0] = max(hwm[0], _vm(proc.pid, "VmHWM") or 0.0)

    poller = threading.Thread(target=poll, daemon=True)
    poller.start()
    bar = Progress(args.sections, "soak", "sections")
    try:
        assert proc.stdout is not None
        for line in proc.stdout:
            try:
                e = json.loads(line)
            except ValueError:
                continue
            if e.get("level") == "error":
                errors.append(e)
            if e.get("event") in ("row_finished", "daemon_stopped"):
                ending.set()
            if e.get("event") == "section_finished":
                finished.append(e)
                bar.update(rss=f"{e['rss_mib']:.1f} MiB")
        rc = proc.wait()
    except KeyboardInterrupt:
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(120)
    finally:
        bar.close()
    poller.join(10)
    wall = time.monotonic() - t0

    with contextlib.closing(sqlite3.connect(db)) as con:
        runs = con.execute("SELECT COUNT(*) FROM runs").fetchone()[0]
        attempts = con.execute("SELECT id, outcome FROM attempts ORDER BY id").fetchall()
        whole = {r[0] for r in con.execute("SELECT attempt_id FROM stages WHERE stage = 'whole'")}
        per_run = con.execute(
            "SELECT MAX(n) FROM (SELECT COUNT(*) AS n FROM attempts GROUP BY run_id)"
        ).fetchone()[0]
    logged = sum(e["attempts"] for e in finished)
    ids = [a[0] for a in attempts]
    unfinished = [a for a in attempts if a[1] not in ("success", "failure")]

    rss = np.array([e["rss_mib"] for e in finished], dtype=float)
    (work / "rss_mib.json").write_text(json.dumps(rss.tolist()))
    base = float(rss[0]) if len(rss) else float("nan")
    later = rss[1:]
    window = max(1, min(20, len(later) // 4))
    early = float(np.median(later[:window])) if len(later) else base
    late = float(np.median(later[-window:])) if len(later) else base
    growth = late - early  # the trend, not one section's allocator high-water mark
    spike = float(later.max() - base) if len(later) else 0.0
    slope = float(np.polyfit(np.arange(len(later)), later, 1)[0]) if len(later) > 2 else 0.0
    checks = {
        "daemon exit status 0": rc == 0,
        f"sections finished == {args.sections}": len(finished) == args.sections,
        "one run per section": runs == len(finished),
        "attempts in the database == attempts logged": len(attempts) == logged,
        "no attempt unfinished": not unfinished,
        "every attempt has its 'whole' stage": set(ids) <= whole,
        "attempt ids contiguous": ids == list(range(1, len(ids) + 1)),
        f"at most {args.max_attempts} attempts per section": (per_run or 0) <= args.max_attempts,
        f"memory growth < {args.bound_mib:g} MiB": growth < args.bound_mib,
        f"slope x sections < {args.bound_mib:g} MiB": slope * len(rss) < args.bound_mib,
        "control socket answered every status": statuses["failed"] == 0 and statuses["ok"] > 0,
    }
    print()
    print(f"wall time: {wall:.0f} s ({wall / max(1, len(finished)):.1f} s per section)")
    print(f"attempts: {len(attempts)} ({sum(a[1] == 'success' for a in attempts)} picked)")
    print(f"rss after section 1 (baseline): {base:.1f} MiB")
    if len(rss) > 1:
        print(
            f"rss after later sections: min {later.min():.1f}, median {np.median(later):.1f}, "
            f"max {later.max():.1f} ({spike:+.1f} over the baseline), last {rss[-1]:.1f} MiB"
        )
        print(
            f"growth (median of the last {window} minus median of sections 2..{window + 1}): "
            f"{growth:+.1f} MiB; slope {slope:+.4f} MiB/section "
            f"({slope * len(rss):+.1f} MiB over {len(rss)} sections)"
        )
    print(f"peak rss (VmHWM): {hwm[0]:.1f} MiB")
    print(f"control status answers: {statuses['ok']} ok, {statuses['failed']} failed")
    print(f"error log lines: {len(errors)}")
    for name, ok in checks.items():
        print(f"  [{'pass' if ok else 'FAIL'}] {name}")
    if not args.dir and all(checks.values()):
        for p in sorted(work.rglob("*"), reverse=True):
            p.rmdir() if p.is_dir() else p.unlink()
        os.rmdir(work)
    return 0 if all(checks.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
