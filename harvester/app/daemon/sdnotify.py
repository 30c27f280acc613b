"""systemd service notification (``sd_notify``) without a dependency.

systemd passes the address of its notification socket in ``NOTIFY_SOCKET``: a filesystem
path, or an abstract-namespace name written with a leading ``@`` (the socket name then
starts with a NUL byte). A message is one datagram of newline-separated ``KEY=VALUE``
assignments: ``READY=1``, ``RELOADING=1``, ``STOPPING=1``, ``WATCHDOG=1``,
``STATUS=<text>``, ``MAINPID=<pid>``. Without ``NOTIFY_SOCKET`` every call does nothing.

The watchdog interval comes in ``WATCHDOG_USEC`` (only for the process in
``WATCHDOG_PID``, when that is set); the service should ping at half of it.
"""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Mapping


def socket_address(value: str) -> str | bytes:
    """The ``AF_UNIX`` address for a ``NOTIFY_SOCKET`` value (``@name``: abstract)."""
    if value.startswith("@"):
        return b"\0" + value[1:].encode()
    return value


class Notifier:
    """Sends notifications to the service manager, if there is one.

    Sending never raises: a service manager that went away must not stop the robot. The
    first failure is remembered in :attr:`last_error`.
    """

    def __init__(self, environ: Mapping[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        self.address = env.get("NOTIFY_SOCKET") or None
        self.last_error: str | None = None
        self.watchdog_s: float | None = None
        usec = env.get("WATCHDOG_USEC")
        pid = env.get("WATCHDOG_PID")
        if usec and (not pid or pid == str(os.getpid())):
            try:
                self.watchdog_s = int(usec) / 1e6 if int(usec) > 0 else None
            except ValueError:
                self.watchdog_s = None
        self._sock: socket.socket | None = None

    @property
    def enabled(self) -> bool:
        return self.address is not None

    def send(self, **fields: str | int) -> bool:
        """Send ``KEY=VALUE`` lines (keyword names are upper-cased); True if sent."""
        if self.address is None:
            return False
        message = "\n".join(f"{k.upper()}={v}" for k, v in fields.items()).encode()
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
                self._sock.setblocking(False)  # never block the controller on the manager
            self._sock.sendto(message, socket_address(self.address))
        except OSError as exc:
            self.last_error = f"{self.address}: {exc}"
            return False
        return True

    def ready(self, status: str | None = None) -> bool:
        fields: dict[str, str | int] = {"READY": 1, "MAINPID": os.getpid()}
        if status:
            fields["STATUS"] = status
        return self.send(**fields)

    def reloading(self) -> bool:
        return self.send(
            RELOADING=1, MONOTONIC_USEC=int(time.clock_gettime(time.CLOCK_MONOTONIC) * 1e6)
        )

    def stopping(self, status: str | None = None) -> bool:
        fields: dict[str, str | int] = {"STOPPING": 1}
        if status:
            fields["STATUS"] = status
        return self.send(**fields)

    def watchdog(self) -> bool:
        return self.send(WATCHDOG=1)

    def status(self, text: str) -> bool:
        return self.send(STATUS=text.replace("\n", " "))

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
