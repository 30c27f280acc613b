"""``harvester debug``: the step-through mode at a terminal.

The harvest runs as ``harvester run`` does, but it pauses before each state entry and
before each motion, and shows the state, the target, its four-layer block grid (the
renderer of ``harvester plan``, with the point counts), the chosen policy and plan, and the
path of the motion about to start. Commands at the ``(harvester)`` prompt:

    step (s)            go on to the next pause (state entry or motion)
    continue (c)        run until a breakpoint (or the end)
    go                  start the motion shown (the only way on real hardware)
    break (b) STATE     pause when STATE is entered (``separate`` matches its children,
                        ``drag`` means ``separate.drag``); ``break`` alone lists them
    clear [STATE]       remove one breakpoint, or all
    print (p) [NAME]    the context, or one of its fields (``p attempt.target.centre``)
    show                the pause's view again
    save [FILE]         a picture (PNG): the RoI blocks, the plan and the next motion,
                        and beside it (FILE-camera.png) the camera view with the target
                        and its occupied blocks drawn over it
    abort (a)           abort the current attempt safely (the machine's ``abort``: open,
                        retreat straight down, record ``operator_abort``), then go on
    quit (q)            stop safely (retreat, record the attempt as interrupted) and leave
    help (h)

On real hardware (any backend but ``sim``) no motion ever starts without the engineer's
``go``: ``step`` and ``continue`` then move only between states, and every motion, the safe
retreat of a ``quit`` included, pauses for a ``go``. Ctrl-C while running pauses at the
next state entry or motion (the motion under way is not cut short).
"""

from __future__ import annotations

import signal
import sys
import threading
from pathlib import Path
from typing import IO, Any

import numpy as np

HELP = __doc__.split("prompt:")[1].split("On real hardware")[0].rstrip()

PROMPT = "(harvester) "


def _mm(v: Any) -> str:
    a = np.asarray(v, dtype=float).reshape(-1) * 1000.0
    return "(" + ", ".join(f"{x:+.1f}" for x in a) + ") mm"


def state_names() -> list[str]:
    """Every state of the machine, parents and children (``separate``,
    ``separate.drag``, ...)."""
    from states.machine import STATES

    names: list[str] = []
    for s in STATES:
        if isinstance(s, dict):
            names.append(s["name"])
            names += [f"{s['name']}.{c}" for c in s["children"]]
        else:
            names.append(s)
    return names


class Quit(Exception):
    """The engineer left the final prompt."""


