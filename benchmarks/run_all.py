"""Every benchmark of the project in one run, as one Markdown table (``make bench``).

    python benchmarks/run_all.py [--quick] [--timeout S] [NAME ...]

Runs ``rows()`` of each ``benchmarks/bench_*.py`` (or only those named, e.g. ``roi``), one
after the other, each in its own Python process (so memory and timings of one do not leak
into the next), and prints one table: every figure beside its baseline measured in the same
process, the ratio between the two, and the goal. A benchmark that fails, times out or
lacks an optional dependency gets one row saying so; the others still run. Progress goes to
stderr, the table to stdout. ``--quick``: fewer repetitions (for a smoke run). Exit status
1 if a benchmark failed (after the whole table), else 0.

The child process prints its rows as one JSON line starting with :data:`MARKER` on stdout;
anything else a benchmark prints there is ignored.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import subprocess
import sys
import time
import traceback
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from table import RATIO_NOTE, Row, render  # noqa: E402

MARKER = "BENCH-ROWS-JSON "
# a missing module of the project itself is a failure, not a missing optional dependency
OWN_MODULES = {"harvester", "states", "drivers", "sim_drivers", "calibration", "table", "timing"}


def discover(names: list[str] | None = None) -> list[Path]:
    """The ``bench_*.py`` scripts next to this file, sorted, or only those in ``names``
    (given as ``roi``, ``bench_roi`` or ``bench_roi.py``)."""
    found = sorted(HERE.glob("bench_*.py"))
    if not names:
        return found
    wanted = {n.removesuffix(".py").removeprefix("bench_") for n in names}
    chosen = [p for p in found if p.stem.removeprefix("bench_") in wanted]
    missing = wanted - {p.stem.removeprefix("bench_") for p in chosen}
    if missing:
        raise SystemExit(f"no such benchmark: {', '.join(sorted(missing))}")
    return chosen


def bench_name(path: Path) -> str:
    return path.stem.removeprefix("bench_")


def collect(path: Path, quick: bool) -> list[Row]:
    """Load ``path`` (by path, not as a package) and return its ``rows(quick)``; a failure
    becomes one error row (a missing optional dependency says which one)."""
    name = bench_name(path)
    try:
        spec = importlib.util.spec_from_file_location(f"_bench_{name}", path)
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        rows = list(module.rows(quick=quick))
        if not rows:
            return [Row.error(name, "failed: rows() returned no figures")]
        bad = [r for r in rows if not isinstance(r, Row)]
        if bad:
            return [Row.error(name, f"failed: rows() returned a {type(bad[0]).__name__}")]
        return rows
    except ModuleNotFoundError as exc:
        traceback.print_exc()
        top = (exc.name or "").split(".")[0]
        if top and top not in OWN_MODULES:
            return [Row.error(name, f"not run: optional dependency missing ({top})")]
        return [Row.error(name, f"failed: {type(exc).__name__}: {exc}")]
    except Exception as exc:
        traceback.print_exc()
        return [Row.error(name, f"failed: {type(exc).__name__}: {exc}")]


def run_benchmark(path: Path, quick: bool = False, timeout: float = 900.0) -> list[Row]:
    """``collect(path)`` in a child Python process; a crash, a timeout or output without
    rows becomes one error row."""
    name = bench_name(path)
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", str(path)]
    if quick:
        cmd.append("--quick")
    try:  # stderr passes through (progress, tracebacks); stdout carries the rows
        proc = subprocess.run(cmd, stdout=subprocess.PIPE, text=True, timeout=timeout,
                              cwd=HERE.parent)
    except subprocess.TimeoutExpired:
        return [Row.error(name, f"failed: timed out after {timeout:g} s")]
    payload = []
    for line in proc.stdout.splitlines():
        if line.startswith(MARKER):
            payload.append(line[len(MARKER):])
        else:
            print(line, file=sys.stderr)
    if proc.returncode != 0 or not payload:
        how = f"killed by signal {-proc.returncode}" if proc.returncode < 0 else (
            f"exit status {proc.returncode}")
        return [Row.error(name, f"failed: {how}, no figures")]
    try:
        return [Row.from_dict(d) for d in json.loads(payload[-1])]
    except (ValueError, TypeError) as exc:
        return [Row.error(name, f"failed: unreadable rows ({exc})")]


def header(quick: bool) -> str:
    mode = "quick run, fewer repetitions" if quick else "full run"
    return (f"Benchmarks ({mode}), {time.strftime('%Y-%m-%d %H:%M')}, {platform.node()}: "
            f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
            f"Python {platform.python_version()}. Each baseline was measured in the same "
            f"process as the figure beside it.")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="*", help="only these benchmarks (e.g. roi serial)")
    parser.add_argument("--quick", action="store_true", help="fewer repetitions")
    parser.add_argument("--timeout", type=float, default=900.0,
                        help="seconds per benchmark before it counts as failed (default 900)")
    parser.add_argument("--child", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child is not None:
        rows = collect(args.child, args.quick)
        sys.stdout.flush()
        print(MARKER + json.dumps([r.to_dict() for r in rows]), flush=True)
        return 0
    rows: list[Row] = []
    for path in discover(args.names):
        print(f"== {path.name} ...", file=sys.stderr, flush=True)
        t = time.perf_counter()
        got = run_benchmark(path, args.quick, args.timeout)
        print(f"== {path.name}: {len(got)} rows in {time.perf_counter() - t:.1f} s",
              file=sys.stderr, flush=True)
        rows += got
    print(header(args.quick))
    print()
    print(render(rows), end="")
    print()
    print(RATIO_NOTE)
    return 1 if any(is_failure(r) for r in rows) else 0


def is_failure(row: Row) -> bool:
    """An error row for a benchmark that failed (a missing optional dependency is not)."""
    return row.value is None and row.measure.startswith("failed")


if __name__ == "__main__":
    raise SystemExit(main())
