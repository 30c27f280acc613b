"""How an arm's messages reach the coordinator: a transport is anything with
``request(message: dict) -> dict`` (a JSON object in, the coordinator's JSON reply out).

* :class:`InProcess`: the coordinator in the same process (the simulated row); each
  message goes through JSON both ways, as it would on a wire;
* :class:`ZenohTransport` / :class:`ZenohCoordinator`: a query on the key
  ``<prefix>/coordinator`` of a Zenoh session, answered by the coordinator's queryable
  (``eclipse-zenoh``, imported only here; sessions on loopback with scouting off:
  :func:`zenoh_config`).
"""

from __future__ import annotations

import json
import time
from typing import Any, Protocol

from harvester.app.coordinator.service import Coordinator

#: The key expression prefix of a row's coordinator.
DEFAULT_PREFIX = "harvester/row"


class Transport(Protocol):
    def request(self, message: dict[str, Any]) -> dict[str, Any]: ...


class InProcess:
    """The coordinator called directly, through JSON both ways."""

    def __init__(self, coordinator: Coordinator) -> None:
        self.coordinator = coordinator

    def request(self, message: dict[str, Any]) -> dict[str, Any]:
        reply = self.coordinator.handle(json.loads(json.dumps(message)))
        return json.loads(json.dumps(reply))


def zenoh_config(listen: str | None = None, connect: str | None = None) -> Any:
    """A Zenoh peer configuration on loopback only, with multicast and gossip scouting
    off: it listens on ``listen`` and/or connects to ``connect`` (endpoints such as
    ``tcp/127.0.0.1:7447``) and finds nothing else
    (:func:`harvester.app.zenoh_peer.peer_config`)."""
    from harvester.app.zenoh_peer import peer_config

    return peer_config([listen] if listen else [], [connect] if connect else [])


class ZenohCoordinator:
    """Serves ``coordinator`` on ``<prefix>/coordinator`` of an open Zenoh ``session``
    (a queryable; each query's payload is one message, the reply its answer)."""

    def __init__(self, session: Any, coordinator: Coordinator,
                 prefix: str = DEFAULT_PREFIX) -> None:
        self.key = f"{prefix}/coordinator"
        self.coordinator = coordinator

        def on_query(query: Any) -> None:
            try:
                payload = query.payload
                message = json.loads(payload.to_string() if payload is not None else "{}")
                reply = coordinator.handle(message)
            except ValueError as exc:
                reply = {"kind": "error", "message": f"bad message: {exc}"}
            query.reply(self.key, json.dumps(reply))

        self._queryable = session.declare_queryable(self.key, on_query)

    def close(self) -> None:
        self._queryable.undeclare()


class ZenohTransport:
    """Asks the coordinator on ``<prefix>/coordinator`` over an open Zenoh ``session``."""

    def __init__(self, session: Any, prefix: str = DEFAULT_PREFIX,
                 timeout_s: float = 5.0) -> None:
        self.session = session
        self.key = f"{prefix}/coordinator"
        self.timeout_s = timeout_s

    def connect(self, timeout_s: float = 10.0) -> None:
        """Wait until the coordinator answers (a ``ping``, which changes nothing: a session
        just opened may not have found the coordinator's queryable yet)."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                if self._ask({"kind": "ping"}, 0.5).get("kind") == "ok":
                    return
            except TimeoutError:
                pass
            if time.monotonic() > deadline:
                raise TimeoutError(f"no coordinator on {self.key} within {timeout_s} s")
            time.sleep(0.05)

    def request(self, message: dict[str, Any]) -> dict[str, Any]:
        return self._ask(message, self.timeout_s)

    def _ask(self, message: dict[str, Any], timeout_s: float) -> dict[str, Any]:
        for reply in self.session.get(self.key, payload=json.dumps(message),
                                      timeout=timeout_s):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_string())
            raise ConnectionError(f"coordinator error: {reply.err.payload.to_string()}")
        raise TimeoutError(f"no coordinator answered on {self.key} within {timeout_s} s")
