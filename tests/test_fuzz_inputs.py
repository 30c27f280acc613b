"""Fuzzing what comes from outside: the control socket's lines, the configuration and the
calibration files. Every input is either accepted or refused with one line (a JSON error
answer, a ``ConfigError`` naming the file); nothing kills the server or escapes as another
exception, and the daemon still answers ``status`` and still stops afterwards."""

from __future__ import annotations

import json
import math
import socket
import tempfile
import threading
import time
import tomllib
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_config import VALID_CALIBRATION

from calibration.files import CalibrationError, load_calibration
from harvester.app.daemon.control import MAX_LINE, request
from harvester.app.daemon.service import COMMANDS
from harvester.config import Config, ConfigError, load_config
from harvester.errors import UserError

FUZZ = settings(max_examples=40, deadline=None,
                suppress_health_check=[HealthCheck.function_scoped_fixture])  # fmt: skip

# --------------------------------------------------------------------------------------
# The control socket of a real (paused, in-process) daemon
# --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def daemon():
    """A paused daemon serving its control socket; at the end, ``stop`` must still end it
    with status 0 (whatever the tests sent it)."""
    import io

    from harvester.app.daemon.platform import OperatorPlatform
    from harvester.app.daemon.service import Daemon

    with tempfile.TemporaryDirectory(prefix="harvester-fuzz-") as tmp:
        work = Path(tmp)
        d = Daemon(Config(), OperatorPlatform(0), db=work / "h.db",
                   control_path=work / "run" / "s", start_paused=True,
                   log_stream=io.StringIO())  # fmt: skip
        result: list[int] = []
        t = threading.Thread(target=lambda: result.append(d.run()), daemon=True)
        t.start()
        deadline = time.monotonic() + 30
        while not (d.control_path and d.control_path.exists()):
            assert time.monotonic() < deadline and t.is_alive(), "the daemon did not start"
            time.sleep(0.02)
        try:
            yield d
            assert request(d.control_path, "status", timeout=5.0)["ok"]
            assert request(d.control_path, "stop", timeout=5.0)["stopping"] is True
            t.join(30)
            assert result == [0] and not d.control_path.exists()
        finally:
            d.stop.set()
            t.join(10)


def _exchange(path: Path, payload: bytes) -> list[bytes]:
    """Send ``payload`` on a fresh connection; the answer lines until the server closes it
    or goes quiet."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(5.0)
        s.connect(str(path))
        try:
            s.sendall(payload)
            s.shutdown(socket.SHUT_WR)  # no more: the server answers what it got and closes
        except OSError:  # it closed first (a line too long): its answer is still there
            pass
        data = b""
        while True:
            try:
                chunk = s.recv(65536)
            except (TimeoutError, ConnectionResetError):
                break
            if not chunk:
                break
            data += chunk
    return data.splitlines()


def _check_one_answer(d, payload: bytes) -> dict[str, Any]:
    lines = _exchange(d.control_path, payload.replace(b"\n", b" ") + b"\n")
    assert len(lines) == 1, (payload[:80], lines[:3])
    answer = json.loads(lines[0])
    assert isinstance(answer, dict) and isinstance(answer["ok"], bool), answer
    if not answer["ok"]:
        assert isinstance(answer["error"], str) and answer["error"], answer
    assert request(d.control_path, "status", timeout=5.0)["ok"]  # still serving
    return answer


harmless = st.text(max_size=20).filter(lambda c: c not in COMMANDS or c == "status")
json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=4)
    | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=20,
)
wrong_shapes = json_values | st.builds(
    lambda cmd, extra: {**extra, "cmd": cmd}, harmless | json_values,
    st.dictionaries(st.text(max_size=8), json_values, max_size=3),
)


@FUZZ
@given(payload=st.binary(max_size=600))
def test_random_bytes_get_one_answer(daemon, payload):
    if payload.strip():
        _check_one_answer(daemon, payload)


@FUZZ
@given(depth=st.integers(1, 4000), opener=st.sampled_from([b"[", b"{", b'{"a":', b'["x",']),
       closed=st.booleans())  # fmt: skip
def test_deep_nesting_gets_one_answer(daemon, depth, opener, closed):
    body = opener * depth
    if closed:
        body += (b"]" if opener.startswith(b"[") else b"}") * depth
    _check_one_answer(daemon, body[: MAX_LINE - 1])


@FUZZ
@given(number=st.one_of(
    st.integers(1, 4000).map(lambda n: b"9" * n),
    st.integers(1, 400).map(lambda n: b"1e" + b"9" * n),
    st.sampled_from([b"NaN", b"Infinity", b"-Infinity", b"-0", b"1e-99999", b"0x10"]),
), where=st.sampled_from(['{"cmd": "status", "n": %s}', '{"cmd": %s}', "[%s]", "%s"]))
def test_huge_numbers_get_one_answer(daemon, number, where):
    line = where.encode().replace(b"%s", number)[: MAX_LINE - 1]
    answer = _check_one_answer(daemon, line)
    try:
        parsed = json.loads(line)
    except ValueError:
        parsed = None
    assert answer["ok"] == (isinstance(parsed, dict) and parsed.get("cmd") == "status")


@settings(max_examples=10, deadline=None)
@given(size=st.integers(MAX_LINE + 1, 64 * MAX_LINE), byte=st.sampled_from([b"x", b"[", b" "]))
def test_huge_lines_are_refused_in_one_line(daemon, size, byte):
    lines = _exchange(daemon.control_path, byte * size + b"\n")
    assert len(lines) == 1 and json.loads(lines[0])["ok"] is False, lines[:3]
    assert "longer than" in json.loads(lines[0])["error"]
    assert request(daemon.control_path, "status", timeout=5.0)["ok"]


@FUZZ
@given(value=wrong_shapes)
def test_valid_json_of_the_wrong_shape_gets_one_answer(daemon, value):
    payload = json.dumps(value).encode()
    answer = _check_one_answer(daemon, payload)
    accepted = isinstance(value, dict) and value.get("cmd") == "status"
    assert answer["ok"] == accepted, (value, answer)


# --------------------------------------------------------------------------------------
# The configuration and calibration loaders
# --------------------------------------------------------------------------------------

LOADERS = {"config": (load_config, ConfigError), "calibration": (load_calibration,
                                                                 CalibrationError)}


def _load_or_one_line_error(which: str, path: Path, content: bytes) -> None:
    load, error = LOADERS[which]
    path.write_bytes(content)
    try:
        load(path)
    except error as exc:
        msg = str(exc)
        assert isinstance(exc, UserError)
        assert msg.startswith(f"{path}: ") and len(msg.splitlines()) == 1, msg[:300]
    # anything else escapes and fails the test


def _toml(value: Any) -> str:
    """``value`` as a TOML inline value (our own writer: no dependency)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        return ("inf" if value > 0 else "-inf") if math.isinf(value) else repr(value)
    if isinstance(value, str):
        return json.dumps(value)  # a JSON string is a TOML basic string
    if isinstance(value, list):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{json.dumps(k)} = {_toml(v)}" for k, v in value.items()) + "}"
    return value.isoformat()  # a date or a date-time


