"""The harvest cycle as one hierarchical state machine (``transitions``).

This module is the single place that decides what happens next: :data:`STATES`,
:data:`TAGS` and :data:`TRANSITIONS` are the whole table. Each state's work is one function
in its own module (``states/<stage>.py``); it returns the name of the trigger to fire.

    idle -> detect -> align -> separate(bottom_push -> upward_zigzag [-> drag]) -> cut
         -> retreat -> detect ...  (no target left: unload the berry store -> done;
         told to wait: detect again)
    abort (from align, separate, cut, retreat) -> detect;  any -> fault -> reset -> idle
    a requested stop (``Context.stop_requested``, from any running state) -> interrupted
         -> done

Nothing a state's work raises leaves the machine (``harvester.errors``):

* an :class:`~harvester.errors.AttemptError` (a :class:`~states.actions.StageAbort`, a
  :class:`~harvester.errors.FrameError`) aborts the attempt: ``abort`` retreats and records
  the reason (:func:`~states.actions.abort_reason`: the stage's own, ``bad_frame``). Outside
  an attempt (a bad frame in ``detect``, a retreat that fails in ``abort``) there is
  nothing to abort: ``fault``;
* a :class:`~harvester.hardware.HardwareError` (device fault, e-stop) goes to ``fault``;
* any other exception is a bug: it is logged with its traceback (``controller_error``) and
  goes to ``fault``, which stops the arm and records the attempt in progress as
  ``controller_error``. The same holds for a trigger the current state does not have.

Only what is not an ``Exception`` (``KeyboardInterrupt``, ``SystemExit``) passes through.
"""

from __future__ import annotations

from collections.abc import Callable

from transitions.extensions import HierarchicalMachine
from transitions.extensions.nesting import NestedState
from transitions.extensions.states import Tags

from harvester.errors import AttemptError
from harvester.hardware import HardwareError
from harvester.records import FailureReason
from states import (
    abort,
    align,
    cut,
    detect,
    fault,
    idle,
    interrupted,
    retreat,
    separate,
    unload,
)
from states.actions import StopRequested, abort_reason
from states.context import Context
from states.phases import PHASE_OF


class _State(Tags, NestedState):
    """A nested state with tags (``state.tags``); a parent's tags hold for its children."""

    separator = "."  # state names contain underscores


class _Machine(HierarchicalMachine):
    state_cls = _State


STATES: list = [
    "idle",
    "detect",
    "align",
    {
        "name": "separate",
        "children": ["bottom_push", "upward_zigzag", "drag"],
        "initial": "bottom_push",
    },
    "cut",
    "retreat",
    "abort",
    "unload",
    "fault",
    "done",
    "interrupted",
]

#: The tags of the states (``transitions.extensions.states.Tags``), a parent's for its
#: children too: ``attempt``, the states of one attempt (an attempt error there aborts it);
#: ``running``, the states a requested stop leaves for ``interrupted``; ``terminal``, the
#: states that end a run (``fault`` until an explicit reset).
TAGS: dict[str, tuple[str, ...]] = {
    "idle": ("running",),
    "detect": ("running",),
    "align": ("running", "attempt"),
    "separate": ("running", "attempt"),
    "cut": ("running", "attempt"),
    "retreat": ("running", "attempt"),
    "abort": ("running",),
    "unload": ("running",),
    "fault": ("terminal",),
    "done": ("terminal",),
}


def _tagged(tag: str) -> list[str]:
    """The (top-level) states with ``tag``, in table order."""
    return [name for name, tags in TAGS.items() if tag in tags]


def _with_tags(states: list) -> list:
    """:data:`STATES` as the machine takes them: each with its tags."""
    out = []
    for s in states:
        spec = dict(s) if isinstance(s, dict) else {"name": s}
        spec["tags"] = list(TAGS.get(spec["name"], ()))
        out.append(spec)
    return out


