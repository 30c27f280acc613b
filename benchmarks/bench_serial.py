"""Setpoint streaming at 250 Hz through a pseudo-terminal to the firmware emulator.

Run: ``.venv/bin/python benchmarks/bench_serial.py [--seconds 5] [--rate 250]``

The emulator (ideal arm and gripper, telemetry at 100 / 50 Hz) runs in a child process, as
firmware runs on its own microcontroller. The host streams setpoints through the real
``SerialLink`` and ``SerialArm`` with two schedulers, one after the other in the same run:

* baseline: ``time.sleep(period)`` after every setpoint (what a naive loop does);
* deadline: absolute deadlines, ``sleep`` until 1 ms before each, then spin.

For each it prints the achieved rate, the period jitter (|period - nominal|) at the host
(send times) and at the firmware (arrival times) as p50 / p99 / max in ms (goal: p99 under
2 ms), and the link throughput in both directions. ``rows()`` gives the deadline
scheduler's figures beside the baseline's to ``run_all.py`` (``make bench``).
"""

from __future__ import annotations

import argparse
import math
import multiprocessing as mp
import sys
import time
from collections.abc import Callable
from multiprocessing.connection import Connection
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from table import Row

from drivers.arm import SerialArm
from drivers.link import SerialLink
from harvester.config import ArmConfig, MotionConfig
from harvester.logs import configure_logging
from sim_drivers.firmware import (
    FirmwareEmulator,
    IdealArm,
    IdealGripper,
    Limits,
)


def _firmware(conn: Connection) -> None:
    configure_logging("json", "error")
    emu = FirmwareEmulator(IdealArm(), IdealGripper(),
                           limits=Limits.from_config(ArmConfig(), MotionConfig()),
                           record_setpoints=True)
    with emu:
        conn.send(emu.device_path)
        while conn.recv() != "stop":
            times, emu.setpoint_times = emu.setpoint_times, []
            conn.send((times, emu.setpoints_applied, emu.setpoints_filled,
                       emu.decoder.rejected_total, len(emu.violations)))
    conn.send("done")


def sleep_scheduler(period: float) -> Callable[[int, float], None]:
    def wait(i: int, start: float) -> None:
        time.sleep(period)

    return wait


def deadline_scheduler(period: float) -> Callable[[int, float], None]:
    def wait(i: int, start: float) -> None:
        deadline = start + (i + 1) * period
        coarse = deadline - time.monotonic() - 0.001
        if coarse > 0:
            time.sleep(coarse)
        while time.monotonic() < deadline:
            time.sleep(0)  # spin, but let the link's reader thread take the GIL

    return wait


def _jitter(times: list[float], period: float) -> tuple[float, float, float, float]:
    t = np.asarray(times)
    if t.size < 3:
        return (math.nan,) * 4
    d = np.diff(t)
    err = np.abs(d - period) * 1e3
    rate = (t.size - 1) / (t[-1] - t[0])
    return rate, float(np.percentile(err, 50)), float(np.percentile(err, 99)), float(err.max())


def run(scheduler: Callable[[int, float], None], arm: SerialArm, link: SerialLink,
        conn: Connection, seconds: float, rate: float) -> dict:
    period = 1.0 / rate
    n = int(seconds * rate)
    home = np.array(ArmConfig().home)
    amp, w = np.array([0.3, 0.3, 0.02]), 2 * math.pi * 0.5
    tx0, rx0 = link.stats.tx_bytes, link.stats.rx_bytes
    sent: list[float] = []
    start = time.monotonic()
    for i in range(n):
        t = i * period
        arm.send_setpoint(home + amp * np.sin(w * t), amp * w * np.cos(w * t),
                          -amp * w * w * np.sin(w * t))
        sent.append(time.monotonic())
        scheduler(i, start)
    elapsed = time.monotonic() - start
    time.sleep(0.2)
    conn.send("report")
    arrivals, _applied, filled, rejected, violations = conn.recv()
    return {
        "n": n,
        "received": len(arrivals),
        "host": _jitter(sent, period),
        "firmware": _jitter(arrivals, period),
        "tx": (link.stats.tx_bytes - tx0) / elapsed,
        "rx": (link.stats.rx_bytes - rx0) / elapsed,
        "rejected": rejected,
        "filled": filled,
        "violations": violations,
    }


