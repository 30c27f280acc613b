"""The harvest cycle as one hierarchical state machine (``transitions``).

This module is the single place that decides what happens next: :data:`STATES` and
:data:`TRANSITIONS` are the whole table. Each state's work is one function in its own
module (``states/<stage>.py``); it returns the name of the trigger to fire, raises
:class:`~states.actions.StageAbort` (-> ``abort``) or a hardware error (-> ``fault``).

    idle -> detect -> align -> separate(bottom_push -> upward_zigzag [-> drag]) -> cut
         -> retreat -> detect ...  (no target left: done)
    abort (from align, separate, cut, retreat) -> detect;  any -> fault -> reset -> idle
    a requested stop (``Context.stop_requested``, from any running state) -> interrupted
         -> done
"""

from __future__ import annotations

from collections.abc import Callable

from transitions.extensions import HierarchicalMachine
from transitions.extensions.nesting import NestedState

from harvester.hardware import HardwareError
from harvester.records import FailureReason
from states import abort, align, cut, detect, fault, idle, interrupted, retreat, separate
from states.actions import StageAbort, StopRequested
from states.context import Context


class _State(NestedState):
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
    "fault",
    "done",
    "interrupted",
]

_ATTEMPT = ["align", "separate", "cut", "retreat"]
_RUNNING = ["idle", "detect", *_ATTEMPT, "abort"]

TRANSITIONS: list[dict] = [
    {"trigger": "start", "source": "idle", "dest": "detect"},
    {"trigger": "target_found", "source": "detect", "dest": "align"},
    {"trigger": "finished", "source": "detect", "dest": "done"},
    {"trigger": "aligned", "source": "align", "dest": "separate"},
    {"trigger": "pushed", "source": "separate.bottom_push", "dest": "separate.upward_zigzag"},
    {"trigger": "swallowed", "source": "separate.upward_zigzag", "dest": "cut"},
    {"trigger": "swallowed_drag", "source": "separate.upward_zigzag", "dest": "separate.drag"},
    {"trigger": "dragged", "source": "separate.drag", "dest": "cut"},
    {"trigger": "cut", "source": "cut", "dest": "retreat"},
    {"trigger": "delivered", "source": "retreat", "dest": "detect"},
    {"trigger": "abort", "source": _ATTEMPT, "dest": "abort"},
    {"trigger": "recovered", "source": "abort", "dest": "detect"},
    {"trigger": "fault", "source": "*", "dest": "fault"},
    {"trigger": "reset", "source": "fault", "dest": "idle"},
    {"trigger": "interrupt", "source": _RUNNING, "dest": "interrupted"},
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
    "fault": fault.run,
    "interrupted": interrupted.run,
}

#: States that end a run (``fault`` until an explicit reset).
TERMINAL = ("done", "fault")

#: The leaf states a requested stop leaves for ``interrupted``.
_RUNNING_LEAVES = tuple(s for s in STAGES if s.split(".")[0] in _RUNNING)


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
        self.machine = _Machine(
            model=self.model,
            states=STATES,
            transitions=TRANSITIONS,
            initial="idle",
            auto_transitions=False,
            model_attribute="state",
        )

    @property
    def state(self) -> str:
        return self.model.state

    @property
    def finished(self) -> bool:
        return self.state in TERMINAL

    def step(self) -> str:
        """Do the current state's work and fire the trigger it names; the new state."""
        state = self.state
        self.ctx.history.append(state)
        work = STAGES.get(state)
        try:
            if self.on_enter is not None:
                self.on_enter(state, self.ctx)
            if work is None:
                return state
            if self._stop_now(state):
                raise StopRequested("stop requested before the state's work")
            trigger = work(self.ctx)
        except StopRequested as exc:
            self.ctx.log.info("stop_taken", state=state, detail=str(exc))
            trigger = (
                "interrupt"
                if state in _RUNNING_LEAVES
                else ("stopped" if state == "interrupted" else None)
            )
        except StageAbort as exc:
            stage = separate.STAGE_OF.get(state, "before")
            self.ctx.failure = (exc.reason, stage, exc.message)
            trigger = "abort" if state != "abort" else "fault"
        except HardwareError as exc:
            self.ctx.fault = f"{type(exc).__name__}: {exc}"
            trigger = "fault"
        if trigger is None:
            return self.state
        if trigger == "fault" and state == "fault":
            return self.state
        self.model.trigger(trigger)
        return self.state

    def _stop_now(self, state: str) -> bool:
        ctx = self.ctx
        return ctx.stop_requested.is_set() and not ctx.stopping and state in _RUNNING_LEAVES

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
        self.model.trigger("reset")


def mermaid(machine: HarvestMachine | None = None) -> str:
    """The machine as a Mermaid state diagram, generated from the live ``transitions``
    machine (its states and events), so it cannot drift from the code."""
    m = (
        machine.machine
        if machine is not None
        else _Machine(
            states=STATES, transitions=TRANSITIONS, initial="idle", auto_transitions=False
        )
    )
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
    lines += [f"    {_id(t)} --> [*]" for t in TERMINAL]
    return "\n".join(lines)


def _id(name: str) -> str:
    return name.replace(".", "__")


__all__ = ["STATES", "TRANSITIONS", "FailureReason", "HarvestMachine", "mermaid"]
