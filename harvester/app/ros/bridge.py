"""``--ros``: a Zenoh session that speaks ROS 2 the way rmw_zenoh does (ROS 2 Jazzy).

Publishing. Each topic of :data:`~harvester.app.ros.messages.BRIDGE_TOPICS` is a Zenoh
publisher on rmw_zenoh's key expression ``<domain_id>/<topic>/<type>/<type hash>``
(:func:`~harvester.app.ros.messages.key_expr`), e.g.
``0/joint_states/sensor_msgs::msg::dds_::JointState_/RIHS01_a13e...``; the payload is
the message's ROS 2 CDR bytes and the attachment carries what rmw_zenoh attaches to every
sample (:func:`attachment`: sequence number, source time stamp, a 16-byte publisher gid).
Liveliness tokens in rmw_zenoh's graph format (``@ros2_lv/...``: one node,
``/harvester`` in the namespace, and one publisher per topic) let ``ros2 topic list``
and ``ros2 topic echo`` on an rmw_zenoh machine find the topics.

Network. The session is a Zenoh peer that by default listens on the loopback interface
only (``ros.listen``, ``tcp/127.0.0.1:7448``), connects nowhere (``ros.connect``) and never
scouts (multicast and gossip scouting off): nothing outside this machine can reach it
unless the operator says so (``ros.allow_remote`` for a network listener, or a router to
connect to).

Control. The commands of the daemon's Unix socket (``status``, ``pause``, ``resume``,
``stop``, ``next``, ``reset``) are served as a Zenoh queryable on :func:`control_key`
(``@harvester/<domain_id>[/<namespace>]/control``; the verbatim ``@harvester`` chunk keeps
ROS wildcard queries such as ``0/**`` away from it). A query's payload is one JSON object,
``{"cmd": "pause", "token": "..."}``; the reply is one JSON object, exactly what the Unix
socket answers (``{"ok": true, ...}`` or ``{"ok": false, "error": ...}``).

Authorisation is the Unix socket's: file permissions decide who may control the robot.
The socket lives in a directory only its owner can enter (0700); Zenoh has no peer
credentials, so the bridge writes a fresh random secret at every start into
``ros-control.token`` in that same directory (mode 0600; ``ros.control_token_file``
elsewhere, in a directory checked the same way), and only a query carrying that secret is
obeyed: only this user and root can read it. Any other query (no token, a wrong one, not
JSON) gets ``{"ok": false, "error": "not authorised ..."}`` and changes nothing. The
secret is compared in constant time and never logged. A loopback listener alone would
let every local user in; the secret keeps them out, and keeps out anyone a router lets
reach the session.
"""

from __future__ import annotations

import contextlib
import hashlib
import hmac
import json
import os
import secrets
import struct
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from harvester.app.ros import messages as m
from harvester.config import RosConfig
from harvester.errors import RosError
from harvester.logs import get_logger

Handler = Callable[[dict[str, Any]], dict[str, Any]]

#: The file name of the control secret, beside the control socket.
TOKEN_NAME = "ros-control.token"
#: The ROS node name the bridge announces.
NODE_NAME = "harvester"
#: Longest control query payload, bytes (as the Unix socket's line).
MAX_QUERY = 4096


def import_zenoh() -> Any:
    try:
        import zenoh
    except ImportError:
        raise RosError("--ros needs the optional extra 'ros': pip install -e '.[ros]'") from None
    return zenoh


def session_config(ros: RosConfig, *, listen: bool = True, connect: Iterable[str] = ()) -> Any:
    """The Zenoh configuration: a peer listening on ``ros.listen`` (when ``listen``),
    connecting to ``ros.connect`` and ``connect``, scouting off."""
    from harvester.app.zenoh_peer import peer_config

    import_zenoh()  # the one-line error without the extra
    return peer_config([ros.listen] if listen else [], [*ros.connect, *connect])


def attachment(sequence: int, stamp_ns: int, gid: bytes) -> bytes:
    """What rmw_zenoh attaches to a sample, in zenoh-ext serialization: ``int64``
    sequence number, ``int64`` source time stamp (ns), the 16-byte gid as a byte sequence
    (its length as a one-byte LEB128 varint, then the bytes)."""
    if len(gid) != 16:
        raise ValueError(f"a gid is 16 bytes, got {len(gid)}")
    return struct.pack("<qqB", sequence, stamp_ns, 16) + gid


def mangle(name: str) -> str:
    """rmw_zenoh's liveliness-key form of a name: ``/`` -> ``%`` (empty -> ``%``)."""
    return name.replace("/", "%") or "%"