class Debugger:
    """The hooks of one debug run (``on_enter``, ``before_motion``) and its prompt."""

    def __init__(
        self,
        *,
        hardware: bool,
        stdin: IO[str] | None = None,
        stdout: IO[str] | None = None,
        picture_dir: str | Path = ".",
    ) -> None:
        self.hardware = hardware
        self.stdin = stdin
        self.out = stdout or sys.stdout
        self.picture_dir = Path(picture_dir)
        self.stop = threading.Event()
        self.mode = "step"  # step | continue | quit
        self.breakpoints: set[str] = set()
        self.ctx: Any = None
        self.state: str | None = None
        self.pending: np.ndarray | None = None
        self.kind = "state"
        self.pauses = 0
        self.pictures = 0
        self.finished = False
        self.summary: dict[str, Any] | None = None
        self._names = state_names()

    # ------------------------------------------------------------------ hooks

    def on_enter(self, state: str, ctx: Any) -> None:
        self.ctx, self.state, self.pending = ctx, state, None
        if self.mode == "quit":
            return
        if self.mode == "continue" and not self._hit(state):
            return
        if self.mode == "continue":
            self._say(f"breakpoint: {state}")
        self.mode = "step"
        self._pause("state")

    def before_motion(self, ctx: Any, path: np.ndarray) -> None:
        self.ctx, self.pending = ctx, np.asarray(path, dtype=float)
        try:
            retreat = self.mode == "quit" or ctx.stopping
            if not self.hardware and (retreat or self.mode == "continue"):
                return
            self._pause("motion", retreat=retreat)
        finally:
            self.pending = None

    def interrupt(self, signum: int = 0, frame: object = None) -> None:
        """Ctrl-C while running: pause at the next state entry or motion."""
        if self.mode == "continue":
            self.mode = "step"

    # ------------------------------------------------------------------ the prompt

    def _hit(self, state: str) -> bool:
        return any(state == b or state.startswith(b + ".") for b in self.breakpoints)

    def _say(self, text: str = "") -> None:
        print(text, file=self.out, flush=True)

    def _read(self) -> str | None:
        try:
            if self.stdin is None:
                return input(PROMPT)
            self.out.write(PROMPT)
            self.out.flush()
            line = self.stdin.readline()
            return line.rstrip("\n") if line else None
        except EOFError:
            return None

    def _pause(self, kind: str, retreat: bool = False) -> None:
        from harvester.records import FailureReason
        from states.actions import StageAbort, StopRequested

        self.kind = kind
        self.pauses += 1
        self.show()
        if kind == "motion" and self.hardware:
            what = "the safe retreat" if retreat else "this motion"
            self._say(f"real hardware: type 'go' to start {what}")
        while True:
            line = self._read()
            if line is None:  # end of input: leave safely
                self._say("end of input: stopping safely")
                if kind == "motion" and self.hardware:
                    self._stop_run()
                    raise StopRequested("no go from the engineer (end of input)")
                self._stop_run()
                return
            cmd, _, arg = line.strip().partition(" ")
            arg = arg.strip()
            if not cmd:
                continue
            if cmd in ("s", "step", "n", "next", "c", "continue"):
                if kind == "motion" and self.hardware:
                    self._say("on real hardware a motion starts only with 'go'")
                    continue
                if retreat:
                    return
                self.mode = "continue" if cmd in ("c", "continue") else "step"
                return
            if cmd == "go":
                if kind != "motion":
                    self._say("'go' starts a motion; use step or continue between states")
                    continue
                return
            if cmd in ("b", "break"):
                self._break(arg)
            elif cmd == "clear":
                self._clear(arg)
            elif cmd in ("p", "print"):
                self._say(self.describe(arg))
            elif cmd == "show":
                self.show()
            elif cmd == "save":
                self._save(arg)
            elif cmd in ("a", "abort"):
                why = self._cannot_abort()
                if why:
                    self._say(why)
                    continue
                self._say("aborting the attempt safely")
                raise StageAbort(FailureReason.OPERATOR_ABORT, "aborted by the engineer")
            elif cmd in ("q", "quit"):
                if retreat and kind == "motion":
                    self._say("retreat refused: the arm stays where it is")
                    raise StopRequested("the engineer refused the safe retreat")
                self._say("stopping safely")
                self._stop_run()
                if kind == "motion" and self.hardware:
                    raise StopRequested("stopped by the engineer before the motion")
                return
            elif cmd in ("h", "help", "?"):
                self._say(HELP)
            else:
                self._say(f"unknown command {cmd!r}; 'help' lists the commands")

    def _stop_run(self) -> None:
        self.mode = "quit"
        self.stop.set()

    def _cannot_abort(self) -> str | None:
        ctx = self.ctx
        if ctx is None or ctx.attempt is None:
            return "no attempt under way to abort ('quit' stops the run safely)"
        if self.state == "abort" or ctx.stopping:
            return "the attempt is already being aborted or stopped"
        return None

    def _break(self, arg: str) -> None:
        if not arg:
            listed = ", ".join(sorted(self.breakpoints)) or "none"
            self._say(f"breakpoints: {listed}")
            return
        name = arg if arg in self._names else None
        if name is None:
            matches = [n for n in self._names if n.endswith("." + arg)]
            name = matches[0] if len(matches) == 1 else None
        if name is None:
            self._say(f"no state {arg!r}; states: {', '.join(self._names)}")
            return
        self.breakpoints.add(name)
        self._say(f"breakpoint at {name}")

    def _clear(self, arg: str) -> None:
        if not arg:
            self.breakpoints.clear()
            self._say("all breakpoints cleared")
            return
        hits = {b for b in self.breakpoints if b == arg or b.endswith("." + arg)}
        if not hits:
            self._say(f"no breakpoint at {arg!r}")
            return
        self.breakpoints -= hits
        self._say(f"cleared {', '.join(sorted(hits))}")

    # ------------------------------------------------------------------ views

    def _plan(self) -> Any:
        ctx = self.ctx
        if ctx is None or ctx.attempt is None:
            return None, False
        if ctx.attempt.plan is not None:
            return ctx.attempt.plan, False
        try:  # before alignment: what the policy would do from here
            tool = ctx.tool_point() if self.pending is None else self.pending[0]
            return ctx.plan(ctx.attempt.target, tool), True
        except Exception:
            return None, False

    def show(self) -> None:
        from harvester.perception.roi import occupied_blocks
        from harvester.planning.render import render_plan

        ctx = self.ctx
        if self.finished:
            self._show_summary()
            return
        attempt = None if ctx is None or ctx.attempt is None else ctx.attempt
        where = (
            f"before state {self.state}"
            if self.kind == "state"
            else (f"before a motion in {self.state}")
        )
        head = f"---- {where}" + (f" (attempt {attempt.record_id})" if attempt else "") + " ----"
        lines = [head]
        if ctx is not None:
            lines.append(f"policy: {ctx.policy.name}   backend: {ctx.devices.name}")
        if attempt is not None:
            t = attempt.target
            size = np.asarray(t.box.hi) - np.asarray(t.box.lo)
            lines.append(f"target: centre {_mm(t.centre)}, size {_mm(size)}, score {t.score:.2f}")
            plan, preview = self._plan()
            if plan is not None:
                layers = [occupied_blocks(np.asarray(t.occupancy)[i]) for i in range(4)]
                title = "plan (preview from the detection)" if preview else "plan"
                lines.append(render_plan(plan, layers, np.asarray(t.counts), title=title))
        elif ctx is not None:
            lines.append("target: none yet")
        if self.pending is not None:
            p = self.pending
            length = float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=1)))
            lines.append(f"next motion: {len(p) - 1} waypoint(s), {1000 * length:.1f} mm")
            for i, q in enumerate(p):
                label = "start" if i == 0 else f"{i}"
                lines.append(f"  {label:>5s}  {_mm(q)}")
        self._say("\n".join(lines))

    def _show_summary(self) -> None:
        from harvester.app.compose import format_summary

        s = self.summary or {}
        self._say(f"---- run finished: final state {s.get('final_state')} ----")
        if s:
            self._say(format_summary(s))

    def describe(self, name: str = "") -> str:
        """The context for ``print``: an overview, or the field at a dotted path."""
        ctx = self.ctx
        if ctx is None:
            return "no context yet"
        if name:
            obj: Any = ctx
            for part in name.split("."):
                if part.startswith("_") or not hasattr(obj, part):
                    return f"no field {name!r} in the context"
                obj = getattr(obj, part)
            if isinstance(obj, np.ndarray):
                return np.array2string(obj, precision=4, suppress_small=True)
            return repr(obj)
        hist = " > ".join(ctx.history[-12:])
        lines = [
            f"state: {self.state}",
            f"history: {hist}",
            f"run: {ctx.run_id}   backend: {ctx.devices.name}   policy: {ctx.policy.name}",
        ]
        try:
            js = ctx.devices.arm.read_state()
            lines.append(
                f"tool point: {_mm(ctx.kinematics.fk(np.asarray(js.position)))}   "
                f"joints: {np.round(np.asarray(js.position), 4).tolist()}"
            )
        except Exception as exc:  # the devices may be closed at the end
            lines.append(f"tool point: unknown ({exc})")
        a = ctx.attempt
        if a is None:
            lines.append("attempt: none")
        else:
            stages = {k: v.value for k, v in a.stages.items()}
            lines.append(
                f"attempt: {a.record_id}   target {_mm(a.target.centre)}   stages {stages}"
            )
        if ctx.failure is not None:
            lines.append(f"failure: {ctx.failure[0].value} in {ctx.failure[1]}: {ctx.failure[2]}")
        if ctx.fault:
            lines.append(f"fault: {ctx.fault}")
        ok = sum(r.success for r in ctx.results)
        lines.append(f"results: {len(ctx.results)} attempts, {ok} picked")
        lines.append(f"breakpoints: {', '.join(sorted(self.breakpoints)) or 'none'}")
        lines.append(f"stop requested: {'yes' if ctx.stop_requested.is_set() else 'no'}")
        return "\n".join(lines)

    def _save(self, arg: str) -> None:
        from harvester.app.plot import draw

        ctx = self.ctx
        self.pictures += 1
        name = arg or f"debug-{self.pictures:03d}-{(self.state or 'start').replace('.', '-')}.png"
        path = Path(name)
        if not path.is_absolute() and not arg:
            path = self.picture_dir / path
        box = occupancy = waypoints = start = None
        if ctx is not None and ctx.attempt is not None:
            t = ctx.attempt.target
            box, occupancy = (t.box.lo, t.box.hi), t.occupancy
            plan, _ = self._plan()
            if plan is not None:
                waypoints = plan.waypoints
        extra = self.pending
        if extra is None and waypoints is None and box is None and ctx is not None:
            try:
                extra = ctx.tool_point().reshape(1, 3)
            except Exception:
                extra = None
        try:
            out = draw(
                path,
                box=box,
                occupancy=occupancy,
                waypoints=waypoints,
                start=start,
                extra_path=extra,
                title=f"debug: {self.state}" + ("" if self.pending is None else ", next motion"),
            )
        except (ValueError, OSError) as exc:
            self._say(f"cannot save the picture: {exc}")
            return
        self._say(f"picture saved: {out}")
        if ctx is not None and getattr(ctx, "frame", None) is not None:
            self._save_camera(out.with_name(out.stem + "-camera.png"), ctx, box, occupancy)

    def _save_camera(self, path: Path, ctx: Any, box: Any, occupancy: Any) -> None:
        """The camera view beside the picture: the last frame the perception ran on, with
        the target box and its occupied blocks drawn over it (``harvester.perception.overlay``)."""
        import cv2

        from harvester.perception.overlay import attempt_picture

        frame = ctx.frame
        try:
            rgb = attempt_picture(frame.rgb, frame.intrinsics, ctx.devices.camera_to_arm, box,
                                  occupancy, max_width=frame.intrinsics.width)
            if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
                raise OSError(f"could not write {path}")
        except (ValueError, OSError, cv2.error) as exc:
            self._say(f"cannot save the camera view: {exc}")
            return
        self._say(f"camera view saved: {path}")

    # ------------------------------------------------------------------ the end

    def finish(self, summary: dict[str, Any]) -> None:
        """After the run: show the summary and keep the prompt for print and save."""
        self.finished, self.summary, self.kind, self.pending = True, summary, "end", None
        if self.mode == "quit":
            self._say(f"stopped: final state {summary.get('final_state')}")
            return
        self.show()
        while True:
            line = self._read()
            if line is None:
                return
            cmd, _, arg = line.strip().partition(" ")
            arg = arg.strip()
            if cmd in ("q", "quit"):
                return
            if cmd in ("p", "print"):
                self._say(self.describe(arg))
            elif cmd == "save":
                self._save(arg)
            elif cmd == "show":
                self.show()
            elif cmd in ("h", "help", "?"):
                self._say(HELP)
            elif cmd:
                self._say("the run has finished: print, save, show or quit")


