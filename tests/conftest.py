"""Fixtures shared by the test modules; test doubles and helpers live in :mod:`fakes`.

How the helpers import: ``tests/`` has no ``__init__.py``, so with pytest's default
``prepend`` import mode each test module and this conftest are imported as top-level
modules with their directory, ``tests/``, put first on ``sys.path``. That makes the
``tests/fakes/`` package importable as ``fakes`` from every test module and from here
(``from fakes.devices import FakeClock``); nothing is installed and no path is patched.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import pytest

if TYPE_CHECKING:
    from sim_drivers.robot import SimRobot

#: The scene most simulator tests run on: seed 3 of the sparse "Malling Centenary" cultivar.
STANDARD_SCENE = (3, "malling_centenary")


@pytest.fixture
def robot() -> SimRobot:
    """A fresh simulated robot on :data:`STANDARD_SCENE`, enabled and homed (what a
    controller does at start-up). A module may override it (``tests/test_sim_camera.py``
    shares one robot, not homed, across its module)."""
    from sim_drivers.robot import SimRobot  # only the tests that use it pay for MuJoCo

    r = SimRobot.from_seed(*STANDARD_SCENE)
    r.ready()
    return r
