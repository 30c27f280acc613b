"""``--record FILE.mcap``: the bridge's messages, the camera images, each target's point
cloud and the tool paths, in an MCAP file that Foxglove and ``ros2 bag`` open.

The file has the ``ros2`` profile; each type's schema is its ``ros2msg`` definition with
its dependencies (from rosbags, :func:`~harvester.app.ros.messages.msgdef`) and each
message is the same ROS 2 CDR bytes the bridge publishes (``cdr`` encoding), so what
``mcap_ros2.decoder.DecoderFactory`` (Foxglove, ``ros2 bag``) reads back is exactly what went
out on Zenoh. Chunks are zstd-compressed; ``--record`` runs the :class:`Recorder` in a
child process (:class:`RecorderProcess`), where that compression cannot hold up the
control loop's interpreter lock. (mcap-ros2-support's own ``Writer`` encodes
dictionaries itself; writing rosbags' bytes through the ``mcap`` writer keeps a single
encoder for the bridge and the recorder.)

:func:`info` summarises a recording (``harvester record info FILE``): channels, types,
message counts, time span; a file that is not a readable MCAP is a
:class:`~harvester.errors.DataError`, one line naming it.
"""

from __future__ import annotations

import contextlib
import struct
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

from harvester.app.ros import messages as m
from harvester.errors import DataError

LIBRARY = "strawberry-harvester recorder (rosbags CDR)"


class Recorder:
    """An :class:`~harvester.app.ros.tap.Output` writing MCAP to ``path``."""

    def __init__(self, path: str | Path, namespace: str = "", images: bool = True,
                 compression: str = "zstd") -> None:
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        self.namespace = namespace
        topics = set(m.RECORDER_TOPICS)
        if not images:
            topics -= {m.RGB, m.DEPTH, m.INFO}
        self.topics = frozenset(topics)
        try:
            self._file: IO[bytes] | None = open(self.path, "wb")
        except OSError as exc:
            raise DataError(f"--record {self.path}: cannot write there: "
                            f"{exc.strerror or exc}") from None
        self._writer = Writer(self._file, compression=CompressionType[compression.upper()])
        self._writer.start(profile="ros2", library=LIBRARY)
        self._schemas: dict[str, int] = {}
        self._channels: dict[m.Topic, int] = {}
        self._sequence: Counter[m.Topic] = Counter()
        self.messages = 0

    def _channel(self, topic: m.Topic) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            sid = self._schemas.get(topic.type)
            if sid is None:
                sid = self._writer.register_schema(topic.type, "ros2msg",
                                                   m.msgdef(topic.type).encode())
                self._schemas[topic.type] = sid
            cid = self._writer.register_channel(m.topic_name(topic, self.namespace), "cdr", sid)
            self._channels[topic] = cid
        return cid

    def write(self, topic: m.Topic, data: bytes, stamp_ns: int) -> None:
        if self._file is None:
            return
        self._sequence[topic] += 1
        self._writer.add_message(self._channel(topic), log_time=stamp_ns, data=data,
                                 publish_time=stamp_ns, sequence=self._sequence[topic])
        self.messages += 1

    def close(self) -> None:
        if self._file is None:
            return
        try:
            self._writer.finish()
        finally:
            self._file.close()
            self._file = None


class RecorderProcess:
    """A :class:`Recorder` in a child process: the same output, but the chunks' zstd
    compression (which holds the interpreter lock for milliseconds per chunk) happens
    there, so a capture's images never delay this process's control loop. The serialized
    messages go through a pipe (the writes release the lock); a full pipe makes only the
    tap's publisher thread wait. An :class:`~harvester.app.ros.tap.Output`."""

    def __init__(self, path: str | Path, namespace: str = "", images: bool = True) -> None:
        import multiprocessing as mp

        self.path = Path(path)
        topics = set(m.RECORDER_TOPICS)
        if not images:
            topics -= {m.RGB, m.DEPTH, m.INFO}
        self.topics = frozenset(topics)
        self._index = {t: i for i, t in enumerate(m.RECORDER_TOPICS)}
        ctx = mp.get_context("spawn")  # never fork a process that runs Zenoh's threads
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_record_in_child,
                                 args=(str(self.path), namespace, images, child),
                                 name="mcap-recorder", daemon=True)
        self._proc.start()
        child.close()
        answer = self._conn.recv() if self._conn.poll(60) else "the recorder did not start"
        if answer != "ok":
            self._proc.join(5)
            raise DataError(str(answer))
        self._broken = False
        self.messages = 0

    def health(self) -> dict[str, Any]:
        return {"recorded": self.messages, "recorder_ok": not self._broken}

    def write(self, topic: m.Topic, data: bytes, stamp_ns: int) -> None:
        if self._broken:
            return
        try:
            self._conn.send_bytes(struct.pack("<HQ", self._index[topic], stamp_ns))
            self._conn.send_bytes(data)
        except OSError as exc:
            self._broken = True
            raise DataError(f"--record {self.path}: the recorder process is gone: {exc}") from None
        self.messages += 1

    def close(self) -> None:
        if self._proc is None:
            return
        try:
            if not self._broken:
                self._conn.send_bytes(b"")
                if self._conn.poll(120):
                    self._conn.recv()
        except (OSError, EOFError):
            pass
        finally:
            self._proc.join(30)
            self._conn.close()
            self._proc = None


