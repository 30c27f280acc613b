"""``harvester coordinator``: the row's coordinator as a small long-running process, and
the arm daemon's link to it (``[coordinator]``, ``harvester daemon --coordinator``).

The coordinator opens a Zenoh peer session that listens on ``coordinator.endpoint``
(loopback by default, ``tcp/127.0.0.1:7449``; scouting off, so it finds nothing and
nothing finds it but what connects to that endpoint) and serves the
:class:`~harvester.app.coordinator.service.Coordinator` on ``<prefix>/coordinator``
until SIGTERM or SIGINT (exit 0). Each arm daemon opens its own session that connects to
that endpoint and asks there for every target
(:class:`~harvester.app.coordinator.client.ArmClient`, installed as the section's
``Context.chooser``).
"""

from __future__ import annotations

import argparse
import dataclasses
import signal
import threading
from typing import Any

from harvester.config import Config, CoordinatorConfig
from harvester.errors import CoordinatorError, UsageError
from harvester.logs import get_logger


def open_session(listen: str | None = None, connect: str | None = None) -> Any:
    """A Zenoh peer session on ``listen`` / to ``connect`` (scouting off); a
    :class:`CoordinatorError` when it cannot be opened. A session that connects opens
    even when nobody listens there yet (it keeps trying)."""
    try:
        import zenoh
    except ImportError:
        raise CoordinatorError("the coordinator needs the optional extra 'ros' "
                               "(eclipse-zenoh): pip install -e '.[ros]'") from None
    from harvester.app.coordinator.transport import zenoh_config

    try:
        return zenoh.open(zenoh_config(listen=listen, connect=connect))
    except Exception as exc:  # zenoh.ZError: the endpoint is taken, malformed, ...
        detail = " ".join(str(exc).split(" at /")[0].split())
        raise CoordinatorError(f"cannot open a Zenoh session on {listen or connect}: "
                               f"{detail}") from None


def with_overrides(config: Config, flags: dict[str, str], **changes: Any) -> Config:
    """``config`` with ``[coordinator]`` keys changed from the command line (``None``
    values left out), checked as a file's would be (bounds and cross-checks); a
    :class:`UsageError` naming the option (``flags``: key -> option) otherwise."""
    from harvester.config import ConfigError, config_from_mapping

    changes = {k: v for k, v in changes.items() if v is not None}
    if not changes:
        return config
    merged = {**dataclasses.asdict(config.coordinator), **changes}
    try:
        section = config_from_mapping({"coordinator": merged}, "<command line>").coordinator
    except ConfigError as exc:
        key = (exc.key or "").removeprefix("coordinator.")
        raise UsageError(f"{flags.get(key, 'coordinator.' + key)}: {exc.problem}") from None
    return dataclasses.replace(config, coordinator=section)


class LoggedCoordinator:
    """A :class:`~harvester.app.coordinator.service.Coordinator` whose messages and
    replies are logged (targets, hand-overs, leaves and errors at info, the rest at
    debug)."""

    def __init__(self, coordinator: Any) -> None:
        self.coordinator = coordinator
        self.log = get_logger("harvester.app.coordinator")

    def handle(self, message: dict[str, Any]) -> dict[str, Any]:
        reply = self.coordinator.handle(message)
        kind = message.get("kind") if isinstance(message, dict) else None
        fields = {"arm": message.get("arm") if isinstance(message, dict) else None,
                  "section": message.get("section") if isinstance(message, dict) else None}
        if reply.get("kind") == "error":
            self.log.warning("coordinator_bad_message", message_kind=kind,
                             error=reply.get("message"), **fields)
        elif reply.get("kind") == "target":
            self.log.info("coordinator_assigned", index=reply["index"],
                          handed_over=reply["handed_over"], **fields)
        elif kind == "leave":
            self.log.info("coordinator_arm_left", away=bool(message.get("away")),
                          finished=message.get("finished"), **fields)
        elif kind != "ping":
            self.log.debug("coordinator_reply", message_kind=kind, reply=reply["kind"],
                           move=reply.get("move"), **fields)
        return reply


