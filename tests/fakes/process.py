"""A ``harvester`` command in a subprocess, its JSON log lines collected as they come (for
the daemon's and the coordinator's process tests)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path


class LoggedProcess:
    """``python -m harvester.app.cli ARGV`` in ``cwd``: every stdout line that is a JSON
    object is an event (``events``), any other line goes to ``other``; so do the stderr
    lines, unless ``json_stderr``, when they are read like stdout's."""

    EVENT_TIMEOUT = 120.0
    WAIT_TIMEOUT = 90.0

    def __init__(self, argv: Sequence[str], *, cwd: Path, env: dict | None = None,
                 json_stderr: bool = False) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "harvester.app.cli", *argv],
            cwd=cwd, env={**os.environ, **(env or {})},
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.events: list[dict] = []
        self.other: list[str] = []
        self.cond = threading.Condition()
        self._threads = [
            threading.Thread(target=self._read, args=(self.proc.stdout, True), daemon=True),
            threading.Thread(target=self._read, args=(self.proc.stderr, json_stderr),
                             daemon=True),
        ]
        for t in self._threads:
            t.start()

    def _read(self, stream, parse: bool) -> None:
        for line in stream:
            event = None
            if parse:
                try:
                    event = json.loads(line)
                except ValueError:
                    pass
            with self.cond:
                if isinstance(event, dict):
                    self.events.append(event)
                else:
                    self.other.append(line)
                self.cond.notify_all()

    def wait_for(self, pred: Callable[[dict], bool], timeout: float | None = None,
                 after: int = 0) -> dict:
        """The first event from index ``after`` on that ``pred`` accepts (waiting for it);
        an ``AssertionError`` naming the last lines when the time is up or the process
        ended without it."""
        deadline = time.monotonic() + (self.EVENT_TIMEOUT if timeout is None else timeout)
        with self.cond:
            while True:
                for e in self.events[after:]:
                    if pred(e):
                        return e
                left = deadline - time.monotonic()
                if left <= 0 or (self.proc.poll() is not None and not self._more()):
                    raise AssertionError(
                        f"no matching event; last: {self.events[-5:]}; other: {self.other[-10:]}"
                    )
                self.cond.wait(min(left, 0.5))

    def _more(self) -> bool:
        return any(t.is_alive() for t in self._threads)

    def event(self, name: str, timeout: float | None = None, after: int = 0, **match) -> dict:
        return self.wait_for(
            lambda e: e.get("event") == name and all(e.get(k) == v for k, v in match.items()),
            timeout, after)

    def names(self) -> list[str]:
        with self.cond:
            return [e.get("event") for e in self.events]

    def signal(self, sig: int) -> None:
        self.proc.send_signal(sig)

    def wait(self, timeout: float | None = None) -> int:
        rc = self.proc.wait(self.WAIT_TIMEOUT if timeout is None else timeout)
        for t in self._threads:
            t.join(5)
        return rc

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)