def print_run(name: str, r: dict) -> None:
    hr, h50, h99, hmax = r["host"]
    fr, f50, f99, fmax = r["firmware"]
    print(f"{name:9s} host     {hr:7.1f} Hz  jitter p50 {h50:6.3f}  p99 {h99:6.3f}  "
          f"max {hmax:6.3f} ms")
    print(f"{'':9s} firmware {fr:7.1f} Hz  jitter p50 {f50:6.3f}  p99 {f99:6.3f}  "
          f"max {fmax:6.3f} ms   received {r['received']}/{r['n']}")
    print(f"{'':9s} link     host->fw {r['tx'] / 1e3:6.2f} kB/s  fw->host {r['rx'] / 1e3:6.2f} "
          f"kB/s  (rejected frames {r['rejected']}, filled {r['filled']}, limit violations "
          f"{r['violations']})")


def measure(seconds: float = 5.0, rate: float = 250.0,
            switch_interval: float = 0.0005) -> dict:
    """Both schedulers, one after the other, against one emulator child process: the device
    path and, per scheduler (``baseline``, ``deadline``), :func:`run`'s figures."""
    configure_logging("json", "error")
    sys.setswitchinterval(switch_interval)
    ctx = mp.get_context("fork")
    parent, child = ctx.Pipe()
    proc = ctx.Process(target=_firmware, args=(child,), daemon=True)
    proc.start()
    out: dict = {}
    try:
        out["path"] = parent.recv()
        with SerialLink(out["path"]) as link:
            arm = SerialArm(link)
            arm.enable()
            arm.home()
            period = 1.0 / rate
            out["baseline"] = run(sleep_scheduler(period), arm, link, parent, seconds, rate)
            out["deadline"] = run(deadline_scheduler(period), arm, link, parent, seconds, rate)
        parent.send("stop")
        parent.recv()
    finally:
        proc.join(timeout=5.0)
        if proc.is_alive():
            proc.terminate()
    return out


def rows(quick: bool = False, rate: float = 250.0) -> list[Row]:
    seconds = 2.0 if quick else 5.0
    m = measure(seconds, rate)
    ours, base = m["deadline"], m["baseline"]
    name = f"serial, {rate:g} Hz setpoints for {seconds:g} s"
    label = "time.sleep(period) loop"
    return [
        Row(name, "achieved rate at the firmware (deadline scheduler)", ours["firmware"][0],
            "Hz", base["firmware"][0], label, f"{rate:g} Hz", better="higher"),
        Row(name, "p99 period jitter at the firmware", ours["firmware"][2], "ms",
            base["firmware"][2], label, "< 2 ms"),
        Row(name, "p99 period jitter at the host", ours["host"][2], "ms", base["host"][2],
            label),
        Row(name, "throughput host -> firmware", ours["tx"] / 1e3, "kB/s", base["tx"] / 1e3,
            label, better="higher"),
        Row(name, "throughput firmware -> host", ours["rx"] / 1e3, "kB/s", base["rx"] / 1e3,
            label, better="higher"),
    ]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--rate", type=float, default=250.0)
    parser.add_argument("--switch-interval", type=float, default=0.0005,
                        help="CPython GIL switch interval [s] in both processes (default 0.5 ms"
                             "; CPython's own is 5 ms)")
    args = parser.parse_args()
    m = measure(args.seconds, args.rate, args.switch_interval)
    print(f"setpoint streaming at {args.rate:g} Hz for {args.seconds:g} s per scheduler "
          f"through {m['path']} (goal: firmware p99 jitter < 2 ms)")
    print_run("baseline", m["baseline"])
    print_run("deadline", m["deadline"])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
