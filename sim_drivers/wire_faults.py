"""Faults on the serial wire, and the firmware's end of that wire.

:class:`WireFaults` says which faults to inject, seeded: bit errors, dropped frames,
stalls and scripted unplug/replug. :class:`FaultyWire` applies the byte-level ones to one
direction. :class:`FaultyPty` is the device's end of the serial line: a pseudo-terminal
(``os.openpty``) behind a stable path (a symlink that survives a simulated unplug, like
``/dev/serial/by-id/...``), with the faults applied to the bytes in both directions, the
stalls holding them (then delivering them in order, ahead of anything newer: a wire never
reorders bytes) and the unplugs closing the pseudo-terminal for a while. It knows
nothing of frames: it hands the received bytes to a callback and sends what it is given.
"""

from __future__ import annotations

import os
import select
import tempfile
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from harvester.logs import get_logger

log = get_logger(__name__)


@dataclass(frozen=True)
class WireFaults:
    """Faults on the wire, applied to the bytes in both directions.

    ``bit_error_rate``: probability that any bit is flipped; ``drop_rate``: probability
    that a whole frame is lost; ``stall_rate``: stalls per second (Poisson), each holding
    every byte in both directions for ``stall_duration`` [s] and then delivering it;
    ``stall_at`` / ``disconnect_at``: scripted stalls / unplugs at these times [s] after
    the emulator starts; an unplug closes the pseudo-terminal for ``disconnect_duration``
    [s], then a new one appears at the same path. ``seed`` makes it reproducible.
    """

    bit_error_rate: float = 0.0
    drop_rate: float = 0.0
    stall_rate: float = 0.0
    stall_duration: float = 0.2
    stall_at: tuple[float, ...] = ()
    disconnect_at: tuple[float, ...] = ()
    disconnect_duration: float = 0.3
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("bit_error_rate", "drop_rate"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"WireFaults.{name} must be in [0, 1], got {value!r}")
        for name in ("stall_rate", "stall_duration", "disconnect_duration"):
            if getattr(self, name) < 0:
                raise ValueError(f"WireFaults.{name} must be >= 0, got {getattr(self, name)!r}")


