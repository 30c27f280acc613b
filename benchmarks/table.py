"""One benchmark figure as plain data, and the Markdown table of many (imported as ``table``:
the scripts run as ``python benchmarks/<name>.py``, so this folder is on ``sys.path``).

Every ``bench_*.py`` exposes ``rows(quick: bool = False) -> list[Row]``; ``run_all.py``
collects them and prints :func:`render`'s table.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

COLUMNS = ("benchmark", "measure", "ours", "baseline (same run)", "ratio", "goal")
RATIO_NOTE = (
    "ratio: how many times better ours is than the baseline measured in the same run "
    "(baseline / ours where lower is better, ours / baseline where higher is better); "
    "> 1 means ours is better."
)


@dataclass(frozen=True)
class Row:
    """One measured figure beside its baseline from the same run.

    ``value`` is ``None`` for a row that only reports a benchmark that did not run (see
    :meth:`error`). ``better`` is ``"lower"`` or ``"higher"`` (which way is an improvement),
    or ``""`` where a ratio means nothing (then the ratio column stays empty).
    """

    benchmark: str
    measure: str
    value: float | None
    unit: str = ""
    baseline_value: float | None = None
    baseline_label: str = ""
    goal: str = ""
    better: str = "lower"

    def __post_init__(self) -> None:
        if self.better not in ("lower", "higher", ""):
            raise ValueError(f"better must be 'lower', 'higher' or '', got {self.better!r}")

    @classmethod
    def error(cls, benchmark: str, message: str) -> Row:
        """The row standing for a benchmark that failed or could not run."""
        return cls(benchmark, message, None, better="")

    def ratio(self) -> float | None:
        """How many times better ``value`` is than ``baseline_value`` (``None``: undefined)."""
        v, b = self.value, self.baseline_value
        if not self.better or v is None or b is None or math.isnan(v) or math.isnan(b):
            return None
        num, den = (b, v) if self.better == "lower" else (v, b)
        if den == 0:
            return math.inf if num > 0 else None
        return num / den

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> Row:
        return cls(**d)


def fmt_number(v: float | None) -> str:
    """Three significant digits, never in exponent form for benchmark-sized figures."""
    if v is None:
        return "—"
    if math.isnan(v):
        return "n/a"
    if math.isinf(v):
        return "∞" if v > 0 else "-∞"
    if v == 0:
        return "0"
    if abs(v) >= 100:
        return f"{v:.0f}"
    return f"{v:.3g}"


def fmt_ratio(r: float | None) -> str:
    if r is None:
        return "—"
    if math.isinf(r):
        return "∞"
    if r >= 10:
        return f"{r:.0f}x"
    return f"{r:.1f}x" if r >= 1 else f"{r:.2g}x"


def _cell(text: str) -> str:
    return " ".join(str(text).split()).replace("|", "\\|")


def _with_unit(v: float | None, unit: str) -> str:
    s = fmt_number(v)
    if not unit or v is None or math.isnan(v):
        return s
    return f"{s}{unit}" if unit in ("x", "%") else f"{s} {unit}"


def render(rows: list[Row]) -> str:
    """The Markdown table of ``rows`` (one line per row, in order), with a trailing newline."""
    lines = ["| " + " | ".join(COLUMNS) + " |", "|---|---|---:|---|---:|---|"]
    for r in rows:
        if r.value is None:
            ours = base = "—"
        else:
            ours = _with_unit(r.value, r.unit)
            base = "—" if r.baseline_value is None else _with_unit(r.baseline_value, r.unit)
        if r.baseline_label:
            base = r.baseline_label if base == "—" else f"{base} ({r.baseline_label})"
        cells = (r.benchmark, r.measure, ours, base, fmt_ratio(r.ratio()), r.goal)
        lines.append("| " + " | ".join(_cell(c) for c in cells) + " |")
    return "\n".join(lines) + "\n"