def add_subcommands(sub: Any) -> None:
    """Add ``coordinator`` to the ``harvester`` subcommand parsers."""
    from harvester.app.cli.options import add_config, add_int, add_metres

    p = sub.add_parser(
        "coordinator",
        help="the two-arm coordinator: serve target assignments to arm daemons over Zenoh",
        description="Serve the row's coordinator (issue #20, part 3) on a Zenoh endpoint "
        "([coordinator] endpoint, loopback by default) until SIGTERM/SIGINT: the arm "
        "daemons ([coordinator] enabled, or harvester daemon --coordinator) ask it for "
        "every target. Logs on stderr.",
    )
    add_config(p)
    add_int(p, "--arms", lo=1, hi=64, default=2,
            help="arms on the row: no target is given before each has said what it sees "
                 "(default 2)")
    add_metres(p, "--clearance",
               help="least distance along the row between two arms' working intervals, m "
                    "(default: coordinator.clearance_m)")
    p.add_argument("--endpoint", metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on (default: coordinator.endpoint)")
    p.set_defaults(func=_coordinator_command)


def _coordinator_command(args: argparse.Namespace, config: Config) -> int:
    from harvester.app.coordinator.core import Rules
    from harvester.app.coordinator.service import Coordinator
    from harvester.app.coordinator.transport import ZenohCoordinator

    config = with_overrides(config, {"endpoint": "--endpoint", "clearance_m": "--clearance"},
                            endpoint=args.endpoint, clearance_m=args.clearance)
    cc = config.coordinator
    log = get_logger("harvester.app.coordinator")
    coordinator = Coordinator(Rules(clearance=cc.clearance_m), expect=range(args.arms))
    stop = threading.Event()
    caught: list[str] = []

    def on_signal(signum: int, frame: object) -> None:
        caught.append(signal.Signals(signum).name)
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        session = open_session(listen=cc.endpoint)
        try:
            serving = ZenohCoordinator(session, LoggedCoordinator(coordinator),  # type: ignore[arg-type]
                                       prefix=cc.prefix)
            log.info("coordinator_started", endpoint=cc.endpoint, key=serving.key,
                     arms=args.arms, clearance_m=cc.clearance_m)
            while not stop.wait(0.5):
                pass
            serving.close()
        finally:
            session.close()
    finally:
        for s, handler in old.items():
            signal.signal(s, handler)
    log.info("coordinator_stopped", signal=caught[0] if caught else None,
             **dict(coordinator.counts))
    return 0


class ArmLink:
    """An arm daemon's link to the coordinator (``[coordinator] enabled``): its own Zenoh
    session connecting to ``coordinator.endpoint``, and a fresh
    :class:`~harvester.app.coordinator.client.ArmClient` for each section."""

    def __init__(self, config: CoordinatorConfig) -> None:
        self.endpoint = config.endpoint
        self.prefix = config.prefix
        self.log = get_logger("harvester.app.coordinator")
        self.session: Any = None
        self.transport: Any = None
        #: The coordinator stopped answering in this section (no more requests to it).
        self.lost = False

    def open(self) -> ArmLink:
        from harvester.app.coordinator.transport import ZenohTransport

        self.session = open_session(connect=self.endpoint)
        self.transport = ZenohTransport(self.session, prefix=self.prefix)
        return self

    def close(self) -> None:
        if self.session is not None:
            self.session.close()
            self.session = None

    def wait_until_reachable(self, stop: threading.Event, alive: Any = None) -> bool:
        """Wait until the coordinator answers (one error logged while it does not; the
        daemon harvests nothing meanwhile); False when ``stop`` came first. ``alive()``
        is called about every second (the watchdog's sign of life)."""
        logged = False
        while not stop.is_set():
            try:
                self.transport.connect(timeout_s=1.0)
            except (TimeoutError, ConnectionError) as exc:
                if not logged:
                    self.log.error("coordinator_unreachable", endpoint=self.endpoint,
                                   error=str(exc),
                                   action="not harvesting until the coordinator answers")
                    logged = True
                if alive is not None:
                    alive()
                continue
            self.lost = False
            self.log.info("coordinator_connected", endpoint=self.endpoint,
                          key=self.transport.key, after_error=logged)
            return True
        return False

    def hooks(self, config: CoordinatorConfig, section: int, stop: threading.Event,
              alive: Any = None) -> dict[str, Any]:
        """``run_harvest`` hooks for one section: ``on_start`` installs the chooser (a
        stop, or a coordinator that stops answering, ends the section's choosing: no
        target without the coordinator; ``alive()`` is called at each look, a sign of
        life for the watchdog while the arm waits), ``on_enter`` tells it when the arm is
        at its target, ``on_finish`` tells it the arm leaves the section (out of the way
        first unless it ended in a fault)."""
        from harvester.app.coordinator.client import ArmClient

        client = ArmClient(config.arm, config.base_x, self.transport, wait_s=config.wait_s,
                           max_wait_s=config.max_wait_s, section=section)
        errors = (TimeoutError, ConnectionError, RuntimeError)

        def lost(ctx: Any, exc: Exception) -> None:
            self.lost = True
            ctx.log.error("coordinator_lost", endpoint=self.endpoint, error=str(exc),
                          action="no more targets in this section")

        def chooser(ctx: Any, candidates: list[Any]) -> Any:
            if stop.is_set() or self.lost:
                return None
            if alive is not None:
                alive()
            try:
                return client(ctx, candidates)
            except errors as exc:
                lost(ctx, exc)
                return None

        def on_start(ctx: Any) -> None:
            ctx.chooser = chooser

        def on_enter(state: str, ctx: Any) -> None:
            if not self.lost:
                try:
                    client.on_enter(state, ctx)
                except errors as exc:
                    lost(ctx, exc)

        def on_finish(ctx: Any, final: str) -> None:
            if self.lost:
                return
            try:  # on a stop the daemon's park (after this) moves the arm
                client.leave(ctx, move=final == "done" and not stop.is_set(), away=True)
            except errors as exc:
                lost(ctx, exc)

        return {"on_start": on_start, "on_enter": on_enter, "on_finish": on_finish,
                "client": client}
