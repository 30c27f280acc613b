"""The daemon's local control socket: JSON lines over a Unix domain stream socket.

No network port: the socket lives in a directory only its owner can enter (mode 0700) and
is itself mode 0600, so the file permissions keep every other user out; a connecting
peer's user id is checked as well (``SO_PEERCRED``: the daemon's own user or root only).

Each request is one JSON object on one line, ``{"cmd": "status"}``; each answer one JSON
object on one line, ``{"ok": true, ...}`` or ``{"ok": false, "error": "..."}``. A
connection may carry several requests. The commands are the daemon's (``status``,
``pause``, ``resume``, ``stop``, ``next``, ``reset``); see
:mod:`harvester.app.daemon.service`.

Nothing a client sends can take the server down or hold up another client: each client
has its own thread (at most :data:`MAX_CLIENTS`; one more is answered "busy"), a line is
at most :data:`MAX_LINE` bytes and :data:`MAX_DEPTH` levels deep (checked before
:func:`json.loads` could recurse), it must arrive whole within :data:`CLIENT_TIMEOUT_S`,
and every bad request gets a one-line error answer.
"""

from __future__ import annotations

import contextlib
import json
import os
import select
import socket
import stat
import struct
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

#: Longest request line, bytes.
MAX_LINE = 4096
#: Deepest nesting of arrays and objects in a request (``{"cmd": "status"}`` has 1).
MAX_DEPTH = 16
#: How long a client may take to send a whole line (from the connection, or from the
#: previous answer), s; an idle or dripping client is answered and closed after it.
CLIENT_TIMEOUT_S = 5.0
#: Clients served at once (a thread each); one more is answered "busy" and closed.
MAX_CLIENTS = 8

Handler = Callable[[dict[str, Any]], dict[str, Any]]


class ControlError(RuntimeError):
    """The control socket cannot be set up or reached; names the path and the problem."""


def default_socket_path() -> Path:
    """``$RUNTIME_DIRECTORY/control.sock`` under systemd, else in ``$XDG_RUNTIME_DIR``,
    else in ``/tmp/harvester-<uid>/``."""
    runtime = os.environ.get("RUNTIME_DIRECTORY")
    if runtime:
        return Path(runtime.split(":")[0]) / "control.sock"
    xdg = os.environ.get("XDG_RUNTIME_DIR")
    if xdg:
        return Path(xdg) / "harvester" / "control.sock"
    return Path(f"/tmp/harvester-{os.getuid()}") / "control.sock"


def secure_directory(path: Path) -> None:
    """Create ``path`` with mode 0700, or check that the existing directory is ours and
    closed to everybody else (an existing directory's mode is never changed: ``/tmp``
    given by mistake must not become private)."""
    existed = path.exists()
    try:
        path.mkdir(mode=0o700, parents=True, exist_ok=True)
        st = os.lstat(path)
    except OSError as exc:
        raise ControlError(f"{path}: cannot create the control directory: {exc}") from None
    if not stat.S_ISDIR(st.st_mode):
        raise ControlError(f"{path}: not a directory (a symbolic link is refused)")
    if st.st_uid != os.getuid():
        raise ControlError(f"{path}: owned by user {st.st_uid}, not by this user {os.getuid()}")
    mode = stat.S_IMODE(st.st_mode)
    if not existed and mode != 0o700:
        os.chmod(path, 0o700)  # our own new directory (a umask may have changed it)
    elif existed and mode & 0o077:
        raise ControlError(
            f"{path}: mode {mode:04o} lets other users in; the control directory must be 0700"
        )


def _peer_uid(conn: socket.socket) -> int | None:
    try:
        creds = conn.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
    except (OSError, AttributeError):  # pragma: no cover - not Linux
        return None
    _pid, uid, _gid = struct.unpack("3i", creds)
    return uid


def nesting_depth(line: bytes) -> int:
    """The deepest nesting of ``[`` and ``{`` in a JSON text, strings skipped (a
    ``RecursionError`` in :func:`json.loads` never gets a chance)."""
    depth = deepest = 0
    in_string = escaped = False
    for byte in line:
        if in_string:
            if escaped:
                escaped = False
            elif byte == 0x5C:  # backslash
                escaped = True
            elif byte == 0x22:  # quote
                in_string = False
        elif byte == 0x22:
            in_string = True
        elif byte in (0x5B, 0x7B):  # [ {
            depth += 1
            deepest = max(deepest, depth)
        elif byte in (0x5D, 0x7D):  # ] }
            depth -= 1
    return deepest


