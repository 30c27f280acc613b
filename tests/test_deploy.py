"""The systemd unit (deploy/harvester.service): its settings, its sandbox's exposure as
``systemd-analyze security`` scores it, and that its ExecStart line starts the daemon."""

from __future__ import annotations

import contextlib
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
UNIT = ROOT / "deploy" / "harvester.service"
ANALYZE = shutil.which("systemd-analyze")
#: The exposure the sandbox must stay under (systemd's scale: 0 safe ... 10 unsafe).
MAX_EXPOSURE = 3.0

needs_analyze = pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze is not installed")


def read_unit(path: Path = UNIT) -> dict[str, dict[str, list[str]]]:
    """``{section: {key: [value, ...]}}``: systemd's syntax (a key may repeat, a line ending
    in a backslash goes on on the next one, ``#`` and ``;`` start comments)."""
    sections: dict[str, dict[str, list[str]]] = {}
    current: dict[str, list[str]] | None = None
    pending = ""
    for raw in path.read_text().splitlines():
        line = (pending + " " + raw.strip()) if pending else raw.strip()
        pending = ""
        if not line or line[0] in "#;":
            continue
        if line.endswith("\\"):
            pending = line[:-1].rstrip()
            continue
        if line.startswith("[") and line.endswith("]"):
            current = sections.setdefault(line[1:-1], {})
            continue
        assert current is not None, f"{path}: a setting before any section: {line!r}"
        key, _, value = line.partition("=")
        current.setdefault(key.strip(), []).append(value.strip())
    return sections


def _one(values: dict[str, list[str]], key: str) -> str:
    (value,) = values[key]
    return value


def test_the_systemd_unit_runs_the_daemon_as_a_notify_service():
    unit = read_unit()
    service = unit["Service"]
    assert _one(service, "Type") == "notify" and _one(service, "NotifyAccess") == "main"
    exec_start = _one(service, "ExecStart")
    assert " daemon " in exec_start
    assert "--control /run/harvester/control.sock" in exec_start
    assert _one(service, "ExecReload") == "/bin/kill -HUP $MAINPID"
    assert _one(service, "KillSignal") == "SIGTERM" and int(_one(service, "TimeoutStopSec")) >= 30
    assert int(_one(service, "WatchdogSec")) > 0 and _one(service, "Restart") == "on-failure"
    assert _one(service, "RuntimeDirectoryMode") == "0700"
    assert _one(service, "PrivateNetwork") == "yes"
    assert unit["Install"]["WantedBy"] == ["multi-user.target"]
    # The sandbox: no capabilities, closed devices but the serial ports and the camera.
    assert service["CapabilityBoundingSet"] == [""]
    assert _one(service, "DevicePolicy") == "closed"
    allowed = set(service["DeviceAllow"])
    assert {"char-ttyUSB rw", "char-ttyACM rw", "char-usb_device rw"} <= allowed
    assert "AF_INET" not in _one(service, "RestrictAddressFamilies")
    if ANALYZE:  # where systemd is installed: its own check, the missing install aside
        proc = subprocess.run(
            [ANALYZE, "verify", "--man=no", str(UNIT)],
            capture_output=True, text=True, timeout=60, check=False,
        )  # fmt: skip
        problems = [
            line
            for line in (proc.stdout + proc.stderr).splitlines()
            if line.strip() and "is not executable" not in line
        ]
        assert not problems, problems


@needs_analyze
def test_the_units_sandbox_exposure_is_at_most_3():
    proc = subprocess.run(
        [ANALYZE, "security", "--offline=true", "--no-pager", str(UNIT)],
        capture_output=True, text=True, timeout=60, check=False,
    )  # fmt: skip
    found = re.search(r"Overall exposure level for \S+: (\d+(?:\.\d+)?)", proc.stdout)
    assert found, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert float(found.group(1)) <= MAX_EXPOSURE, proc.stdout


def test_the_units_exec_start_line_starts_the_daemon(tmp_path):
    """ExecStart as written, with the installed binary replaced by this checkout's and the
    absolute directories moved under tmp_path: READY=1 arrives on NOTIFY_SOCKET, SIGTERM
    ends it with status 0."""
    harvester = Path(sys.executable).with_name("harvester")
    if not harvester.exists():
        pytest.skip(f"{harvester}: the package is not installed in this environment")
    argv = shlex.split(_one(read_unit()["Service"], "ExecStart"))
    assert argv[0] == "/opt/harvester/.venv/bin/harvester"
    moved = {"/etc/harvester/": tmp_path / "etc", "/var/lib/harvester/": tmp_path / "state",
             "/run/harvester/": tmp_path / "run"}  # fmt: skip
    (tmp_path / "state").mkdir()
    (tmp_path / "etc").mkdir()
    (tmp_path / "etc" / "robot.toml").write_text('[logging]\nformat = "json"\n')
    args = [str(harvester)]
    for arg in argv[1:]:
        for prefix, there in moved.items():
            if arg.startswith(prefix):
                arg = str(there / arg[len(prefix):])
        args.append(arg)
    args += ["--backend", "sim", "--start-paused"]  # no harvest: READY, then a stop
    notify = tmp_path / "notify.sock"
    with contextlib.closing(socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)) as sock:
        sock.bind(str(notify))
        sock.settimeout(1.0)
        env = {**os.environ, "NOTIFY_SOCKET": str(notify),
               "RUNTIME_DIRECTORY": str(tmp_path / "run"),
               "STATE_DIRECTORY": str(tmp_path / "state")}  # fmt: skip
        proc = subprocess.Popen(args, cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True)  # fmt: skip
        try:
            messages: list[str] = []
            deadline = time.monotonic() + 90
            while not any("READY=1" in m.split("\n") for m in messages):
                assert time.monotonic() < deadline and proc.poll() is None, messages
                with contextlib.suppress(TimeoutError):
                    messages.append(sock.recv(4096).decode())
            assert (tmp_path / "run" / "control.sock").exists()
            proc.send_signal(signal.SIGTERM)
            out, _ = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(10)
    assert proc.returncode == 0, out[-3000:]
    assert '"daemon_stopped"' in out and (tmp_path / "state" / "harvest.db").exists()
