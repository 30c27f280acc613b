"""The one-table benchmark runner (``benchmarks/run_all.py``): rendering and error rows.

No real benchmark runs here and nothing is timed: the rows are given, and the failing
benchmarks are tiny scripts written to a temporary folder. The modules are loaded by path
(``benchmarks`` is not a package; a pytest plugin shadows that name).
"""

from __future__ import annotations

import importlib.util
import json
import math
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"_test_{name}", BENCH / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


run_all = _load("run_all")  # puts benchmarks/ on sys.path, so ``table`` is importable
Row = run_all.Row
render = run_all.render
fmt_ratio = sys.modules["table"].fmt_ratio


def test_render_exact_markdown() -> None:
    rows = [
        Row("RoI counting", "count_blocks, float32", 3.5812, "ms", 261.5, "36 Open3D crops",
            "< 5 ms"),
        Row("serial", "achieved rate", 250.04, "Hz", 206.6, "sleep loop", "250 Hz",
            better="higher"),
        Row("trajectory", "path deviation (stop at corners)", 0.0, "mm", 3.991, "ruckig"),
        Row("sim", "peak RSS", 482.0, "MiB", 127.0, "after imports", better=""),
        Row("sim", "real-time factor", 3.85, "x", 5.79, "mj_step only", ">= 5x", "higher"),
        Row("roi", "no baseline", 6.19, "ms", None, "open3d missing", "< 5 ms"),
        Row("a|b", "jitter p99", math.nan, "ms", 2.5, "sleep loop"),
        Row.error("sim", "failed: RuntimeError: no 30-object\nscene"),
    ]
    assert render(rows) == (
        "| benchmark | measure | ours | baseline (same run) | ratio | goal |\n"
        "|---|---|---:|---|---:|---|\n"
        "| RoI counting | count_blocks, float32 | 3.58 ms | 262 ms (36 Open3D crops) | 73x "
        "| < 5 ms |\n"
        "| serial | achieved rate | 250 Hz | 207 Hz (sleep loop) | 1.2x | 250 Hz |\n"
        "| trajectory | path deviation (stop at corners) | 0 mm | 3.99 mm (ruckig) | ∞ |  |\n"
        "| sim | peak RSS | 482 MiB | 127 MiB (after imports) | — |  |\n"
        "| sim | real-time factor | 3.85x | 5.79x (mj_step only) | 0.66x | >= 5x |\n"
        "| roi | no baseline | 6.19 ms | open3d missing | — | < 5 ms |\n"
        "| a\\|b | jitter p99 | n/a | 2.5 ms (sleep loop) | — |  |\n"
        "| sim | failed: RuntimeError: no 30-object scene | — | — | — |  |\n"
    )


def test_ratio_direction_and_formatting() -> None:
    assert Row("b", "t", 2.0, "ms", 50.0).ratio() == 25.0  # lower is better: baseline / ours
    assert Row("b", "r", 5.0, "x", 10.0, better="higher").ratio() == 0.5
    assert Row("b", "t", 0.0, "ms", 0.0).ratio() is None
    assert [fmt_ratio(r) for r in (25.4, 6.02, 0.0612)] == ["25x", "6.0x", "0.061x"]
    with pytest.raises(ValueError):
        Row("b", "t", 1.0, better="faster")


def test_rows_survive_the_json_exchange() -> None:
    row = Row("b", "m", 1.5, "ms", math.nan, "base", "goal", "higher")
    back = Row.from_dict(json.loads(json.dumps(row.to_dict())))
    assert back.measure == "m" and back.better == "higher" and math.isnan(back.baseline_value)


def _script(tmp_path: Path, name: str, body: str) -> Path:
    path = tmp_path / f"bench_{name}.py"
    path.write_text(body)
    return path


def test_failing_benchmark_gives_its_error_row(tmp_path: Path, capsys) -> None:
    path = _script(tmp_path, "boom", "def rows(quick=False):\n    raise RuntimeError('boom')\n")
    assert run_all.collect(path, quick=True) == [Row.error("boom", "failed: RuntimeError: boom")]
    assert "RuntimeError: boom" in capsys.readouterr().err  # the traceback, for the reader


def test_missing_optional_dependency_says_which(tmp_path: Path) -> None:
    path = _script(tmp_path, "dep", "import no_such_module_xyz\n\ndef rows(quick=False):\n"
                   "    return []\n")
    [row] = run_all.collect(path, quick=False)
    assert row == Row.error("dep", "not run: optional dependency missing (no_such_module_xyz)")
    assert not run_all.is_failure(row)


def test_child_process_rows_and_crash(tmp_path: Path) -> None:
    good = _script(tmp_path, "good", (
        "from table import Row\n\n"
        "def rows(quick=False):\n"
        "    print('chatter on stdout is ignored')\n"
        "    return [Row('good', 'quick' if quick else 'full', 1.0, 'ms', 2.0, 'base')]\n"))
    assert run_all.run_benchmark(good, quick=True) == [
        Row("good", "quick", 1.0, "ms", 2.0, "base")]
    crash = _script(tmp_path, "crash", "import os\n\ndef rows(quick=False):\n    os._exit(3)\n")
    [row] = run_all.run_benchmark(crash)
    assert row == Row.error("crash", "failed: exit status 3, no figures")
    assert run_all.is_failure(row)


def test_main_prints_one_table_with_error_rows(tmp_path: Path, monkeypatch, capsys) -> None:
    ok = _script(tmp_path, "ok", "from table import Row\n\ndef rows(quick=False):\n"
                 "    return [Row('ok', 'm', 1.0, 'ms', 3.0, 'base')]\n")
    bad = _script(tmp_path, "bad", "def rows(quick=False):\n    raise ValueError('x')\n")
    monkeypatch.setattr(run_all, "discover", lambda names=None: [bad, ok])
    assert run_all.main(["--quick"]) == 1  # the table still comes, then a failing status
    out = capsys.readouterr().out
    assert "| bad | failed: ValueError: x | — | — | — |  |\n" in out
    assert "| ok | m | 1 ms | 3 ms (base) | 3.0x |  |\n" in out
    assert out.count("| benchmark | measure |") == 1


def test_every_benchmark_script_exposes_rows() -> None:
    # by reading the source only: importing them would pull in MuJoCo, Open3D, ...
    scripts = sorted(BENCH.glob("bench_*.py"))
    assert [p.stem for p in run_all.discover()] == [p.stem for p in scripts]
    for path in scripts:
        assert "\ndef rows(quick: bool = False" in path.read_text(), path.name
