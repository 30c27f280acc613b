"""The ROS 2 bridge's cost: JointState messages per second, and the control loop's jitter
with and without the bridge, side by side in the same run.

Run: ``.venv/bin/python benchmarks/bench_ros.py [--quick]``

* Throughput: the tap's publisher thread builds, serializes (rosbags CDR) and publishes
  (Zenoh, loopback) JointState messages as fast as it can, to a subscriber in a child
  process that counts what arrives; baseline: a bare Zenoh ``put`` of the same bytes (no
  building, no serializing).
* Costs: the CPU time (``time.thread_time``) the hook takes from the control thread each
  cycle, and the publisher thread's per joint state (these do not count the machine's
  other load, which the jitter figures do).
* Jitter: the real :class:`~harvester.motion.executor.TrajectoryExecutor` streams a
  trajectory at 250 Hz on the real clock to an ideal in-memory arm; the period jitter is
  ``|interval between cycles - 1/250 s|``. Three conditions, interleaved in rounds so load
  on the machine hits them alike: no bridge (baseline), the bridge with its default
  JointState rate (50 Hz, every 5th cycle), and the bridge at the full control rate
  (250 Hz), and, for the recorder, the bridge at 50 Hz with ``--record``'s recorder
  process taking a 1280x720 RGB-D capture every 0.5 s. Each bridge run publishes to the
  child subscriber. The p99 is the median of
  the rounds' p99s (the pooled p99 and the max are printed too). Goal: the bridge adds at
  most 0.3 ms to the p99 jitter.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import sys
import tempfile
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from table import Row

from harvester.config import Config, config_from_mapping
from harvester.geometry import Transform
from harvester.hardware import JointState
from harvester.logs import configure_logging
from harvester.motion.executor import TrajectoryExecutor
from harvester.motion.planner import TrajectoryPlanner
from harvester.motion.scara import ScaraKinematics

RATE_HZ = 250.0
GOAL_ADDED_MS = 0.3


class IdealArm:
    """Follows every setpoint at once (no physics: the loop's own cost is measured)."""

    def __init__(self, q: np.ndarray) -> None:
        self.q = np.array(q, dtype=float)
        self.v = np.zeros(3)

    def enable(self) -> None: ...
    def disable(self) -> None: ...
    def home(self) -> None: ...
    def stop(self) -> None: ...

    def read_state(self) -> JointState:
        return JointState(self.q, self.v, time.monotonic(), enabled=True, homed=True)

    def send_setpoint(self, position, velocity, acceleration) -> None:
        self.q, self.v = position, velocity


def _subscriber(endpoint: str, conn) -> None:
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", f'["{endpoint}"]')
    conf.insert_json5("connect/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    counts = {"joint": 0, "other": 0}

    def on(sample) -> None:
        counts["joint" if "/joint_states/" in str(sample.key_expr) else "other"] += 1

    with zenoh.open(conf) as session:
        session.declare_subscriber("0/**", on)
        conn.send("ready")
        while True:
            msg = conn.recv()
            if msg == "stop":
                break
            conn.send(dict(counts))


class Child:
    def __init__(self, endpoint: str) -> None:
        ctx = mp.get_context("fork")  # before any Zenoh session of this process
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_subscriber, args=(endpoint, child), daemon=True)
        self.proc.start()
        assert self.conn.recv() == "ready"

    def counts(self) -> dict:
        self.conn.send("counts")
        return self.conn.recv()

    def close(self) -> None:
        self.conn.send("stop")
        self.proc.join(10)


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _config(subscriber: str, rate: float) -> Config:
    """A bridge on a free loopback port, connecting to the subscriber's endpoint."""
    return config_from_mapping({"ros": {
        "listen": f"tcp/127.0.0.1:{_free_port()}", "connect": [subscriber],
        "joint_state_rate_hz": rate, "queue_size": 100000, "diagnostics_rate_hz": 10.0}})


def _connected(child: Child, timeout: float = 20.0) -> None:
    """Wait until a new tap's diagnostics reach the subscriber (it is connected)."""
    before = child.counts()["other"]
    deadline = time.monotonic() + timeout
    while child.counts()["other"] <= before:
        if time.monotonic() > deadline:
            raise RuntimeError("the subscriber never heard the bridge")
        time.sleep(0.01)


def _fake_ctx(config: Config, arm: IdealArm) -> SimpleNamespace:
    kin = ScaraKinematics.from_config(config.arm)
    devices = SimpleNamespace(arm=arm, clock=time.monotonic, name="bench",
                              camera_to_arm=Transform.about_z(0.1, [0.0, -0.05, 0.15]))
    return SimpleNamespace(devices=devices, kinematics=kin, frame=None, attempt=None,
                           results=[], fault=None, config=config, run_id=0)


def _wait_received(child: Child, n: int, timeout: float = 30.0) -> int:
    deadline = time.monotonic() + timeout
    got = child.counts()["joint"]
    while got < n and time.monotonic() < deadline:
        time.sleep(0.01)
        got = child.counts()["joint"]
    return got


def throughput(endpoint: str, child: Child, n: int) -> dict:
    """JointState messages per second through the tap (build + CDR + put), and a bare put
    of the same bytes."""
    from harvester.app.ros import messages as m
    from harvester.app.ros.bridge import Bridge
    from harvester.app.ros.tap import Tap

    config = _config(endpoint, 10000.0)
    tap = Tap([Bridge(config.ros).open()], config.ros).start()
    _connected(child)
    arm = IdealArm([0.1, 1.2, 0.05])
    ctx = _fake_ctx(config, arm)
    items = [("joint", tap._stamp(), np.array([0.1, 1.2, 0.05 + 1e-6 * i]), np.zeros(3),
              {"arm_enabled": True}) for i in range(n)]
    tap.on_start(ctx)
    while tap.sent["joint_states"] < 1:  # on_start publishes one
        time.sleep(0.001)
    base = _wait_received(child, child.counts()["joint"] + 1, 5.0)
    t0 = time.perf_counter()
    for item in items:
        tap._queue.put(item)
    while tap.sent["joint_states"] < n + 1:
        time.sleep(0.0005)
    tap_s = time.perf_counter() - t0
    got = _wait_received(child, base + n) - base
    tap.close()  # closes the bridge too
    # baseline: a bare put of one message's bytes, n times
    bridge = Bridge(config.ros).open()
    time.sleep(1.0)  # connected (no tap here to tell)
    data = m.serialize(m.joint_state(0, [0.1, 1.2, 0.05], [0, 0, 0]), m.JOINT_STATE)
    pub = bridge._publishers[m.JOINTS]
    base = child.counts()["joint"]
    t0 = time.perf_counter()
    for _ in range(n):
        pub.put(data)
    put_s = time.perf_counter() - t0
    got_put = _wait_received(child, base + n) - base
    bridge.close()
    return {"tap_rate": n / tap_s, "put_rate": n / put_s, "received": got,
            "received_put": got_put, "n": n}


def _trajectory(config: Config, seconds: float):
    kin = ScaraKinematics.from_config(config.arm)
    planner = TrajectoryPlanner.from_config(config.motion, kin)
    a, b = np.array([0.25, 0.25, 0.10]), np.array([-0.15, 0.35, 0.25])
    legs = max(1, int(seconds / 1.2))
    points = [a if i % 2 == 0 else b for i in range(legs + 1)]
    return planner.plan(np.array(points)), kin


#: A camera capture every this many seconds in the recorder condition.
CAPTURE_S = 0.5


def _frames(config: Config) -> list:
    """Two 1280x720 RGB-D frames with some structure (noise would not compress)."""
    from harvester.hardware import CameraIntrinsics, RGBDFrame

    c = config.camera
    k = CameraIntrinsics(c.width, c.height, c.fx, c.fy, c.cx, c.cy)
    v, u = np.mgrid[0:c.height, 0:c.width]
    out = []
    for shift in (0, 40):
        rgb = np.stack([(u + shift) % 256, v % 256, (u + v) % 256], axis=-1).astype(np.uint8)
        depth = (0.3 + 0.0002 * ((u + shift) % 500)).astype(np.float32)
        out.append(RGBDFrame(rgb, depth, k, 0.0))
    return out


def _drained(tap, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while (tap._deferred or not tap._queue.empty()) and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(0.3)  # the last item in hand, and the recorder process's writing


def _capture(tap, frames: list, stop: threading.Event) -> None:
    i = 0
    while not stop.wait(CAPTURE_S):
        tap._put(("frame", tap._stamp(), frames[i % len(frames)]))
        i += 1


def loop_jitter(config: Config, trajectory, kin, tap=None) -> np.ndarray:
    """Run ``trajectory`` on the real clock; the cycle intervals' deviation from 1/rate, ms."""
    arm = IdealArm(trajectory.start_position)
    executor = TrajectoryExecutor(arm, config.motion)
    stamps: list[float] = []
    ctx = _fake_ctx(config, arm)
    if tap is not None:
        tap.on_start(ctx)
        on_cycle = tap.on_cycle
        costs = tap.cycle_costs

        def monitor(info):
            stamps.append(time.perf_counter())
            t = time.thread_time()  # CPU time of this thread: not the machine's other load
            on_cycle(ctx, info)
            costs.append(time.thread_time() - t)
    else:
        def monitor(info):
            stamps.append(time.perf_counter())
    result = executor.execute(trajectory, monitor)
    assert result.completed, result.reason
    return np.abs(np.diff(stamps) - 1.0 / RATE_HZ) * 1e3


def jitter(endpoint: str, child: Child, rounds: int, seconds: float) -> dict:
    from harvester.app.ros.bridge import Bridge
    from harvester.app.ros.recorder import RecorderProcess
    from harvester.app.ros.tap import Tap

    base_config = config_from_mapping({"motion": {"control_rate_hz": RATE_HZ}})
    trajectory, kin = _trajectory(base_config, seconds)
    runs: dict[str, list[np.ndarray]] = {"none": [], "50": [], "250": [], "rec": []}
    taps = {}
    scratch = tempfile.TemporaryDirectory()
    for rate in ("50", "250", "rec"):
        cfg = _config(endpoint, 250.0 if rate == "250" else 50.0)
        outputs = [Bridge(cfg.ros).open()]
        if rate == "rec":  # and the recorder, as --record runs it (its own process)
            outputs.append(RecorderProcess(Path(scratch.name) / "bench.mcap"))
        tap = Tap(outputs, cfg.ros)
        tap.cycle_costs, tap.item_costs = [], []  # what the hook and the thread cost
        handle = tap._handle

        def timed(item, handle=handle, costs=tap.item_costs):
            t = time.thread_time()  # the thread's CPU time: what it takes from the loop
            handle(item)
            if item[0] == "joint":
                costs.append(time.thread_time() - t)

        tap._handle = timed
        taps[rate] = (cfg, tap.start())
        _connected(child)
    published = {"50": 0, "250": 0, "rec": 0}
    frames = _frames(base_config)
    loop_jitter(base_config, trajectory, kin)  # warm-up
    order = ["none", *taps]
    for r in range(rounds):
        # each round in another order, so no condition always follows another's leftovers
        for name in order[r % len(order):] + order[:r % len(order)]:
            if name == "none":
                runs["none"].append(loop_jitter(base_config, trajectory, kin))
                continue
            _cfg, tap = taps[name]
            before = tap.sent["joint_states"]
            stop = threading.Event()
            if name == "rec":  # a capture every CAPTURE_S while the arm moves
                threading.Thread(target=_capture, args=(tap, frames, stop), daemon=True).start()
            runs[name].append(loop_jitter(base_config, trajectory, kin, tap))
            stop.set()
            published[name] += tap.sent["joint_states"] - before
            _drained(tap)  # the held-back images go out before the next condition runs
    costs = {rate: {"hook_us": [1e6 * float(np.percentile(t.cycle_costs, q)) for q in (50, 99)],
                    "thread_us": [1e6 * float(np.percentile(t.item_costs, q)) for q in (50, 99)]}
             for rate, (_c, t) in taps.items() if rate != "rec"}
    for _cfg, tap in taps.values():
        tap.close()
    scratch.cleanup()
    out = {"costs": costs}
    for name, parts in runs.items():
        j = np.concatenate(parts)
        # p99 of each round, then their median: a burst of load from other processes in
        # one round does not decide the figure (the pooled p99 is printed beside it)
        out[name] = {"p50": float(np.percentile(j, 50)),
                     "p99": float(np.median([np.percentile(p, 99) for p in parts])),
                     "p99_pooled": float(np.percentile(j, 99)),
                     "max": float(j.max()), "cycles": len(j) + len(parts)}
    for rate in ("50", "250", "rec"):  # rounds are interleaved: pair each with its baseline
        added = [np.percentile(b, 99) - np.percentile(a, 99)
                 for a, b in zip(runs["none"], runs[rate], strict=True)]
        out[rate]["added_p99"] = float(np.median(added))
    out["published"] = published
    return out


def measure(quick: bool = False) -> dict:
    configure_logging("json", "error")
    endpoint = f"tcp/127.0.0.1:{_free_port()}"  # the subscriber's
    child = Child(endpoint)
    try:
        thr = throughput(endpoint, child, 2000 if quick else 20000)
        jit = jitter(endpoint, child, 3 if quick else 9, 1.5 if quick else 3.0)
    finally:
        child.close()
    return {"throughput": thr, "jitter": jit}


def report(r: dict) -> None:
    t, j = r["throughput"], r["jitter"]
    print(f"JointState through the tap (build + CDR + Zenoh put): {t['tap_rate']:9.0f} msg/s "
          f"({t['received']}/{t['n']} received)")
    print(f"bare Zenoh put of the same bytes (baseline):         {t['put_rate']:9.0f} msg/s "
          f"({t['received_put']}/{t['n']} received)")
    print(f"control loop at {RATE_HZ:.0f} Hz, period jitter |interval - 4 ms| (ms):")
    print(f"  {'condition':40s} {'p50':>7s} {'p99':>7s} {'pooled p99':>10s} {'max':>7s} "
          f"{'cycles':>7s}")
    for key, label in (("none", "no bridge (baseline)"),
                       ("50", "bridge, JointState 50 Hz (default)"),
                       ("250", "bridge, JointState 250 Hz (every cycle)"),
                       ("rec", f"bridge 50 Hz + recorder, capture/{CAPTURE_S:g} s")):
        s = j[key]
        print(f"  {label:40s} {s['p50']:7.3f} {s['p99']:7.3f} {s['p99_pooled']:10.3f} "
              f"{s['max']:7.3f} {s['cycles']:7d}")
    print("  (p99: the median of the rounds' p99s; pooled: over every cycle of every round)")
    for rate in ("50", "250"):
        c = j["costs"][rate]
        print(f"  at {rate:>3s} Hz: the hook costs the control thread {c['hook_us'][0]:.1f} us "
              f"(p99 {c['hook_us'][1]:.1f}) of CPU a cycle; the publisher thread "
              f"{c['thread_us'][0]:.0f} us (p99 {c['thread_us'][1]:.0f}) of CPU per joint "
              f"state (JointState + TF)")
    print(f"  p99 added by the bridge (median over rounds of bridge p99 - baseline p99 of "
          f"the same round): {j['50']['added_p99']:+.3f} ms at 50 Hz, "
          f"{j['250']['added_p99']:+.3f} ms at 250 Hz (goal <= {GOAL_ADDED_MS} ms), "
          f"{j['rec']['added_p99']:+.3f} ms with the recorder; "
          f"JointState published {j['published']}")


def rows(quick: bool = False) -> list[Row]:
    r = measure(quick)
    report(r)
    t, j = r["throughput"], r["jitter"]
    goal = f"bridge adds <= {GOAL_ADDED_MS} ms"
    return [
        Row("ros", "JointState published through the bridge", round(t["tap_rate"]), "msg/s",
            round(t["put_rate"]), "bare Zenoh put", better="higher"),
        Row("ros", "control loop p99 jitter added by the bridge at 50 Hz (paired rounds)",
            round(j["50"]["added_p99"], 3), "ms", None, "", f"<= {GOAL_ADDED_MS} ms",
            better=""),
        Row("ros", "hook CPU time per control cycle, bridge at 50 Hz (p99)",
            round(j["costs"]["50"]["hook_us"][1], 1), "us", better=""),
        Row("ros", "publisher thread CPU time per joint state, JointState + TF (p50)",
            round(j["costs"]["50"]["thread_us"][0]), "us", better=""),
        Row("ros", f"control loop p99 jitter, bridge at 50 Hz ({RATE_HZ:.0f} Hz loop)",
            round(j["50"]["p99"], 3), "ms", round(j["none"]["p99"], 3), "no bridge", goal),
        Row("ros", f"control loop p99 jitter, bridge at 250 Hz ({RATE_HZ:.0f} Hz loop)",
            round(j["250"]["p99"], 3), "ms", round(j["none"]["p99"], 3), "no bridge", goal),
        Row("ros", f"control loop p99 jitter, bridge 50 Hz + recorder, a capture every "
            f"{CAPTURE_S:g} s", round(j["rec"]["p99"], 3), "ms", round(j["none"]["p99"], 3),
            "no bridge"),
    ]


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="fewer messages and rounds")
    report(measure(parser.parse_args().quick))
