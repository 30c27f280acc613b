"""One progress display for every long job: a ``tqdm`` bar on a terminal, plain periodic
lines otherwise, always on stderr (stdout stays the command's result).

    with Progress(200, "evaluate", "scenes") as bar:
        for job in jobs:
            ...
            bar.update(picked="11.9 %")
            bar.write("a line above the bar")   # never in the middle of the bar

Off a terminal (a pipe, a log file, CI) a line is written when the count crosses a tenth
of the total or :data:`EVERY_S` after the last one, and when the job ends::

    evaluate: 37/200 scenes, 1.2 scenes/min, 2 h 16 min left, picked 11.9 %

Log lines go through :func:`log_stream`, which writes whole lines above the bar, so the
two never interleave.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Iterable, Iterator
from typing import IO, Any, Generic, TypeVar

from tqdm import tqdm

__all__ = ["EVERY_S", "Progress", "log_stream"]

T = TypeVar("T")

#: Off a terminal: the longest time between two progress lines [s].
EVERY_S = 30.0


def _duration(s: float) -> str:
    if s < 59.5:
        return f"{s:.0f} s"
    if s < 3570:
        return f"{s / 60:.0f} min"
    h, m = divmod(round(s / 60), 60)
    return f"{h} h {m:02d} min"


def _rate(per_s: float, unit: str) -> str:
    if per_s >= 1:
        return f"{per_s:.1f} {unit}/s"
    if per_s * 60 >= 1:
        return f"{per_s * 60:.1f} {unit}/min"
    return f"{per_s * 3600:.1f} {unit}/h"


def _isatty(stream: Any) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


class Progress:
    """``total`` steps of ``unit`` (``None``: not known, a count without a time left) of the
    job ``desc``. ``update(n, **postfix)`` advances it, the ``postfix`` values (a running
    success rate) shown after the count as ``key value``. ``tty`` (default: whether
    ``stream`` is a terminal) picks the bar or the plain lines; ``clock`` times the plain
    lines."""

    def __init__(self, total: int | None, desc: str, unit: str = "steps", *,
                 stream: IO[str] | None = None, tty: bool | None = None,
                 clock: Callable[[], float] = time.monotonic, every_s: float = EVERY_S) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.desc, self.unit = desc, unit
        self.n = 0
        self.postfix: dict[str, Any] = {}
        self._total = total
        self._clock, self._every_s = clock, every_s
        self._t0 = self._last_t = clock()
        self._last_n: int | None = None  # the count of the last plain line
        self._last_tenth = 0
        self._bar: tqdm | None = None
        if _isatty(self.stream) if tty is None else tty:
            self._bar = tqdm(total=total, desc=desc, unit=unit, file=self.stream,
                             dynamic_ncols=True, mininterval=0.5, leave=True)

    # -- the count ----------------------------------------------------------------------

    @property
    def total(self) -> int | None:
        return self._total

    @total.setter
    def total(self, total: int | None) -> None:
        """A better estimate of the total (it may grow or shrink as the job goes)."""
        if total == self._total:
            return
        self._total = total
        self._last_tenth = int(10 * self.n / total) if total else 0
        if self._bar is not None:
            self._bar.total = total
            self._bar.refresh()

    def update(self, n: int = 1, **postfix: Any) -> None:
        """``n`` more steps done; ``postfix`` replaces the shown values it names."""
        self.n += n
        self.postfix.update(postfix)
        if self._bar is not None:
            if postfix:
                self._bar.set_postfix_str(self._postfix(), refresh=False)
            self._bar.update(n)
            return
        now = self._clock()
        tenth = int(10 * self.n / self._total) if self._total else 0
        done = self._total is not None and self.n >= self._total
        if done or tenth > self._last_tenth or now - self._last_t >= self._every_s:
            self._last_tenth = tenth
            self._emit(now)

    def track(self, items: Iterable[T]) -> _Tracked[T]:
        """``items``, iterable (and sized, if they are) as they are; one step each as the
        loop over them moves on from it."""
        return _Tracked(items, self)

    def write(self, text: str) -> None:
        """A line of text above the bar (off a terminal, just the line)."""
        if self._bar is not None:
            self._bar.write(text, file=self.stream)
        else:
            print(text, file=self.stream, flush=True)

    def close(self) -> None:
        """The end: the bar stays as it last was; off a terminal the last line is written
        if the count moved since the last one."""
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        elif self._last_n != self.n:
            self._emit(self._clock())

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        if exc_type is not None and self._bar is None:
            self._last_n = self.n  # a failed job ends with its error, not a progress line
        self.close()

    # -- the plain lines ----------------------------------------------------------------

    def _postfix(self) -> str:
        return ", ".join(f"{k} {v}" for k, v in self.postfix.items())

    def line(self, now: float) -> str:
        """The plain progress line at time ``now`` (of ``clock``)."""
        elapsed = max(0.0, now - self._t0)
        count = f"{self.n}/{self._total}" if self._total is not None else f"{self.n}"
        parts = [f"{self.desc}: {count} {self.unit}"]
        per_s = self.n / elapsed if elapsed > 0 else 0.0
        if per_s > 0:
            parts.append(_rate(per_s, self.unit))
        if self._total is not None and self.n >= self._total:
            parts.append(f"took {_duration(elapsed)}")
        elif self._total is not None and per_s > 0:
            parts.append(f"{_duration((self._total - self.n) / per_s)} left")
        if self.postfix:
            parts.append(self._postfix())
        return ", ".join(parts)

    def _emit(self, now: float) -> None:
        self._last_t, self._last_n = now, self.n
        print(self.line(now), file=self.stream, flush=True)


class _Tracked(Generic[T]):
    def __init__(self, items: Iterable[T], progress: Progress) -> None:
        self.items, self.progress = items, progress

    def __len__(self) -> int:
        return len(self.items)  # type: ignore[arg-type]

    def __iter__(self) -> Iterator[T]:
        for item in self.items:
            yield item
            self.progress.update()


class _LineSink:
    """A text stream that writes whole lines with :meth:`tqdm.write` (above any bar on
    the same stream); the rest of a line waits for its end. Without a ``stream`` it writes
    to whatever ``sys.stderr`` is at the time of each write (logging is configured once per
    process, and stderr may be replaced after that, e.g. by a test's capture)."""

    def __init__(self, stream: IO[str] | None) -> None:
        self._stream = stream
        self._pending = ""

    @property
    def stream(self) -> IO[str]:
        return self._stream if self._stream is not None else sys.stderr

    def write(self, text: str) -> int:
        *lines, self._pending = (self._pending + text).split("\n")
        for line in lines:
            tqdm.write(line, file=self.stream)
        return len(text)

    def flush(self) -> None:
        self.stream.flush()

    def isatty(self) -> bool:
        return _isatty(self.stream)


def log_stream(stream: IO[str] | None = None) -> IO[str]:
    """``stream`` (default stderr) for :func:`harvester.logs.configure_logging`: each log
    line is written whole, above a progress bar when one is shown."""
    return _LineSink(stream)  # type: ignore[return-value]
