"""Options shared by the ``harvester`` subcommands, and the checks of their values.

A value argparse cannot parse (``--seed abc``, an unknown ``--policy``) is argparse's own
error (the usage, then the message, exit status 2). A value it parses but that is out of
range (``--frames 0``) or an output path that cannot be written raises a
:class:`~harvester.errors.UserError` while the command line is parsed or before the command
does any work, printed as one line by :func:`harvester.app.cli.main.main`.
"""

from __future__ import annotations

import argparse
import math
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from harvester.errors import DataError, UsageError

#: A scene seed: numpy's seed sequences take any non-negative integer.
SEED_MIN = 0


class Names:
    """The names of a registry, read when first needed (so building the parser does not
    import the simulator or the policies): usable as argparse ``choices``."""

    def __init__(self, load: Callable[[], Any]) -> None:
        self._load = load

    def __iter__(self) -> Iterator[str]:
        return iter(list(self._load()))

    def __contains__(self, name: object) -> bool:
        return name in self._load()


def _cultivars() -> Any:
    from sim_drivers.params import CULTIVARS

    return CULTIVARS


def _policies() -> Any:
    from states.policies import POLICIES

    return POLICIES


CULTIVARS = Names(_cultivars)
POLICIES = Names(_policies)


class _Bounded(argparse.Action):
    """Stores (or, with ``many``, appends) an integer after checking ``lo <= value <= hi``
    (``None``: no bound); a value out of range is a :class:`UsageError` naming the option."""

    def __init__(self, *args: Any, lo: int | None = None, hi: int | None = None,
                 many: bool = False, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.lo, self.hi, self.many = lo, hi, many

    def __call__(self, parser: Any, namespace: argparse.Namespace, value: Any,
                 option: str | None = None) -> None:
        check_int(option or self.dest, value, self.lo, self.hi)
        if self.many:
            value = [*(getattr(namespace, self.dest, None) or []), value]
        setattr(namespace, self.dest, value)


class _Metres(argparse.Action):
    """Stores a float after checking it is finite, ``>= lo`` (``> lo`` when ``strict``)
    and ``<= hi`` (else a :class:`UsageError` naming the option: one line); a value that
    is not a number is argparse's error."""

    def __init__(self, *args: Any, lo: float = 0.0, hi: float | None = None,
                 strict: bool = False, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.lo, self.hi, self.strict = lo, hi, strict

    def __call__(self, parser: Any, namespace: argparse.Namespace, value: Any,
                 option: str | None = None) -> None:
        low = value > self.lo if self.strict else value >= self.lo
        if not (math.isfinite(value) and low and (self.hi is None or value <= self.hi)):
            want = f"{'>' if self.strict else '>='} {self.lo:g}"
            if self.hi is not None:
                want += f" and <= {self.hi:g}"
            raise UsageError(f"{option or self.dest}: expected a finite number {want}, "
                             f"got {value}")
        setattr(namespace, self.dest, value)


def add_metres(p: argparse.ArgumentParser, *flags: str, lo: float = 0.0,
               hi: float | None = None, strict: bool = False, **kwargs: Any) -> None:
    """A length option [m], checked as :class:`_Metres` says."""
    p.add_argument(*flags, type=float, action=_Metres, metavar="M", lo=lo, hi=hi,
                   strict=strict, **kwargs)


def check_int(name: str, value: int, lo: int | None = None, hi: int | None = None) -> int:
    """``value`` if it is within ``lo..hi``, else a :class:`UsageError` naming ``name``."""
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        if hi is None:
            want = f"at least {lo}"
        elif lo is None:
            want = f"at most {hi}"
        else:
            want = f"{lo}..{hi}"
        raise UsageError(f"{name}: expected an integer {want}, got {value}")
    return value


def add_int(p: argparse.ArgumentParser, *flags: str, lo: int | None = 1, hi: int | None = None,
            many: bool = False, **kwargs: Any) -> None:
    """An integer option checked against ``lo..hi`` when given (``many``: repeatable, the
    values in a list)."""
    p.add_argument(*flags, type=int, action=_Bounded, lo=lo, hi=hi, many=many, **kwargs)


def add_config(p: argparse.ArgumentParser) -> None:
    """``--config FILE`` after the subcommand too (the top-level one is the default)."""
    p.add_argument("--config", metavar="FILE", default=argparse.SUPPRESS)


def add_db(p: argparse.ArgumentParser) -> None:
    """``--db FILE``, the attempt database (default ``harvest.db``)."""
    p.add_argument("--db", default="harvest.db", help="attempt database (SQLite)")


def add_seed(p: argparse.ArgumentParser, help: str | None = "simulated scene seed",
             default: int | None = 1, flag: str = "--seed") -> None:
    add_int(p, flag, lo=SEED_MIN, default=default, help=help)


def add_cultivar(p: argparse.ArgumentParser, help: str | None = "simulated cultivar profile",
                 **kwargs: Any) -> None:
    kwargs.setdefault("default", "murano")
    p.add_argument("--cultivar", choices=CULTIVARS, help=help, **kwargs)


def add_policy(p: argparse.ArgumentParser, **kwargs: Any) -> None:
    kwargs.setdefault("default", "paper")
    p.add_argument("--policy", choices=POLICIES, **kwargs)


def add_workers(p: argparse.ArgumentParser, help: str | None = None) -> None:
    add_int(p, "--workers", lo=1, default=None, help=help)


# --------------------------------------------------------------------------------------
# Output paths
# --------------------------------------------------------------------------------------


def _cannot(path: Path, option: str, why: str) -> DataError:
    return DataError(f"{option} {path}: cannot write there: {why}")


def _probe(folder: Path, path: Path, option: str) -> None:
    """Create a scratch file in ``folder`` (and remove it): the one honest test that a
    file can be written there (permissions, read-only file systems, ACLs, root)."""
    try:
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as exc:
        raise _cannot(path, option, exc.strerror or str(exc)) from None


def _make_folder(folder: Path, path: Path, option: str) -> None:
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise _cannot(path, option, exc.strerror or str(exc)) from None


def output_dir(path: str | Path, option: str = "--out") -> Path:
    """The folder ``path``, created if missing and checked writable, else a
    :class:`DataError` naming it."""
    folder = Path(path)
    if folder.exists() and not folder.is_dir():
        raise _cannot(folder, option, "it is a file, not a folder")
    _make_folder(folder, folder, option)
    _probe(folder, folder, option)
    return folder


def output_file(path: str | Path, option: str = "--out") -> Path:
    """The file ``path`` (its folder created if missing), checked writable before any work
    is done, else a :class:`DataError` naming it."""
    out = Path(path)
    if out.is_dir():
        raise _cannot(out, option, "it is a folder")
    folder = out.parent
    _make_folder(folder, out, option)
    _probe(folder, out, option)
    if out.exists():
        try:
            with open(out, "ab"):
                pass
        except OSError as exc:
            raise _cannot(out, option, exc.strerror or str(exc)) from None
    return out


def write_text(path: Path, text: str, option: str = "--out") -> Path:
    """Write ``text`` to ``path``; a failure (a full disk) is a :class:`DataError`."""
    try:
        path.write_text(text)
    except OSError as exc:
        raise _cannot(path, option, exc.strerror or str(exc)) from None
    return path


def default_workers() -> int:
    """Processes for simulated work when ``--workers`` is not given: up to 4."""
    import os

    return max(1, min(4, os.cpu_count() or 1))