#: QoS of the publishers in rmw_zenoh's liveliness form: defaults (reliable, volatile),
#: keep-last depth 10.
QOS = "::,10:,:,:,,"


def node_token(domain_id: int, zid: str, namespace: str) -> str:
    ns = "/" + namespace.strip("/") if namespace.strip("/") else "/"
    return f"@ros2_lv/{domain_id}/{zid}/0/0/NN/%/{mangle(ns)}/{NODE_NAME}"


def publisher_token(domain_id: int, zid: str, entity: int, topic: m.Topic,
                    namespace: str) -> str:
    ns = "/" + namespace.strip("/") if namespace.strip("/") else "/"
    return (f"@ros2_lv/{domain_id}/{zid}/0/{entity}/MP/%/{mangle(ns)}/{NODE_NAME}/"
            f"{mangle(m.topic_name(topic, namespace))}/{m.dds_type_name(topic.type)}/"
            f"{m.type_hash(topic.type)}/{QOS}")


def control_key(domain_id: int, namespace: str = "") -> str:
    ns = namespace.strip("/")
    return f"@harvester/{domain_id}/{ns}/control" if ns else f"@harvester/{domain_id}/control"


def default_token_path(control_path: str | Path | None = None) -> Path:
    """``ros-control.token`` beside the control socket (its default place when none)."""
    from harvester.app.daemon.control import default_socket_path

    return Path(control_path or default_socket_path()).parent / TOKEN_NAME


def write_token(path: Path) -> str:
    """A fresh secret in ``path`` (mode 0600, its directory ours and closed, 0700)."""
    from harvester.app.daemon.control import ControlError, secure_directory

    try:
        secure_directory(path.parent)
    except ControlError as exc:
        raise RosError(str(exc)) from None
    token = secrets.token_hex(16)
    if path.is_symlink() or (path.exists() and not path.is_file()):
        raise RosError(f"{path}: exists and is not a regular file")
    tmp = path.with_name(f".{path.name}.{os.getpid()}")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(token + "\n")
        os.replace(tmp, path)
    except OSError as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise RosError(f"{path}: cannot write the control token: {exc.strerror or exc}") from None
    return token


def read_token(path: Path) -> str:
    try:
        return path.read_text().strip()
    except OSError as exc:
        raise RosError(f"{path}: cannot read the control token: {exc.strerror or exc}") from None