class ControlServer:
    """Serves ``handler(request) -> answer`` on a Unix socket: an accepting thread, and a
    thread for each client (at most ``max_clients`` at once), so a slow client never delays
    another's ``stop``. A bad request gets ``{"ok": false, "error": ...}`` and the server
    goes on; a client that does not send a whole line (of at most :data:`MAX_LINE` bytes)
    within ``line_timeout_s`` is answered and closed."""

    def __init__(
        self,
        path: str | Path,
        handler: Handler,
        log: Any = None,
        *,
        max_clients: int = MAX_CLIENTS,
        line_timeout_s: float = CLIENT_TIMEOUT_S,
    ) -> None:
        self.path = Path(path)
        self.handler = handler
        self.log = log
        self.max_clients = max_clients
        self.line_timeout_s = line_timeout_s
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._closing = threading.Event()
        self._clients_lock = threading.Lock()
        self._clients: set[socket.socket] = set()
        self._handler_lock = threading.Lock()  # one command at a time, as before

    def start(self) -> None:
        secure_directory(self.path.parent)
        self._remove_stale()
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            sock.bind(str(self.path))  # in a 0700 directory: nobody else can race us
            os.chmod(self.path, 0o600)
            sock.listen(16)
        except OSError as exc:
            sock.close()
            raise ControlError(f"{self.path}: cannot serve the control socket: {exc}") from None
        self._sock = sock
        self._thread = threading.Thread(target=self._serve, name="control", daemon=True)
        self._thread.start()

    def _remove_stale(self) -> None:
        try:
            st = os.lstat(self.path)
        except FileNotFoundError:
            return
        if not stat.S_ISSOCK(st.st_mode):
            raise ControlError(f"{self.path}: exists and is not a socket")
        probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            probe.connect(str(self.path))
        except OSError:
            os.unlink(self.path)  # left behind by a process that died
        else:
            raise ControlError(f"{self.path}: another daemon is serving this control socket")
        finally:
            probe.close()

    def _serve(self) -> None:
        assert self._sock is not None
        while not self._closing.is_set():
            try:
                ready, _, _ = select.select([self._sock], [], [], 0.2)
            except (OSError, ValueError):
                return
            if not ready:
                continue
            try:
                conn, _ = self._sock.accept()
            except OSError:
                continue
            with self._clients_lock:
                busy = len(self._clients) >= self.max_clients
                if not busy:
                    self._clients.add(conn)
            if busy:
                with conn:
                    conn.settimeout(0.5)
                    self._send(conn, {"ok": False, "error": f"busy: {self.max_clients} "
                                                            "clients connected; try again"})
                continue
            threading.Thread(target=self._client, args=(conn,), name="control-client",
                             daemon=True).start()

    def _client(self, conn: socket.socket) -> None:
        try:
            with conn:
                self._converse(conn)
        except Exception as exc:  # one client's trouble never takes the server down
            if self.log is not None:
                self.log.error("control_client_failed", error=repr(exc))
        finally:
            with self._clients_lock:
                self._clients.discard(conn)

    def _converse(self, conn: socket.socket) -> None:
        uid = _peer_uid(conn)
        if uid is not None and uid not in (os.getuid(), 0):
            conn.settimeout(0.5)
            self._send(conn, {"ok": False, "error": f"user {uid} may not control this daemon"})
            return
        buffer = b""
        deadline = time.monotonic() + self.line_timeout_s
        while not self._closing.is_set():
            left = deadline - time.monotonic()
            if left <= 0:
                conn.settimeout(0.5)
                self._send(conn, {"ok": False, "error": "timed out waiting for a request line "
                                                        f"({self.line_timeout_s:g} s)"})
                return
            conn.settimeout(left)  # the answer's send too: a client that never reads
            try:
                chunk = conn.recv(MAX_LINE + 1)
            except TimeoutError:
                continue
            except OSError:
                return
            if not chunk:
                return
            buffer += chunk
            while b"\n" in buffer:
                line, buffer = buffer.split(b"\n", 1)
                if line.strip():
                    self._send(conn, self._answer(line))
                    deadline = time.monotonic() + self.line_timeout_s
            if len(buffer) > MAX_LINE:
                self._send(conn, {"ok": False, "error": f"request longer than {MAX_LINE} bytes"})
                return

    def _answer(self, line: bytes) -> dict[str, Any]:
        if len(line) > MAX_LINE:
            return {"ok": False, "error": f"request longer than {MAX_LINE} bytes"}
        if nesting_depth(line) > MAX_DEPTH:
            return {"ok": False, "error": f"request nested deeper than {MAX_DEPTH} levels"}
        try:
            request = json.loads(line)
        except (ValueError, RecursionError) as exc:
            return {"ok": False, "error": f"not a JSON line: {exc}"}
        if not isinstance(request, dict) or not isinstance(request.get("cmd"), str):
            return {"ok": False, "error": 'expected an object like {"cmd": "status"}'}
        try:
            with self._handler_lock:
                return self.handler(request)
        except Exception as exc:  # a broken command must not take the server down
            if self.log is not None:
                self.log.error("control_command_failed", cmd=request.get("cmd"), error=repr(exc))
            return {"ok": False, "error": f"{type(exc).__name__}: {exc}"}

    @staticmethod
    def _send(conn: socket.socket, answer: dict[str, Any]) -> None:
        with contextlib.suppress(OSError, ValueError):
            conn.sendall(json.dumps(answer, sort_keys=True).encode() + b"\n")

    def close(self) -> None:
        self._closing.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        with self._clients_lock:
            clients = list(self._clients)
        for conn in clients:  # wake the client threads' recv
            with contextlib.suppress(OSError):
                conn.shutdown(socket.SHUT_RDWR)
        if self._sock is not None:
            self._sock.close()
            self._sock = None
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.path)


def read_line(sock: socket.socket) -> bytes:
    """Bytes from ``sock`` up to and with the first newline, or up to the end (an answer
    ends with one; ``b""``: closed before any answer)."""
    data = b""
    while not data.endswith(b"\n"):
        chunk = sock.recv(65536)
        if not chunk:
            break
        data += chunk
    return data


def request(path: str | Path, cmd: str, timeout: float = 5.0, **args: Any) -> dict[str, Any]:
    """Send one command to the daemon at ``path``; its answer."""
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.settimeout(timeout)
    try:
        sock.connect(str(path))
        try:
            sock.sendall(json.dumps({"cmd": cmd, **args}).encode() + b"\n")
        except (BrokenPipeError, ConnectionResetError):
            pass  # answered and closed before it read the request ("busy"): read why
        data = read_line(sock)
    except OSError as exc:
        raise ControlError(f"{path}: cannot reach the daemon: {exc}") from None
    finally:
        sock.close()
    try:
        return json.loads(data)
    except ValueError:
        raise ControlError(f"{path}: the daemon's answer is not JSON: {data[:200]!r}") from None
