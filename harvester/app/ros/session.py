"""``--ros`` and ``--record`` on the command line: the options, the tap they build, and
the pause / resume / stop control of a single ``harvester run``."""

from __future__ import annotations

import argparse
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from harvester.config import Config
from harvester.errors import UsageError

#: Commands ``harvester run --ros`` serves (the daemon serves all of its own).
RUN_COMMANDS = ("status", "pause", "resume", "stop")


def add_options(p: argparse.ArgumentParser) -> None:
    """``--ros`` and ``--record FILE.mcap``."""
    p.add_argument("--ros", action="store_true",
                   help="publish ROS 2 topics over Zenoh (rmw_zenoh keys; [ros] section) "
                        "and serve the control commands as a Zenoh queryable")
    p.add_argument("--record", metavar="FILE.mcap",
                   help="record the ROS 2 messages, camera images, target clouds and tool "
                        "paths into an MCAP file")


def token_path(config: Config, control_path: str | Path | None = None) -> Path:
    """``ros.control_token_file``, else ``ros-control.token`` beside the control socket."""
    from harvester.app.ros.bridge import default_token_path

    if config.ros.control_token_file:
        return Path(config.ros.control_token_file).expanduser()
    return default_token_path(control_path)


def build_tap(args: argparse.Namespace, config: Config, handler: Any = None,
              token: Path | None = None, paused: Any = None) -> Any:
    """The tap for ``--ros`` / ``--record`` (``None`` when neither is given), started."""
    if not (getattr(args, "ros", False) or getattr(args, "record", None)):
        return None
    try:
        from harvester.app.ros.tap import Tap
    except ModuleNotFoundError as exc:
        raise UsageError(f"--ros and --record need the optional extra 'ros' ({exc.name} is "
                         "missing): pip install -e '.[ros]'") from None
    outputs: list[Any] = []
    try:
        if args.record:
            from harvester.app.cli.options import output_file
            from harvester.app.ros.recorder import RecorderProcess

            if not str(args.record).endswith(".mcap"):
                raise UsageError(f"--record {args.record}: expected a file name ending in .mcap")
            outputs.append(RecorderProcess(output_file(args.record, "--record"),
                                           config.ros.namespace,
                                           images=config.ros.record_images))
        if args.ros:
            from harvester.app.ros.bridge import Bridge

            outputs.append(Bridge(config.ros, handler, token).open())
    except BaseException:
        for out in outputs:
            out.close()
        raise
    return Tap(outputs, config.ros, paused=paused).start()


def chain(*hooks: Callable[..., None] | None) -> Callable[..., None] | None:
    """One hook calling each of ``hooks`` in turn (``None`` ones left out)."""
    present = [h for h in hooks if h is not None]
    if not present:
        return None
    if len(present) == 1:
        return present[0]

    def call(*args: Any) -> None:
        for h in present:
            h(*args)

    return call


class RunControl:
    """pause, resume, stop and status for one ``harvester run``: a pause holds the run at
    the next state entry or motion (the arm at rest), as the daemon's does."""

    def __init__(self) -> None:
        self.stop = threading.Event()
        self._running = threading.Event()
        self._running.set()
        self._lock = threading.Lock()
        self._status: dict[str, Any] = {"state": None, "attempt": None, "holding": None}

    def paused(self) -> bool:
        return not self._running.is_set()

    def command(self, request: dict[str, Any]) -> dict[str, Any]:
        cmd = request["cmd"]
        if cmd == "pause":
            self._running.clear()
        elif cmd == "resume":
            self._running.set()
        elif cmd == "stop":
            self.stop.set()
            self._running.set()
        elif cmd != "status":
            return {"ok": False, "error": f"harvester run does not serve {cmd!r} "
                                          f"(it serves: {', '.join(RUN_COMMANDS)})"}
        return {"ok": True, **self.status()}

    def status(self) -> dict[str, Any]:
        with self._lock:
            s = dict(self._status)
        s.update(paused=self.paused(), stopping=self.stop.is_set())
        return s

    def _hold(self, where: str) -> None:
        if self._running.is_set() or self.stop.is_set():
            return
        with self._lock:
            self._status["holding"] = where
        while not self._running.wait(0.1):
            if self.stop.is_set():
                break
        with self._lock:
            self._status["holding"] = None

    def on_enter(self, state: str, ctx: Any) -> None:
        with self._lock:
            self._status["state"] = state
            self._status["attempt"] = None if ctx.attempt is None else ctx.attempt.record_id
        self._hold(f"before state {state}")

    def before_motion(self, ctx: Any, path: Any) -> None:
        self._hold("before a motion")