TRANSITIONS: list[dict] = [
    {"trigger": "start", "source": "idle", "dest": "detect"},
    {"trigger": "target_found", "source": "detect", "dest": "align"},
    {"trigger": "finished", "source": "detect", "dest": "unload"},
    {"trigger": "unloaded", "source": "unload", "dest": "done"},
    # the chooser (a coordinator) said wait: look again, through the machine, so that a
    # stop or a pause (the ``on_enter`` hook) is honoured between looks
    {"trigger": "look_again", "source": "detect", "dest": "detect"},
    {"trigger": "aligned", "source": "align", "dest": "separate"},
    {"trigger": "pushed", "source": "separate.bottom_push", "dest": "separate.upward_zigzag"},
    {"trigger": "swallowed", "source": "separate.upward_zigzag", "dest": "cut"},
    {"trigger": "swallowed_drag", "source": "separate.upward_zigzag", "dest": "separate.drag"},
    {"trigger": "dragged", "source": "separate.drag", "dest": "cut"},
    {"trigger": "cut", "source": "cut", "dest": "retreat"},
    {"trigger": "delivered", "source": "retreat", "dest": "detect"},
    {"trigger": "abort", "source": _tagged("attempt"), "dest": "abort"},
    {"trigger": "recovered", "source": "abort", "dest": "detect"},
    {"trigger": "fault", "source": "*", "dest": "fault"},
    {"trigger": "reset", "source": "fault", "dest": "idle"},
    {"trigger": "interrupt", "source": _tagged("running"), "dest": "interrupted"},
    {"trigger": "stopped", "source": "interrupted", "dest": "done"},
]

#: The work of each (leaf) state.
STAGES: dict[str, Callable[[Context], str | None]] = {
    "idle": idle.run,
    "detect": detect.run,
    "align": align.run,
    "separate.bottom_push": separate.bottom_push,
    "separate.upward_zigzag": separate.upward_zigzag,
    "separate.drag": separate.drag,
    "cut": cut.run,
    "retreat": retreat.run,
    "abort": abort.run,
    "unload": unload.run,
    "fault": fault.run,
    "interrupted": interrupted.run,
}


def _build(model: object | None = None) -> _Machine:
    kwargs = {} if model is None else {"model": model, "model_attribute": "state"}
    return _Machine(
        states=_with_tags(STATES),
        transitions=TRANSITIONS,
        initial="idle",
        auto_transitions=False,
        **kwargs,
    )


def has_tag(machine: HierarchicalMachine, state: str, tag: str) -> bool:
    """Whether ``state`` (``"separate.drag"``) or one of its parents carries ``tag``."""
    parts = state.split(".")
    return any(
        tag in machine.get_state(".".join(parts[: i + 1])).tags for i in range(len(parts))
    )


class _Model:
    state: str


