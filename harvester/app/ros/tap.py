"""The tap: what a harvest run shows the outside world, taken from its hooks and sent, off
the control thread, to the bridge and the recorder.

:class:`Tap` gives :func:`harvester.app.compose.run_harvest` its ``on_start``,
``on_enter``, ``before_motion``, ``on_cycle`` and ``on_finish`` hooks (:meth:`Tap.hooks`;
``harvester.app.ros.session.chain`` puts them before the daemon's own). The hooks only
copy a few numbers and put one tuple on a queue, never waiting (joint states beyond
``ros.queue_size`` waiting are dropped and counted; events never are); one publisher
thread builds the messages (:mod:`harvester.app.ros.messages`), serializes each once to
ROS 2 CDR and hands the same bytes to every :class:`Output` that wants its topic. So the
control loop pays for a clock read and a queue put, at the decimated rate.

What goes out:

* ``joint_states`` and ``/tf`` (``arm -> tool``, ``arm -> camera_optical``) at
  ``ros.joint_state_rate_hz``, decimated from the control cycles on the devices' clock;
* ``/diagnostics`` at every state entry and at ``ros.diagnostics_rate_hz`` (also while
  paused or between sections);
* ``attempts``: one JSON event per attempt when it ends (outcome, reason, target, its
  occupied blocks, stages, time), ``interrupted`` for one a stop ended;
* ``roi_markers``: the 36 RoI blocks of each new target;
* for the recorder only: each captured frame (RGB, depth, CameraInfo), the target's point
  cloud (the frame's points inside its 36 blocks, arm frame, coloured), and each motion's
  planned path and executed path (the measured tool points, at the joint-state rate).
  Frames and clouds (milliseconds of work each) wait while the arm streams a motion (joint
  states within the last ``max(0.1 s, 3 / joint_state_rate_hz)``) and go out, with their
  own time stamps, once it rests; a recording's messages are therefore not all in log-time
  order in the file (MCAP readers sort them).

Time stamps are wall-clock nanoseconds: the epoch time when the devices were started plus
the devices' clock since then (simulated time in the simulator, so a recording replays at
the robot's pace).
"""

from __future__ import annotations

import contextlib
import queue
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Iterable
from dataclasses import replace
from typing import Any, Protocol

import numpy as np

from harvester.app.ros import messages as m
from harvester.config import RosConfig
from harvester.logs import get_logger

#: Bounded wait for the publisher thread to drain the queue at close, s.
CLOSE_TIMEOUT_S = 30.0
#: Items whose building and writing take milliseconds: held back while the arm moves.
HEAVY = ("frame", "cloud")


class Output(Protocol):
    """Where serialized messages go (the Zenoh bridge, the MCAP recorder)."""

    #: The topics it takes.
    topics: frozenset[m.Topic]

    def write(self, topic: m.Topic, data: bytes, stamp_ns: int) -> None: ...

    def close(self) -> None: ...