# --------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------


def add_subcommands(sub: Any) -> None:
    from harvester.app.cli.options import add_config, add_cultivar, add_db, add_policy, add_seed

    p = sub.add_parser(
        "debug",
        help="step through a harvest: pause before each state and motion",
        description="Run a harvest step by step: before each state entry and each motion "
        "it pauses and shows the state, the target, its block grid, the plan and the path. "
        "'help' at the prompt lists the commands.",
    )
    add_config(p)
    p.add_argument("--backend", help="hardware backend (default: backend.name, 'sim')")
    add_cultivar(p)
    add_seed(p)
    add_policy(p)
    add_db(p)
    p.add_argument("--pictures", default=".", metavar="DIR", help="where 'save' writes")
    p.set_defaults(func=_debug_command)


def _debug_command(args: Any, config: Any) -> int:
    from harvester.app.cli.options import output_dir
    from harvester.app.compose import load_backend, run_harvest
    from harvester.logs import configure_logging
    from harvester.records import AttemptStore

    try:
        import readline  # noqa: F401 - line editing and history at the prompt
    except ImportError:  # pragma: no cover
        pass
    configure_logging(config.logging.format, config.logging.level, sys.stderr)
    backend = args.backend or config.backend.name
    pictures = output_dir(args.pictures, "--pictures")
    dbg = Debugger(hardware=not load_backend(backend).simulated, picture_dir=pictures)
    print(
        f"harvester debug on {backend}"
        + (" (real hardware: every motion waits for 'go')" if dbg.hardware else "")
        + "; 'help' lists the commands",
        flush=True,
    )
    store = AttemptStore(args.db)  # a database that is not ours: before any device
    old = signal.signal(signal.SIGINT, dbg.interrupt)
    try:
        summary = run_harvest(
            config,
            backend=backend,
            policy=args.policy,
            store=store,
            options={"seed": args.seed, "cultivar": args.cultivar},
            on_enter=dbg.on_enter,
            before_motion=dbg.before_motion,
            stop=dbg.stop,
        )
        dbg.finish(summary)
    finally:
        signal.signal(signal.SIGINT, old)
        store.close()
    return 0 if summary["final_state"] == "done" else 1