class HarvestMachine:
    """Runs the harvest cycle over a :class:`~states.context.Context`.

    ``on_enter(state, ctx)`` is called before each state's work (the debug mode pauses
    there; progress reporting hooks in there too).
    """

    def __init__(
        self, ctx: Context, on_enter: Callable[[str, Context], None] | None = None
    ) -> None:
        self.ctx = ctx
        self.on_enter = on_enter
        # The triggers become methods of this model object (kept apart from this class so
        # trigger names never clash with its methods).
        self.model = _Model()
        self.machine = _build(self.model)

    @property
    def state(self) -> str:
        return self.model.state

    @property
    def finished(self) -> bool:
        return has_tag(self.machine, self.state, "terminal")

    def step(self) -> str:
        """Do the current state's work and fire the trigger it names; the new state."""
        state = self.state
        self.ctx.history.append(state)
        trigger = self._work(state)
        if trigger is None or (trigger == "fault" and state == "fault"):
            return self.state
        try:
            self.model.trigger(trigger)
        except Exception as exc:  # a trigger this state does not have: a bug
            self._controller_error(state, exc)
            if state != "fault":
                self.model.trigger("fault")
        return self.state

    def _work(self, state: str) -> str | None:
        """Run ``state``'s work; the trigger to fire (see the module docstring)."""
        ctx = self.ctx
        work = STAGES.get(state)
        try:
            # the hook's time (a debug step, a daemon's pause) counts in the state's phase,
            # as it counts in the manipulation time
            phase = PHASE_OF.get(state)
            if phase is None:
                ctx.phases.reset()  # between runs (idle, done): no attempt's time
            else:
                ctx.phases.enter(phase, ctx.devices.clock())
            if self.on_enter is not None:
                self.on_enter(state, ctx)
            if work is None:
                return None
            if self._stop_now(state):
                raise StopRequested("stop requested before the state's work")
            return work(ctx)
        except StopRequested as exc:
            ctx.log.info("stop_taken", state=state, detail=str(exc))
            if has_tag(self.machine, state, "running"):
                return "interrupt"
            return "stopped" if state == "interrupted" else None
        except AttemptError as exc:
            in_attempt = has_tag(self.machine, state, "attempt")
            if not in_attempt and state != "abort":  # no attempt to abort (``detect``)
                ctx.fault = f"{type(exc).__name__} in {state}: {exc}"
                return "fault"
            message = getattr(exc, "message", str(exc))
            ctx.failure = (abort_reason(exc), separate.STAGE_OF.get(state, "before"), message)
            return "abort" if in_attempt else "fault"  # abort's own retreat failed
        except HardwareError as exc:
            ctx.fault = f"{type(exc).__name__}: {exc}"
            return "fault"
        except Exception as exc:  # a bug: nothing escapes, the arm ends safe (``fault``)
            self._controller_error(state, exc)
            return "fault"

    def _controller_error(self, state: str, exc: Exception) -> None:
        ctx = self.ctx
        ctx.log.error(
            "controller_error",
            state=state,
            attempt=None if ctx.attempt is None else ctx.attempt.record_id,
            error=f"{type(exc).__name__}: {exc}",
            exc_info=exc,
        )
        if ctx.fault is None:
            ctx.fault = f"controller error in {state}: {type(exc).__name__}: {exc}"
            ctx.fault_reason = FailureReason.CONTROLLER_ERROR

    def _stop_now(self, state: str) -> bool:
        ctx = self.ctx
        return (
            ctx.stop_requested.is_set()
            and not ctx.stopping
            and state in STAGES
            and has_tag(self.machine, state, "running")
        )

    def run(self, max_steps: int = 10_000) -> str:
        """Step until ``done`` or ``fault``; the final state."""
        for _ in range(max_steps):
            if self.finished:
                if self.state == "fault" and self.ctx.history[-1:] != ["fault"]:
                    self.step()  # record the fault once
                return self.state
            self.step()
        raise RuntimeError(f"the harvest did not finish in {max_steps} steps")

    def reset(self) -> None:
        """Leave ``fault`` (an operator's explicit reset)."""
        self.ctx.fault = None
        self.ctx.fault_reason = None
        self.model.trigger("reset")


def mermaid(machine: HarvestMachine | None = None) -> str:
    """The machine as a Mermaid state diagram, generated from the live ``transitions``
    machine (its states, events and tags), so it cannot drift from the code.

    Not ``transitions.extensions.diagrams`` (``graph_engine="mermaid"``, no extra
    dependency): that needs a ``HierarchicalGraphMachine`` model, and its output is not
    this plain diagram: a title front matter, style classes with the model's current state
    highlighted (the text depends on where the machine is), ids with dots
    (``separate.drag``), and no end states (``--> [*]``)."""
    m = machine.machine if machine is not None else _build()
    lines = ["stateDiagram-v2", f"    [*] --> {_id(m.initial)}"]
    for name, state in m.states.items():
        if state.states:
            lines.append(f"    state {_id(name)} {{")
            lines.append(f"        [*] --> {_id(name + '.' + state.initial)}")
            for child in state.states:
                lines.append(f'        state "{child}" as {_id(name + "." + child)}')
            lines.append("    }")
    for event_name, event in m.events.items():
        for source, transitions in event.transitions.items():
            for t in transitions:
                lines.append(f"    {_id(source)} --> {_id(t.dest)} : {event_name}")
    lines += [f"    {_id(n)} --> [*]" for n, s in m.states.items() if "terminal" in s.tags]
    return "\n".join(lines)


def _id(name: str) -> str:
    return name.replace(".", "__")


__all__ = ["STATES", "TAGS", "TRANSITIONS", "FailureReason", "HarvestMachine", "mermaid"]