def _document(tables: dict[str, Any]) -> str:
    lines = [f"{json.dumps(k)} = {_toml(v)}" for k, v in tables.items() if not isinstance(v, dict)]
    for name, table in tables.items():
        if isinstance(table, dict):
            lines.append(f"[{json.dumps(name)}]")
            lines += [f"{json.dumps(k)} = {_toml(v)}" for k, v in table.items()]
    return "\n".join(lines) + "\n"


toml_scalars = (
    st.booleans()
    | st.integers()
    | st.integers(-(10**400), 10**400)
    | st.floats()
    | st.text(max_size=12)
    | st.datetimes()
    | st.dates()
)
toml_values = st.recursive(
    toml_scalars,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner,
                                                                max_size=3),
    max_leaves=12,
)
CONFIG_KEYS = [(s, k) for s, sec in Config().__dict__.items() for k in sec.__dict__]
CAL_KEYS = [(t, k) for t, tab in tomllib.loads(VALID_CALIBRATION).items()
            if isinstance(tab, dict) for k in tab] + [("", "format")]  # fmt: skip


@pytest.fixture(scope="module")
def scratch():
    with tempfile.TemporaryDirectory(prefix="harvester-fuzz-") as d:
        yield Path(d)


@pytest.mark.parametrize("which", sorted(LOADERS))
@FUZZ
@given(content=st.binary(max_size=400))
def test_loaders_on_random_bytes(scratch, which, content):
    _load_or_one_line_error(which, scratch / "random.toml", content)


@pytest.mark.parametrize("which", sorted(LOADERS))
@FUZZ
@given(depth=st.integers(1, 3000), form=st.sampled_from(["x = {}", "x = {a = {}}", "[{}]",
                                                         "x = [{}1]"]))
def test_loaders_on_deep_nesting(scratch, which, depth, form):
    opener, closer = {"x = {}": ("[", "]"), "x = {a = {}}": ("{a = ", "}"),
                      "[{}]": ("a.", "b"), "x = [{}1]": ("[", "]")}[form]  # fmt: skip
    text = form.replace("{}", opener * depth + closer * depth, 1) if form != "[{}]" else (
        "[" + opener * depth + closer + "]")
    _load_or_one_line_error(which, scratch / "deep.toml", text.encode())


@pytest.mark.parametrize("which", sorted(LOADERS))
@FUZZ
@given(data=st.data(), number=st.one_of(
    st.integers(1, 6000).map(lambda n: "9" * n),
    st.integers(1, 6000).map(lambda n: "-1" + "0" * n),
    st.sampled_from(["nan", "-nan", "inf", "-inf", "1e400", "-1e400", "1e-400",
                     "0x7fffffffffffffffff"]),
))
def test_loaders_on_huge_numbers_and_nan(scratch, which, data, number):
    table, key = data.draw(st.sampled_from(CONFIG_KEYS if which == "config" else CAL_KEYS))
    base = "" if which == "config" else VALID_CALIBRATION
    doc = tomllib.loads(base)
    (doc.setdefault(table, {}) if table else doc)[key] = "NUMBER"
    text = _document(doc).replace('"NUMBER"', number)
    _load_or_one_line_error(which, scratch / "number.toml", text.encode())


@pytest.mark.parametrize("which", sorted(LOADERS))
@FUZZ
@given(data=st.data(), value=toml_values, extra=st.dictionaries(
    st.text(max_size=8), st.dictionaries(st.text(max_size=8), toml_values, max_size=3),
    max_size=2))
def test_loaders_on_random_toml_shapes(scratch, which, data, value, extra):
    table, key = data.draw(st.sampled_from(CONFIG_KEYS if which == "config" else CAL_KEYS))
    doc = {} if which == "config" else tomllib.loads(VALID_CALIBRATION)
    (doc.setdefault(table, {}) if table else doc)[key] = value
    if data.draw(st.booleans()):
        doc.update(extra)  # unknown (or replaced) sections
    _load_or_one_line_error(which, scratch / "shape.toml", _document(doc).encode())


def test_the_valid_calibration_loads(scratch):
    path = scratch / "valid.toml"
    path.write_text(VALID_CALIBRATION)
    assert load_calibration(path).intrinsics.width == 1280