class Tap:
    """Hooks into a harvest run and a publisher thread feeding ``outputs``.

    ``paused()`` (optional) says whether the run is held by a pause (for the diagnostics).
    Use as a context manager, or :meth:`start` and :meth:`close`."""

    def __init__(self, outputs: Iterable[Output], ros: RosConfig,
                 paused: Callable[[], bool] | None = None) -> None:
        self.outputs = list(outputs)
        self.ros = ros
        self.ns = ros.namespace
        self.wanted: frozenset[m.Topic] = frozenset().union(*(o.topics for o in self.outputs))
        self._paused = paused
        # joint states (the only high-rate item) are dropped past ros.queue_size waiting;
        # the events (states, motions, attempts, frames: a few per attempt) never are
        self._queue: queue.Queue[tuple[Any, ...]] = queue.Queue()
        self._limit = ros.queue_size
        self._thread: threading.Thread | None = None
        self._log = get_logger("harvester.app.ros")
        self.dropped = 0
        self.sent: Counter[str] = Counter()  # messages handed to the outputs, per topic
        self.errors = 0
        # control-thread state
        self._period = 1.0 / ros.joint_state_rate_hz
        self._next_joint = -np.inf
        self._epoch_ns = time.time_ns()
        self._clock: Callable[[], float] = time.monotonic
        self._clock0 = time.monotonic()
        self._last_frame: Any = None
        self._open: Any = None  # the attempt whose end has not been announced yet
        # publisher-thread state
        self._health = m.Health(backend="?", state=None, attempt=None, fault=None)
        self._arm_flags: dict[str, Any] = {}
        self._kin: Any = None
        self._camera_to_arm: Any = None
        self._executed: list[np.ndarray] = []
        self._next_diag = 0.0
        # the heavy items (a frame's images, a target's cloud) wait while the arm streams a
        # motion, so their building and writing never compete with the control loop
        self._deferred: deque[tuple[Any, ...]] = deque()
        self._last_joint = -np.inf
        self._quiet_s = max(0.1, 3.0 / ros.joint_state_rate_hz)

    # ------------------------------------------------------------------ life

    def start(self) -> Tap:
        self._thread = threading.Thread(target=self._work, name="ros-tap", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Send what is queued (within :data:`CLOSE_TIMEOUT_S`), then close the outputs."""
        if self._thread is not None:
            self._put(("quit",))
            self._thread.join(timeout=CLOSE_TIMEOUT_S)
            self._thread = None
        for out in self.outputs:
            try:
                out.close()
            except Exception as exc:  # one output's trouble must not hide another's
                self._log.error("ros_output_close_failed", error=repr(exc))

    def __enter__(self) -> Tap:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def hooks(self) -> dict[str, Callable[..., None]]:
        """The keyword arguments of ``run_harvest`` that feed this tap."""
        return {"on_start": self.on_start, "on_enter": self.on_enter,
                "before_motion": self.before_motion, "on_cycle": self.on_cycle,
                "on_finish": self.on_finish}

    # ------------------------------------------------------------------ hooks (control thread)

    def _stamp(self, t: float | None = None) -> int:
        now = self._clock() if t is None else t
        return self._epoch_ns + int((now - self._clock0) * 1e9)

    def _put(self, item: tuple[Any, ...]) -> None:
        self._queue.put_nowait(item)

    def _put_joint(self, item: tuple[Any, ...]) -> None:
        if self._queue.qsize() >= self._limit:
            self.dropped += 1  # the publisher is behind: this sample is lost, not the loop
        else:
            self._queue.put_nowait(item)

    def on_start(self, ctx: Any) -> None:
        dev = ctx.devices
        self._clock = dev.clock
        self._clock0 = dev.clock()
        self._epoch_ns = time.time_ns()
        self._next_joint = -np.inf
        self._last_frame = None
        self._open = None
        self._put(("start", self._stamp(), dev.name, ctx.kinematics, dev.camera_to_arm))
        self._joints(ctx, dev.arm.read_state())

    def on_cycle(self, ctx: Any, info: Any) -> None:
        try:
            now = self._clock()
            if now + 1e-9 < self._next_joint:
                return
            nxt = self._next_joint + self._period
            self._next_joint = nxt if nxt > now else now + self._period
            self._put_joint(("joint", self._stamp(now),
                             np.array(info.state.position, dtype=float),
                             np.array(info.state.velocity, dtype=float), _flags(info.state)))
        except Exception:  # never brake a motion for telemetry
            self.dropped += 1

    def on_enter(self, state: str, ctx: Any) -> None:
        try:
            self._attempts(ctx)
            self._frame(ctx)
            attempt = None if ctx.attempt is None else ctx.attempt.record_id
            self._put(("state", self._stamp(), state, attempt, ctx.fault))
        except Exception as exc:
            self._log.error("ros_tap_failed", hook="on_enter", error=repr(exc))

    def before_motion(self, ctx: Any, path: np.ndarray) -> None:
        try:
            self._frame(ctx)
            self._put(("motion", self._stamp(), np.array(path, dtype=float)))
        except Exception as exc:
            self._log.error("ros_tap_failed", hook="before_motion", error=repr(exc))

    def on_finish(self, ctx: Any, final: str) -> None:
        try:
            self._attempts(ctx, ended=final)
            self._put(("state", self._stamp(), final, None, ctx.fault))
            self._put(("end_motion", self._stamp()))
            with contextlib.suppress(Exception):
                self._joints(ctx, ctx.devices.arm.read_state())
        except Exception as exc:
            self._log.error("ros_tap_failed", hook="on_finish", error=repr(exc))

    def _joints(self, ctx: Any, state: Any) -> None:
        self._put(("joint", self._stamp(), np.array(state.position, dtype=float),
                   np.array(state.velocity, dtype=float), _flags(state)))

    def _frame(self, ctx: Any) -> None:
        frame = ctx.frame
        if frame is None or frame is self._last_frame:
            return
        self._last_frame = frame
        if self.wanted & {m.RGB, m.DEPTH, m.INFO}:
            self._put(("frame", self._stamp(), frame))

    def _attempts(self, ctx: Any, ended: str | None = None) -> None:
        """Announce the attempt that ended; open the new one (its RoI, its cloud).
        ``ended``: the run is over (its final state), whatever ``ctx.attempt`` says."""
        current = None if ended else ctx.attempt
        if self._open is not None and (current is None or current is not self._open[0]):
            attempt, run_id, target_info = self._open
            result = next((r for r in ctx.results if r.record_id == attempt.record_id), None)
            event = _event(attempt, run_id, target_info, result)
            if result is None and ended == "fault":  # the fault ended it, not a stop
                event.update(outcome="fault", failure_reason=ctx.fault_reason.value
                             if ctx.fault_reason is not None else "fault")
            self._put(("attempt", self._stamp(), event))
            self._open = None
        if current is not None and self._open is None:
            t = current.target
            info = {"centre": t.centre, "box": [t.box.lo, t.box.hi], "score": t.score,
                    "occupied": _occupied(t.occupancy)}
            self._open = (current, ctx.run_id, info)
            self._put(("roi", self._stamp(), t.box.lo, t.box.hi, t.occupancy, t.counts))
            if m.CLOUD in self.wanted and ctx.frame is not None:
                cam = ctx.config.camera
                self._put(("cloud", self._stamp(), ctx.frame, t.box.lo, t.box.hi,
                           cam.min_depth, cam.max_depth))

    # ------------------------------------------------------------------ publisher thread

    def _moving(self) -> bool:
        """Whether the arm is streaming a motion: joint states came in lately."""
        return time.monotonic() - self._last_joint < self._quiet_s

    def _work(self) -> None:
        while True:
            if self._deferred and not self._moving():
                item: tuple[Any, ...] | None = self._deferred.popleft()  # at rest: now
            else:
                wait = max(0.0, self._next_diag - time.monotonic())
                if self._deferred:
                    wait = min(wait, self._quiet_s / 2)
                try:
                    item = self._queue.get(timeout=min(wait, 1.0) if wait > 0 else 0.0)
                except queue.Empty:
                    item = None
            if item is not None and item[0] == "quit":
                for deferred in self._deferred:  # the run is over: nothing moves now
                    self._safe(deferred)
                self._deferred.clear()
                self._flush_executed(self._last_stamp())
                self._diagnostics(self._last_stamp())
                return
            if item is not None and item[0] in HEAVY and self._moving():
                self._deferred.append(item)  # images wait for the arm to rest
                continue
            if item is not None:
                self._safe(item)
            if time.monotonic() >= self._next_diag:
                self._safe(("diagnostics", self._last_stamp() if item is None else item[1]))

    def _safe(self, item: tuple[Any, ...]) -> None:
        try:
            if item[0] == "diagnostics":
                self._diagnostics(item[1])
            else:
                self._handle(item)
        except Exception as exc:  # a bad item must not stop the thread
            self.errors += 1
            self._log.error("ros_publish_failed", item=item[0], error=repr(exc))

    def _last_stamp(self) -> int:
        """Now, on the stamps' time base (the devices' clock, read from this thread)."""
        try:
            return self._stamp()
        except Exception:
            return time.time_ns()

    def _emit(self, topic: m.Topic, build: Callable[[], Any], stamp_ns: int) -> None:
        targets = [o for o in self.outputs if topic in o.topics]
        if not targets:
            return
        data = m.serialize(build(), topic.type)
        for out in targets:
            out.write(topic, data, stamp_ns)
        self.sent[topic.name] += 1

    def _handle(self, item: tuple[Any, ...]) -> None:
        kind, ns = item[0], item[1]
        if kind == "joint":
            _, _, q, v, self._arm_flags = item
            self._last_joint = time.monotonic()
            self._emit(m.JOINTS, lambda: m.joint_state(ns, q, v), ns)
            tool = None if self._kin is None else self._kin.fk(q)
            if tool is not None:
                self._executed.append(tool)
            self._emit(m.TF, lambda: m.tf_message(ns, tool, q, self._camera_to_arm, self.ns), ns)
        elif kind == "start":
            _, _, backend, kin, cam = item
            self._kin, self._camera_to_arm = kin, cam
            self._health = replace(self._health, backend=backend, fault=None)
            self._executed = []
        elif kind == "state":
            _, _, state, attempt, fault = item
            self._health = replace(self._health, state=state, attempt=attempt, fault=fault)
            self._diagnostics(ns)
        elif kind == "motion":
            self._flush_executed(ns)
            path = item[2]
            self._emit(m.PLANNED, lambda: m.path(ns, path, self.ns), ns)
        elif kind == "end_motion":
            self._flush_executed(ns)
        elif kind == "attempt":
            event = item[2]
            self._health = replace(
                self._health,
                attempts=self._health.attempts + (event["outcome"] in ("success", "failure")),
                successes=self._health.successes + (event["outcome"] == "success"))
            self._emit(m.ATTEMPTS, lambda: m.attempt_event(event), ns)
        elif kind == "roi":
            from harvester.perception.roi import block_bounds

            _, _, lo, hi, occ, counts = item
            self._emit(m.ROI, lambda: m.roi_markers(ns, block_bounds(lo, hi), occ, counts,
                                                    self.ns), ns)
        elif kind == "frame":
            frame = item[2]
            k = frame.intrinsics
            self._emit(m.RGB, lambda: m.image_rgb(ns, frame.rgb, self.ns), ns)
            self._emit(m.DEPTH, lambda: m.image_depth(ns, frame.depth, self.ns), ns)
            self._emit(m.INFO, lambda: m.camera_info(ns, k.width, k.height, k.fx, k.fy, k.cx,
                                                     k.cy, self.ns), ns)
        elif kind == "cloud":
            _, _, frame, lo, hi, dmin, dmax = item
            if self._camera_to_arm is not None:
                pts, rgb = target_cloud(frame, self._camera_to_arm, lo, hi, dmin, dmax,
                                        self.ros.record_cloud_points)
                self._emit(m.CLOUD, lambda: m.point_cloud(ns, pts, rgb, self.ns), ns)

    def _flush_executed(self, ns: int) -> None:
        if len(self._executed) >= 2:
            pts = np.array(self._executed)
            self._emit(m.EXECUTED, lambda: m.path(ns, pts, self.ns), ns)
        self._executed = []

    def _diagnostics(self, ns: int) -> None:
        paused = False
        if self._paused is not None:
            with contextlib.suppress(Exception):
                paused = bool(self._paused())
        link: dict[str, Any] = {}
        for out in self.outputs:  # each output's own link figures (Zenoh peers, ...)
            with contextlib.suppress(Exception):
                link.update(getattr(out, "health", dict)())
        health = replace(self._health, paused=paused, dropped=self.dropped, link=link,
                         **self._arm_flags)
        self._emit(m.DIAGNOSTICS, lambda: m.diagnostics(ns, health, self.ns), ns)
        self._next_diag = time.monotonic() + 1.0 / self.ros.diagnostics_rate_hz


def _flags(state: Any) -> dict[str, Any]:
    return {"arm_enabled": bool(state.enabled), "arm_homed": bool(state.homed),
            "arm_estop": bool(state.estop), "arm_fault": state.fault}


def _occupied(occupancy: np.ndarray) -> dict[str, list[str]]:
    """``{"1": ["C_C", ...], ...}``: the occupied block names of each layer."""
    from harvester.perception.roi import block_name

    occ = np.asarray(occupancy, dtype=bool).reshape(4, 3, 3)
    return {str(layer + 1): [block_name(r, c) for r in range(3) for c in range(3)
                             if occ[layer, r, c]] for layer in range(4)}


def _event(attempt: Any, run_id: int, target: dict[str, Any], result: Any) -> dict[str, Any]:
    """The attempt event (see :func:`harvester.app.ros.messages.attempt_event`)."""
    event: dict[str, Any] = {"event": "attempt", "attempt": attempt.record_id, "run": run_id,
                             "target": target}
    if result is None:  # a stop ended it before it finished
        event.update(outcome="interrupted", failure_reason="interrupted", failure_stage=None,
                     stages={k: v.value for k, v in attempt.stages.items()})
        return event
    event.update(
        outcome="success" if result.success else "failure",
        failure_reason=None if result.failure_reason is None else result.failure_reason.value,
        failure_stage=result.failure_stage,
        manipulation_time_s=round(float(result.manipulation_time_s), 3),
        stages={k: v.value for k, v in result.stages.items()},
        obstacles=dict(result.obstacles),
    )
    return event


def target_cloud(frame: Any, camera_to_arm: Any, lo: np.ndarray, hi: np.ndarray,
                 min_depth: float, max_depth: float, limit: int) -> tuple[np.ndarray, np.ndarray]:
    """The frame's points (arm frame) inside the 36 blocks around the box ``lo, hi`` and
    their colours, at most ``limit`` of them (evenly thinned)."""
    from harvester.perception.deproject import deproject_to

    points, pixels = deproject_to(frame.depth, frame.intrinsics, camera_to_arm,
                                  min_depth=min_depth, max_depth=max_depth)
    lo, hi = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
    size = hi - lo
    a = np.array([lo[0] - size[0], lo[1] - size[1], lo[2] - 2 * size[2]])
    b = np.array([hi[0] + size[0], hi[1] + size[1], hi[2] + size[2]])
    inside = np.all((points >= a) & (points < b), axis=1)
    pts, px = points[inside], pixels[inside]
    if len(pts) > limit:
        keep = np.linspace(0, len(pts) - 1, limit).astype(int)
        pts, px = pts[keep], px[keep]
    rgb = np.asarray(frame.rgb).reshape(-1, 3)[px]
    return pts, rgb
