"""Perception accuracy on the fixed list of seeded simulated frames (50 per cultivar)."""

from __future__ import annotations

import pytest

from harvester.app.evaluation.perception import GOALS, PERCEPTION_SEEDS, evaluate, format_reports


def test_the_seed_list_is_fixed():
    assert len(PERCEPTION_SEEDS) == 50 and PERCEPTION_SEEDS[0] == 7000


@pytest.mark.slow
@pytest.mark.parametrize("cultivar", ["murano", "malling_centenary"])
def test_accuracy_meets_the_goals(cultivar):
    report = evaluate(cultivar, PERCEPTION_SEEDS)
    print(format_reports([report]))
    assert report.tally.eligible >= 150  # enough ripe, visible berries to mean something
    failed = {k: report.figures[k] for k, ok in report.passes().items() if not ok}
    assert not failed, f"{cultivar}: {failed} (goals {GOALS})"