def _record_in_child(path: str, namespace: str, images: bool, conn: Any) -> None:
    try:
        rec = Recorder(path, namespace, images)
    except Exception as exc:
        conn.send(str(exc))
        return
    conn.send("ok")
    try:
        while True:
            header = conn.recv_bytes()
            if not header:
                break
            index, stamp = struct.unpack("<HQ", header)
            rec.write(m.RECORDER_TOPICS[index], conn.recv_bytes(), stamp)
    except EOFError:
        pass  # the parent died: close the file properly all the same
    finally:
        rec.close()
        with contextlib.suppress(OSError):
            conn.send(rec.messages)


@dataclass(frozen=True)
class ChannelInfo:
    topic: str
    type: str
    encoding: str
    messages: int


@dataclass(frozen=True)
class RecordingInfo:
    """What :func:`info` found: the channels, and the span of the messages (ns)."""

    path: str
    profile: str
    channels: tuple[ChannelInfo, ...]
    messages: int
    start_ns: int | None
    end_ns: int | None
    truncated: bool = False

    @property
    def duration_s(self) -> float:
        if self.start_ns is None or self.end_ns is None:
            return 0.0
        return (self.end_ns - self.start_ns) / 1e9


def info(path: str | Path) -> RecordingInfo:
    """Summarise the MCAP file at ``path`` from its summary section (statistics), or by
    reading every message when it has none or it is unreadable (a recording cut short:
    what was written whole up to the cut is counted, and ``truncated`` says so)."""
    from mcap.reader import NonSeekingReader, make_reader

    p = Path(path)
    if not p.is_file():
        raise DataError(f"{p}: no such file" if not p.exists() else f"{p}: not a file")
    try:
        with open(p, "rb") as f:
            reader = make_reader(f)
            header = reader.get_header()
            try:
                summary, cut = reader.get_summary(), False
            except Exception:  # no readable footer and summary: cut short
                summary, cut = None, True
            if summary is not None and summary.statistics is not None:
                stats = summary.statistics
                counts = dict(stats.channel_message_counts)
                channels, schemas = summary.channels, summary.schemas
                start, end = stats.message_start_time, stats.message_end_time
                total = stats.message_count
                if total == 0:
                    start = end = None
                truncated = False
            else:
                f.seek(0)
                counts, channels, schemas, start, end, total, truncated = _scan(
                    NonSeekingReader(f, validate_crcs=True))
                truncated = truncated or cut
    except DataError:
        raise
    except Exception as exc:  # every way a file can be broken: one line naming it
        raise DataError(f"{p}: not a readable MCAP file ({type(exc).__name__}: "
                        f"{' '.join(str(exc).split())[:200]})") from None
    rows = tuple(sorted(
        (ChannelInfo(ch.topic, schemas[ch.schema_id].name if ch.schema_id in schemas else "",
                     ch.message_encoding, int(counts.get(cid, 0)))
         for cid, ch in channels.items()), key=lambda c: c.topic))
    return RecordingInfo(str(p), header.profile, rows, int(total), start, end, truncated)


def _scan(reader: Any) -> tuple[dict[int, int], dict[int, Any], dict[int, Any], int | None,
                                int | None, int, bool]:
    counts: Counter[int] = Counter()
    channels: dict[int, Any] = {}
    schemas: dict[int, Any] = {}
    start = end = None
    truncated = False
    try:
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            counts[channel.id] += 1
            channels[channel.id] = channel
            if schema is not None:
                schemas[schema.id] = schema
            t = message.log_time
            start = t if start is None else min(start, t)
            end = t if end is None else max(end, t)
    except Exception:
        if not counts:
            raise
        truncated = True  # cut short: what came before the cut counts
    return dict(counts), channels, schemas, start, end, sum(counts.values()), truncated


def format_info(rec: RecordingInfo) -> str:
    """The summary for a person."""
    from datetime import UTC, datetime

    def when(ns: int | None) -> str:
        if ns is None:
            return "-"
        return datetime.fromtimestamp(ns / 1e9, UTC).strftime("%Y-%m-%d %H:%M:%S.%f")[:-3]

    cut = " (truncated: the messages before the cut are counted)" if rec.truncated else ""
    lines = [
        f"{rec.path}: profile {rec.profile or '-'}, {len(rec.channels)} channels, "
        f"{rec.messages} messages{cut}",
        f"  time span: {when(rec.start_ns)} .. {when(rec.end_ns)} UTC "
        f"({rec.duration_s:.3f} s)",
    ]
    width = max([len(c.topic) for c in rec.channels] + [5])
    twidth = max([len(c.type) for c in rec.channels] + [4])
    lines.append(f"  {'topic':<{width}s}  {'type':<{twidth}s}  messages")
    for c in rec.channels:
        lines.append(f"  {c.topic:<{width}s}  {c.type:<{twidth}s}  {c.messages:8d}")
    return "\n".join(lines)


def add_subcommands(sub: Any) -> None:
    """``harvester record info FILE``."""
    p = sub.add_parser("record", help="MCAP recordings of harvests (--record FILE.mcap)")
    rsub = p.add_subparsers(dest="record_command", required=True, metavar="COMMAND")
    i = rsub.add_parser("info", help="channels, types, message counts and time span")
    i.add_argument("file", metavar="FILE.mcap")
    i.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    i.set_defaults(func=_info_command)


def _info_command(args: Any, config: Any) -> int:
    import json

    try:
        rec = info(args.file)
    except ModuleNotFoundError as exc:
        raise DataError(f"record info needs the optional extra 'ros' ({exc.name}): "
                        "pip install -e '.[ros]'") from None
    if args.json:
        from dataclasses import asdict

        out = asdict(rec)
        out["duration_s"] = rec.duration_s
        print(json.dumps(out, sort_keys=True))
    else:
        print(format_info(rec))
    return 0

