"""What the IR sensors can see of a berry (``states.sensing``), and the controller's
presence checks that follow from it (``harvest.presence_check``)."""

from __future__ import annotations

import dataclasses

import pytest
from test_machine import CONFIG, berry, compact, make

from states.sensing import ir_sees


@pytest.mark.parametrize(
    ("tool_z", "expected"),
    [
        (0.300, False),  # sensors at 0.260: below the berry's bottom (0.270)
        (0.314, False),  # 0.274: inside, but within the 5 mm margin of the bottom
        (0.3152, True),  # 0.2752: just more than the margin above the bottom
        (0.320, True),  # 0.280
        (0.3348, True),  # 0.2948: just more than the margin below the top
        (0.336, False),  # 0.296: within the margin of the top
        (0.400, False),  # 0.360: above the berry
    ],
)
def test_ir_sees_a_berry_where_its_body_spans_the_sensors(tool_z, expected):
    assert ir_sees(tool_z, 0.270, 0.300, 0.040, 0.005) is expected


def test_a_berry_shorter_than_twice_the_margin_is_never_seen():
    assert not any(ir_sees(z / 1000, 0.270, 0.279, 0.040, 0.005) for z in range(250, 400))


def low_and_blind(check: str, swallow_rise: float):
    return dataclasses.replace(
        CONFIG,
        harvest=dataclasses.replace(CONFIG.harvest, presence_check=check),
        separation=dataclasses.replace(CONFIG.separation, swallow_rise=swallow_rise),
    )


def test_a_berry_swallowed_below_the_sensors_is_taken_on_the_cameras_word(tmp_path):
    # fingertips 8 mm above a 30 mm berry: the IR sensors, 40 mm below them, are under it
    r, store, m = make(tmp_path, [berry(0.06, 0.40, 0.32), berry(-0.04, 0.42, 0.28)],
                       config=low_and_blind("when_visible", 0.008), blind=True)
    assert m.run() == "done"
    assert [res.success for res in m.ctx.results] == [True, True]
    assert "abort" not in m.ctx.history
    assert [a.failure_reason for a in store.attempts()] == [None, None]
    assert all(s.picked for s in r.world.spheres)


def test_a_berry_the_sensors_should_see_and_do_not_aborts_the_attempt(tmp_path):
    # fingertips 20 mm above the berry: the sensors are inside it, and see nothing
    _, store, m = make(tmp_path, [berry(0.06, 0.40, 0.32)],
                       config=low_and_blind("when_visible", 0.020), blind=True)
    assert m.run() == "done"
    assert [a.failure_reason for a in store.attempts()] == ["berry_not_entered"]


def test_always_checking_aborts_a_berry_swallowed_below_the_sensors(tmp_path):
    _, store, m = make(tmp_path, [berry(0.06, 0.40, 0.32)],
                       config=low_and_blind("always", 0.008), blind=True)
    assert m.run() == "done"
    assert [a.failure_reason for a in store.attempts()] == ["berry_not_entered"]
    assert compact(m.ctx.history)[-2:] == ["detect", "unload"]
