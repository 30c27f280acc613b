"""The travel to a target's entry point that rises on the way (``harvest.rise_on_the_way``):
the rule (``states.align.rise_on_the_way``) and the approach it gives on fake devices."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from test_machine import CONFIG, berry, make

from states.align import rise_on_the_way


@pytest.mark.parametrize(
    ("entry_z", "lowest", "expected"),
    [
        (0.200, 0.200, True),  # the lowest target itself
        (0.214, 0.200, True),  # 14 mm higher: 6 mm below the lowest bottom layer (0.220)
        (0.2151, 0.200, False),  # within the 5 mm margin of it
        (0.260, 0.200, False),  # the arc would rise into that layer
        (0.200, None, False),  # nothing detected: no knowledge, no rise on the way
    ],
)
def test_rising_on_the_way_stays_below_every_bottom_layer(entry_z, lowest, expected):
    assert rise_on_the_way(entry_z, lowest, 0.020) is expected


def _paths(tmp_path, rise: bool, spheres):
    config = dataclasses.replace(
        CONFIG, harvest=dataclasses.replace(CONFIG.harvest, rise_on_the_way=rise))
    _, _, m = make(tmp_path, spheres, config=config)
    paths: list[tuple[str, np.ndarray]] = []
    m.ctx.before_motion = lambda ctx, path: paths.append((ctx.history[-1], path.copy()))
    assert m.run() == "done"
    assert [res.success for res in m.ctx.results] == [True] * len(spheres)
    return m, [p for state, p in paths if state == "align"]


def test_the_approach_to_the_lowest_berry_rises_on_the_way(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    _, on = _paths(tmp_path / "a", True, [berry(0.0, 0.40, 0.30)])
    _, off = _paths(tmp_path / "b", False, [berry(0.0, 0.40, 0.30)])
    # off: across at the travel height, straight up, then the settled entry point (a move
    # of nothing here); on: one joint move that ends at the entry point
    assert len(off) == 3 and len(on) == 2
    assert off[0][-1][2] < off[1][-1][2]  # the straight rise after the joint move
    np.testing.assert_allclose(on[0][-1], off[1][-1], atol=1e-9)  # the same entry point
    assert on[0][0][2] < on[0][-1][2]  # rising on the way


def test_each_next_lowest_berry_is_approached_rising_on_the_way(tmp_path):
    # after the low berry is picked, the high one is the lowest left: its approach rises
    # on the way from the travel height below it
    m, paths = _paths(tmp_path, True, [berry(0.06, 0.40, 0.24), berry(-0.04, 0.42, 0.34)])
    assert len(paths) == 4  # two attempts, a joint move and the settled entry point each
    assert paths[0][-1][2] < paths[2][-1][2]
    assert m.ctx.lowest_entry is None  # the last detection found nothing
