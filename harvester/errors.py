"""Every error type of the project, in one tree.

    HarvesterError                       the root: anything the project raises on purpose
    +-- UserError                        a person can fix it: one line, exit status 2
    |   +-- UsageError                   a bad command-line argument
    |   +-- ConfigError                  a bad configuration or calibration file / key / value
    |   +-- DataError                    a bad input file: database, weights, dataset, ...
    +-- HardwareError                    a device could not do what was asked -> ``fault``
    |   +-- DeviceFault                  a device reported a fault (or sent nonsense)
    |   +-- EmergencyStop                the emergency stop is engaged
    +-- AttemptError                     one attempt cannot go on -> ``abort``, recorded
        +-- FrameError                   a camera frame that cannot be used

The command line prints a :class:`UserError` as ``harvester: error: <message>`` and exits
with status 2; anything else that escapes is a bug and shows its traceback. Inside the
state machine a :class:`HardwareError` leads to ``fault`` (brake, record, wait for a
reset) and an :class:`AttemptError` to ``abort`` (retreat, record the reason, next
target); nothing else is allowed to leave a state mid-attempt (see ``states.machine``).

``UserError`` is also a ``ValueError`` (it is a bad value a person gave), so code that
validates with ``ValueError`` keeps working; catch the specific type, never
``ValueError``, where a user error is meant.

This module imports nothing from the project: every layer may use it.
"""

from __future__ import annotations

#: Exit status of the command line for a :class:`UserError`.
EXIT_USAGE = 2


class HarvesterError(Exception):
    """The root of every error the project raises on purpose."""


# --------------------------------------------------------------------------------------
# A person can fix it
# --------------------------------------------------------------------------------------


class UserError(HarvesterError, ValueError):
    """Something a person gave is wrong: printed as one line, exit status 2."""


class UsageError(UserError):
    """A bad command-line value."""


class ConfigError(UserError):
    """A configuration problem a user can fix: names the source, the key and the problem."""

    def __init__(self, source: str, key: str | None, problem: str) -> None:
        self.source = source
        self.key = key
        self.problem = problem
        where = f"{source}: {key}: " if key else f"{source}: "
        super().__init__(where + problem)


class DataError(UserError):
    """An input file (database, weights, dataset, picture path) that cannot be used; the
    message names the file."""


class NetworkError(UserError):
    """A network session of the application cannot be opened (the optional extra ``ros``
    is missing, an endpoint is taken or not allowed, a token file cannot be written): one
    line naming what."""


class RosError(NetworkError):
    """The ROS 2 bridge or the recorder cannot start (``--ros``, ``--record``)."""


class CoordinatorError(NetworkError):
    """The arms' coordinator session cannot be opened (``harvester coordinator``)."""


# --------------------------------------------------------------------------------------
# Devices
# --------------------------------------------------------------------------------------


class HardwareError(HarvesterError, RuntimeError):
    """A device could not do what was asked (timeout, link lost, refused command)."""


class DeviceFault(HardwareError):
    """A device reported a fault, or sent what no working device sends (non-finite
    telemetry); the controller must go to its ``fault`` state."""


class EmergencyStop(HardwareError):
    """The emergency stop is engaged; nothing moves until it is released and reset."""


# --------------------------------------------------------------------------------------
# One attempt
# --------------------------------------------------------------------------------------


class AttemptError(HarvesterError):
    """The current attempt cannot go on (the arm is fine): the machine aborts it, retreats
    and records the reason."""


class FrameError(AttemptError, ValueError):
    """A camera frame that cannot be used: wrong shape or dtype, intrinsics that do not
    match it, no finite depth where it is needed."""
