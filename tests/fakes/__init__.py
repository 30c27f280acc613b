"""Test doubles and helpers shared by the test modules (not tests themselves).

* :mod:`fakes.devices`: a fake clock and a recording ``Arm`` (motion tests), a pick path;
* :mod:`fakes.cycle`: a perfect arm, a gripper sensing the spheres of a synthetic world and
  a camera ray-casting it (state-machine tests, no physics);
* :mod:`fakes.synthetic`: that tiny ray-cast scene and its camera;
* :mod:`fakes.link`: polling helper for the serial-link and serial-driver tests.

pytest puts ``tests/`` on ``sys.path`` (see ``tests/conftest.py``), so test modules import
these as ``from fakes.devices import ...``.
"""