class FaultyWire:
    """One direction of a faulty wire: drops whole frames and flips bits (stateful, since a
    frame may arrive in several chunks). Counts what it did."""

    def __init__(self, faults: WireFaults, rng: np.random.Generator) -> None:
        self.faults = faults
        self.rng = rng
        self._dropping: bool | None = None  # decision for the frame in progress
        self.frames_dropped = 0
        self.bits_flipped = 0

    def filter(self, data: bytes) -> bytes:
        """The bytes that come out of the wire for ``data`` going in."""
        if self.faults.drop_rate > 0:
            data = self._drop(data)
        if self.faults.bit_error_rate > 0 and data:
            data = self._flip(data)
        return data

    def _drop(self, data: bytes) -> bytes:
        out = bytearray()
        start = 0
        while start < len(data):
            if self._dropping is None:
                self._dropping = bool(self.rng.random() < self.faults.drop_rate)
                if self._dropping:
                    self.frames_dropped += 1
            end = data.find(b"\x00", start)
            stop = len(data) if end < 0 else end + 1
            if not self._dropping:
                out += data[start:stop]
            if end >= 0:
                self._dropping = None
            start = stop
        return bytes(out)

    def _flip(self, data: bytes) -> bytes:
        nbits = len(data) * 8
        count = int(self.rng.binomial(nbits, self.faults.bit_error_rate))
        if count == 0:
            return data
        buf = bytearray(data)
        for bit in self.rng.integers(0, nbits, size=count):
            buf[int(bit) // 8] ^= 1 << (int(bit) % 8)
        self.bits_flipped += count
        return bytes(buf)


class FaultyPty:
    """The device's end of the serial line: a pseudo-terminal with the faults of
    ``faults`` applied (see the module docstring).

    ``on_bytes(data)`` gets what arrives from the host, ``on_plug()`` is called whenever a
    (new) pseudo-terminal appears. Everything runs in the caller's thread: :meth:`poll`
    reads, :meth:`tick` carries out the scripted and random faults, :meth:`send` and
    :meth:`flush` write. ``stalls`` / ``unplugs`` count the faults injected, ``rx_bytes``
    / ``tx_bytes`` the bytes through the pseudo-terminal before the faults,
    ``tx_dropped`` what nobody read.
    """

    def __init__(self, faults: WireFaults, on_bytes: Callable[[bytes], None],
                 on_plug: Callable[[], None]) -> None:
        self.faults = faults
        self._on_bytes = on_bytes
        self._on_plug = on_plug
        rng = np.random.default_rng(np.random.SeedSequence([faults.seed, 0xF1F0]))
        self.wire_in = FaultyWire(faults, np.random.default_rng(rng.integers(2**63)))
        self.wire_out = FaultyWire(faults, np.random.default_rng(rng.integers(2**63)))
        self._rng = rng
        self.stalls = 0
        self.unplugs = 0
        self.tx_bytes = 0
        self.tx_dropped = 0
        self.rx_bytes = 0
        self._master: int | None = None
        self._slave: int | None = None
        self._txbuf = bytearray()
        self._held_in = bytearray()
        self._held_out = bytearray()
        self._stall_until = 0.0
        self._replug_at: float | None = None
        self._dir: Path | None = None
        self.device_path = ""  # set by open()
        self._scripted = sorted(
            [(t, "stall") for t in faults.stall_at]
            + [(t, "unplug") for t in faults.disconnect_at]
        )
        self._next_random_stall = self._draw_stall_gap()

    # ----- lifecycle ------------------------------------------------------------------

    def open(self) -> str:
        """Create the pseudo-terminal and its path; returns the path."""
        self._dir = Path(tempfile.mkdtemp(prefix="harvester-fw-"))
        self.device_path = str(self._dir / "tty")
        self._plug()
        return self.device_path

    def close(self) -> None:
        """Close the pseudo-terminal and remove its path (idempotent)."""
        self._unplug_now()
        if self._dir is None:
            return
        for name in ("tty", "tty.new"):
            try:
                (self._dir / name).unlink()
            except FileNotFoundError:
                pass
        try:
            self._dir.rmdir()
        except OSError:
            pass
        self._dir = None

    def _plug(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        assert self._dir is not None
        tmp = self._dir / "tty.new"
        try:
            tmp.unlink()
        except FileNotFoundError:
            pass
        os.symlink(os.ttyname(slave), tmp)
        os.replace(tmp, self.device_path)
        self._txbuf.clear()
        self._on_plug()

    def _unplug_now(self) -> None:
        for fd in (self._master, self._slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = None

    # ----- bytes ----------------------------------------------------------------------

    def poll(self, wait: float) -> bool:
        """Wait up to ``wait`` seconds for bytes from the host and hand them on; whether a
        pseudo-terminal is plugged in (if not, nothing waited)."""
        fd = self._master
        if fd is None:
            return False
        wfds = [fd] if self._txbuf else []
        try:
            readable, _, _ = select.select([fd], wfds, [], wait)
        except (OSError, ValueError):
            return True
        if not readable:
            return True
        try:
            data = os.read(fd, 65536)
        except BlockingIOError:
            return True
        except OSError:
            return True  # the host has no open handle yet (EIO): nothing to read
        self.rx_bytes += len(data)
        data = self.wire_in.filter(data)
        if time.monotonic() < self._stall_until:
            self._held_in += data
        else:
            # a wire never reorders: what a stall held goes first, also when the stall
            # ended after this loop's tick (the host may already have answered the first
            # frame sent after it, and its answer must not overtake what it sent before)
            self._release_held()
            self._on_bytes(data)
        return True

    def flush(self) -> None:
        """Write what is buffered, as far as the pseudo-terminal takes it."""
        fd = self._master
        if fd is None or not self._txbuf:
            return
        try:
            n = os.write(fd, self._txbuf)
        except BlockingIOError:
            n = 0
        except OSError:
            self._txbuf.clear()
            return
        del self._txbuf[:n]
        if len(self._txbuf) > 16384:  # nobody reads: the UART drops what does not fit
            self.tx_dropped += len(self._txbuf)
            self._txbuf.clear()

    def send(self, frame: bytes) -> None:
        """Send ``frame`` through the faults (nothing while unplugged)."""
        if self._master is None:
            return
        self.tx_bytes += len(frame)
        data = self.wire_out.filter(frame)
        if time.monotonic() < self._stall_until:
            self._held_out += data
        else:
            self._txbuf += self._held_out  # what a stall held goes out first
            self._held_out.clear()
            self._txbuf += data
            self.flush()

    # ----- faults in time -------------------------------------------------------------

    def tick(self, now: float, elapsed: float) -> bool:
        """Carry out the faults due at ``now`` (monotonic; ``elapsed`` seconds since the
        device started): scripted and random stalls and unplugs, the replug, the release
        of held bytes. Whether the pseudo-terminal is plugged in."""
        self._scripted_faults(now, elapsed)
        if self._replug_at is not None:
            if now < self._replug_at:
                return False
            self._replug_at = None
            self._plug()
        if now >= self._stall_until:
            self._release_held()
        return True

    def _release_held(self) -> None:
        """Deliver what a stall held, in both directions, ahead of anything newer."""
        if self._held_out:
            self._txbuf += self._held_out
            self._held_out.clear()
        if self._held_in:
            held_in, self._held_in = bytes(self._held_in), bytearray()
            self._on_bytes(held_in)

    def inject(self, kind: str, duration: float, now: float) -> None:
        """Start a ``"stall"`` or an ``"unplug"`` of ``duration`` seconds at ``now``."""
        log.info("wire_fault", kind=kind, duration=duration)
        if kind == "stall":
            self.stalls += 1
            self._stall_until = max(self._stall_until, now + duration)
        elif kind == "unplug":
            self.unplugs += 1
            self._unplug_now()
            self._replug_at = now + duration

    def _draw_stall_gap(self) -> float:
        rate = self.faults.stall_rate
        return float(self._rng.exponential(1.0 / rate)) if rate > 0 else float("inf")

    def _scripted_faults(self, now: float, elapsed: float) -> None:
        while self._scripted and self._scripted[0][0] <= elapsed:
            _, kind = self._scripted.pop(0)
            duration = (self.faults.stall_duration if kind == "stall"
                        else self.faults.disconnect_duration)
            self.inject(kind, duration, now)
        if elapsed >= self._next_random_stall:
            self._next_random_stall = elapsed + self._draw_stall_gap()
            self.inject("stall", self.faults.stall_duration, now)
