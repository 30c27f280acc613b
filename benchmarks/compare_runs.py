"""Compare two ``harvester evaluate --out`` runs on the same seeds (``docs/effectiveness.md``).

    python benchmarks/compare_runs.py BASELINE/results.json CHANGED/results.json [--policy P]

Prints, for one policy (default ``paper``): whole-process successes over attempts of each
run with 95 % Wilson intervals; the paired difference in picks per scene (each scene's
successes, B - A) with a 95 % bootstrap interval over the scenes (4000 resamples, seed 0)
and how many scenes went up and down; the same for the damaged berries per scene; each
stage's rate (attempts with obstacles there that reached it) and the whole-process rate
with the pooled two-proportion z test of B against A (two-sided p; significant at 5 % when
p < 0.05); damage per attempt; mean time of a success.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path

import numpy as np

from harvester.app.stats import interval_text, two_proportion_z

STAGES = ("bottom", "central", "top")


def _attempts(path: Path, policy: str) -> list[dict]:
    data = json.loads(path.read_text())
    rows = data["attempts"].get(policy)
    if rows is None:
        raise SystemExit(f"{path}: no attempts of policy {policy!r}")
    return rows


def _stage(rows: list[dict], stage: str) -> tuple[int, int]:
    reached = [a for a in rows if a["obstacles"][stage] > 0 and stage in a["stage_success"]]
    return sum(a["stage_success"][stage] for a in reached), len(reached)


def _paired(a: list[dict], b: list[dict], key: str) -> tuple[np.ndarray, float, float]:
    """Each scene's sum of ``key`` over its attempts, B - A (the scenes of either run), and
    the 95 % bootstrap interval of their mean (4000 resamples, seed 0)."""
    sa, sb = Counter(), Counter()
    for x in a:
        sa[x["seed"]] += x[key]
    for x in b:
        sb[x["seed"]] += x[key]
    seeds = sorted(set(sa) | set(sb))
    d = np.array([sb[s] - sa[s] for s in seeds], dtype=float)
    rng = np.random.default_rng(0)
    means = d[rng.integers(0, len(d), (4000, len(d)))].mean(axis=1)
    lo, hi = np.percentile(means, [2.5, 97.5])
    return d, float(lo), float(hi)


def compare(a: list[dict], b: list[dict]) -> str:
    lines = []
    ka, na, kb, nb = sum(x["success"] for x in a), len(a), sum(x["success"] for x in b), len(b)
    lines.append(f"A: {ka}/{na} ({interval_text(ka, na)})   B: {kb}/{nb} ({interval_text(kb, nb)})")
    d, lo, hi = _paired(a, b, "success")
    lines.append(f"paired: {d.mean():+.2f} picks per scene (95 % {lo:+.2f} to {hi:+.2f}); "
                 f"{int((d > 0).sum())} scenes up, {int((d < 0).sum())} down, of {len(d)}")
    d, lo, hi = _paired(a, b, "damaged")
    lines.append(f"paired: {d.mean():+.2f} damaged berries per scene (95 % {lo:+.2f} to "
                 f"{hi:+.2f}); {int((d > 0).sum())} scenes up, {int((d < 0).sum())} down")
    lines.append("")
    lines.append("| figure | A | B | z | p (two-sided) |")
    lines.append("|---|---|---|---|---|")
    for name, (k1, n1), (k2, n2) in [
        *((f"{s} (attempts with obstacles there)", _stage(a, s), _stage(b, s)) for s in STAGES),
        ("whole-process", (ka, na), (kb, nb)),
    ]:
        z, p = two_proportion_z(k1, n1, k2, n2)
        r1 = f"{100 * k1 / n1:.1f} % ({k1}/{n1})" if n1 else "-"
        r2 = f"{100 * k2 / n2:.1f} % ({k2}/{n2})" if n2 else "-"
        lines.append(f"| {name} | {r1} | {r2} | {z:+.2f} | {p:.3f} |")
    dmg_a = sum(x["damaged"] for x in a) / na if na else 0.0
    dmg_b = sum(x["damaged"] for x in b) / nb if nb else 0.0
    ta = np.mean([x["manipulation_time_s"] for x in a if x["success"]] or [np.nan])
    tb = np.mean([x["manipulation_time_s"] for x in b if x["success"]] or [np.nan])
    lines.append("")
    lines.append(f"damage per attempt: A {dmg_a:.2f}, B {dmg_b:.2f}; "
                 f"mean time of a success: A {ta:.1f} s, B {tb:.1f} s")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("a", type=Path, help="the baseline's results.json")
    p.add_argument("b", type=Path, help="the changed run's results.json")
    p.add_argument("--policy", default="paper")
    args = p.parse_args(argv)
    print(compare(_attempts(args.a, args.policy), _attempts(args.b, args.policy)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