class Bridge:
    """The Zenoh side: publishers, liveliness tokens, the control queryable. An
    :class:`~harvester.app.ros.tap.Output` of the tap."""

    topics = frozenset(m.BRIDGE_TOPICS)

    def __init__(self, ros: RosConfig, handler: Handler | None = None,
                 token_path: Path | None = None) -> None:
        self.ros = ros
        self.handler = handler
        self.token_path = token_path
        self.log = get_logger("harvester.app.ros.bridge")
        self._session: Any = None
        self._publishers: dict[m.Topic, Any] = {}
        self._gids: dict[m.Topic, bytes] = {}
        self._sequence: dict[m.Topic, int] = {}
        self._tokens: list[Any] = []
        self._queryable: Any = None
        self._token: str | None = None
        self._lock = threading.Lock()
        self.queries = 0
        self.refused = 0

    def open(self) -> Bridge:
        zenoh = import_zenoh()
        ros = self.ros
        try:
            self._session = zenoh.open(session_config(ros))
        except Exception as exc:
            raise RosError(f"ros.listen {ros.listen}: cannot open the Zenoh session: "
                           f"{' '.join(str(exc).split())}") from None
        if self.handler is not None and self.token_path is not None:
            try:
                self._token = write_token(self.token_path)
            except RosError:
                self._session.close()
                self._session = None
                raise
        zid = str(self._session.zid())
        live = self._session.liveliness()
        self._tokens.append(live.declare_token(node_token(ros.domain_id, zid, ros.namespace)))
        for entity, topic in enumerate(m.BRIDGE_TOPICS, start=1):
            key = m.key_expr(topic, ros.domain_id, ros.namespace)
            self._publishers[topic] = self._session.declare_publisher(key)
            lv = publisher_token(ros.domain_id, zid, entity, topic, ros.namespace)
            self._gids[topic] = hashlib.blake2b(lv.encode(), digest_size=16).digest()
            self._sequence[topic] = 0
            self._tokens.append(live.declare_token(lv))
        if self.handler is not None and self._token is not None:
            self._queryable = self._session.declare_queryable(
                control_key(ros.domain_id, ros.namespace), self._on_query)
        self.log.info("ros_bridge_started", listen=ros.listen, connect=list(ros.connect),
                      domain_id=ros.domain_id, namespace=ros.namespace,
                      control=None if self._queryable is None else control_key(
                          ros.domain_id, ros.namespace),
                      token_file=None if self.token_path is None else str(self.token_path))
        return self

    def write(self, topic: m.Topic, data: bytes, stamp_ns: int) -> None:
        pub = self._publishers.get(topic)
        if pub is None:
            return
        seq = self._sequence[topic] + 1
        self._sequence[topic] = seq
        pub.put(data, attachment=attachment(seq, time.time_ns(), self._gids[topic]))

    def health(self) -> dict[str, Any]:
        """The Zenoh link for the diagnostics: peers and routers connected, samples sent,
        control queries answered and refused."""
        peers = routers = 0
        with contextlib.suppress(Exception):  # a closing session has none
            info = self._session.info
            peers, routers = len(info.peers_zid()), len(info.routers_zid())
        return {"zenoh_peers": peers, "zenoh_routers": routers,
                "zenoh_samples": sum(self._sequence.values()),
                "control_queries": self.queries, "control_refused": self.refused}

    # ------------------------------------------------------------------ control

    def answer(self, payload: bytes | None) -> dict[str, Any]:
        """The reply to a control query's payload (see the module's documentation)."""
        self.queries += 1
        if payload is None or len(payload) > MAX_QUERY:
            self.refused += 1
            return {"ok": False, "error": "not authorised: expected one JSON object with "
                                          f"'cmd' and 'token', at most {MAX_QUERY} bytes"}
        from harvester.app.daemon.control import MAX_DEPTH, nesting_depth

        try:
            if nesting_depth(payload) > MAX_DEPTH:
                raise ValueError("nested too deep")
            request = json.loads(payload)
        except (ValueError, RecursionError):
            request = None
        token = request.get("token") if isinstance(request, dict) else None
        if (not isinstance(token, str) or self._token is None
                or not hmac.compare_digest(token.encode(), self._token.encode())):
            self.refused += 1
            self.log.warning("ros_control_refused", reason="no valid token")
            return {"ok": False, "error": f"not authorised: the query must carry the token "
                                          f"of {self.token_path}"}
        if not isinstance(request.get("cmd"), str):
            return {"ok": False, "error": 'expected an object like {"cmd": "status", '
                                          '"token": "..."}'}
        clean = {k: v for k, v in request.items() if k != "token"}
        assert self.handler is not None
        try:
            with self._lock:
                return self.handler(clean)
        except Exception as exc:  # a broken command must not take the bridge down
            self.log.error("ros_control_failed", cmd=clean.get("cmd"), error=repr(exc))
            return {"ok": False, "error": f"{type(exc).__name__}: {exc}"}

    def _on_query(self, query: Any) -> None:
        try:
            payload = None if query.payload is None else query.payload.to_bytes()
            answer = self.answer(payload)
            if answer.get("ok"):
                self.log.info("ros_control", cmd=json.loads(payload or b"{}").get("cmd"))
            query.reply(control_key(self.ros.domain_id, self.ros.namespace),
                        json.dumps(answer, sort_keys=True, default=str))
        except Exception as exc:
            self.log.error("ros_query_failed", error=repr(exc))

    def close(self) -> None:
        if self._session is None:
            return
        with contextlib.suppress(Exception):
            for token in self._tokens:
                token.undeclare()
            if self._queryable is not None:
                self._queryable.undeclare()
            for pub in self._publishers.values():
                pub.undeclare()
        with contextlib.suppress(Exception):
            self._session.close()
        self._session = None
        if self.token_path is not None and self._token is not None:
            with contextlib.suppress(OSError):
                if read_token(self.token_path) == self._token:
                    os.unlink(self.token_path)  # ours still: a later daemon's is left alone
        self.log.info("ros_bridge_stopped", queries=self.queries, refused=self.refused)


def request(ros: RosConfig, cmd: str, token_path: Path, timeout: float = 5.0) -> dict[str, Any]:
    """Send one control command to a bridge listening on ``ros.listen``; its answer."""
    zenoh = import_zenoh()
    token = read_token(token_path)
    conf = session_config(ros, listen=False, connect=[ros.listen])
    try:
        session = zenoh.open(conf)
    except Exception as exc:
        raise RosError(f"ros.listen {ros.listen}: cannot open a Zenoh session: {exc}") from None
    try:
        replies = session.get(control_key(ros.domain_id, ros.namespace),
                              payload=json.dumps({"cmd": cmd, "token": token}), timeout=timeout)
        for reply in replies:
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
        raise RosError(f"{ros.listen}: no harvester answered on "
                       f"{control_key(ros.domain_id, ros.namespace)} within {timeout:g} s")
    finally:
        session.close()
