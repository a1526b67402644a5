"""MCAP files of a run: the one writer (recorder, recovery, synthetic test runs) and a tolerant reader.

File layout (MCAP profile "ros2", so ROS 2 tools, Foxglove and rosbags open it):
- one schema per message type: name = the ROS 2 type (`sensor_msgs/msg/LaserScan`), encoding
  "ros2msg", data = `nmpc_lbf.wire.msgdef(type)` (the project's own types included);
- one channel per Zenoh key: topic "/" + key, message encoding "cdr", metadata
  "offered_qos_profiles" (the YAML rosbag2 writes: reliable, volatile);
- a key outside the wire contract gets a schemaless channel (schema id 0, message encoding
  "application/octet-stream") and its bytes are kept as they came; so do bytes on a contract key
  that are not CDR at all (a second, schemaless channel of the same topic);
- log_time = receive time (ns since the Unix epoch); publish_time = the message's header stamp
  (simulation time) for types whose first field is a std_msgs/Header or a Time, else log_time;
- chunked, zstd, with message indexes and a summary when the file is finished properly.

`iter_messages` reads a finished file through its index in log-time order, and a file cut short
(no summary) record by record up to its last complete chunk.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Iterable, Iterator

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Footer, Header, Message, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from nmpc_lbf.wire.codec import TYPESTORE, msgdef
from nmpc_lbf.wire.keys import type_of_key

PROFILE = "ros2"
SCHEMA_ENCODING = "ros2msg"
MESSAGE_ENCODING = "cdr"
RAW_ENCODING = "application/octet-stream"
LIBRARY = "nmpc-lbf nmpc_log"

# What `ros2 bag record` (rosbag2 Humble, mcap storage) writes for a reliable, volatile publisher:
# history/durability/... as the integers of rmw's enums, "infinite" durations as 2147483647 s.
_INFINITE = "    sec: 2147483647\n    nsec: 4294967295\n"
OFFERED_QOS_PROFILES = (
    "- history: 3\n"
    "  depth: 0\n"
    "  reliability: 1\n"
    "  durability: 2\n"
    "  deadline:\n" + _INFINITE + "  lifespan:\n" + _INFINITE + "  liveliness: 1\n"
    "  liveliness_lease_duration:\n" + _INFINITE + "  avoid_ros_namespace_conventions: false"
)

COMPRESSIONS = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}


@dataclass(frozen=True)
class WriterSettings:
    """How a run file is chunked. The recorder also closes a chunk on a timer (see recorder)."""

    chunk_size: int = 1024 * 1024  # bytes of uncompressed records after which a chunk is closed
    compression: str = "zstd"  # zstd | lz4 | none
    cmd_vel_type: str = "geometry_msgs/msg/TwistStamped"  # or geometry_msgs/msg/Twist (agents' --cmd-vel-type)

    def __post_init__(self) -> None:
        if self.compression not in COMPRESSIONS:
            raise ValueError(f"compression must be one of {sorted(COMPRESSIONS)}, got {self.compression!r}")
        if self.chunk_size < 1024:
            raise ValueError(f"chunk_size must be at least 1024 bytes, got {self.chunk_size}")


@lru_cache(maxsize=None)
def _stamp_layout(typename: str) -> bool:
    """True when the CDR body of `typename` starts with a builtin_interfaces/Time (header or clock)."""
    fields = TYPESTORE.fielddefs[typename][1]
    if not fields:
        return False
    _name, (_nodetype, detail) = fields[0]
    return detail in ("std_msgs/msg/Header", "builtin_interfaces/msg/Time")


_LE_TIME = struct.Struct("<iI")
_BE_TIME = struct.Struct(">iI")


def header_stamp_ns(data: bytes, typename: str | None) -> int | None:
    """The header (or clock) stamp of a CDR message in ns, read at its fixed offset; None if it has none.

    CDR: 4 bytes of encapsulation (byte 1 is 1 for little endian), then int32 sec, uint32 nanosec.
    """
    if typename is None or len(data) < 12 or not _stamp_layout(typename):
        return None
    sec, nanosec = (_LE_TIME if data[1] & 1 else _BE_TIME).unpack_from(data, 4)
    if sec < 0 or nanosec >= 1_000_000_000:
        return None
    return sec * 1_000_000_000 + nanosec


def looks_like_cdr(data: bytes) -> bool:
    """A CDR payload starts with its encapsulation: 0x00, then 0x00 (big) or 0x01 (little endian)."""
    return len(data) >= 4 and data[0] == 0 and data[1] in (0, 1)


def topic_of_key(key: str) -> str:
    return "/" + key


def key_of_topic(topic: str) -> str:
    return topic[1:] if topic.startswith("/") else topic


class RunWriter:
    """An MCAP file of a run, channels made on first use of a key. Not thread-safe: one writer thread."""

    def __init__(self, path: str | Path, settings: WriterSettings = WriterSettings()):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "wb")
        self._writer = Writer(
            self._file, chunk_size=settings.chunk_size, compression=COMPRESSIONS[settings.compression]
        )
        self._writer.start(profile=PROFILE, library=LIBRARY)
        self.settings = settings
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, bool], int] = {}
        self.counts: dict[str, int] = {}  # messages per key
        self.not_cdr: dict[str, int] = {}  # of which on a contract key but not CDR (kept raw)
        self.closed = False

    def schema_id(self, typename: str) -> int:
        if typename not in self._schemas:
            self._schemas[typename] = self._writer.register_schema(
                name=typename, encoding=SCHEMA_ENCODING, data=msgdef(typename).encode()
            )
        return self._schemas[typename]

    def type_of(self, key: str) -> str | None:
        """The wire contract's type of `key`, with cmd_vel's as configured."""
        typename = type_of_key(key)
        if typename is not None and key.endswith("/cmd_vel"):
            return self.settings.cmd_vel_type
        return typename

    def channel_id(self, key: str, raw: bool = False) -> int:
        """Channel of `key`: typed by the wire contract, schemaless outside it or when `raw`."""
        slot = (key, raw)
        if slot not in self._channels:
            typename = None if raw else self.type_of(key)
            if typename is None:
                cid = self._writer.register_channel(topic_of_key(key), RAW_ENCODING, 0, {})
            else:
                cid = self._writer.register_channel(
                    topic_of_key(key),
                    MESSAGE_ENCODING,
                    self.schema_id(typename),
                    {"offered_qos_profiles": OFFERED_QOS_PROFILES},
                )
            self._channels[slot] = cid
            self.counts.setdefault(key, 0)
        return self._channels[slot]

    def write(self, key: str, data: bytes, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        """Append one message; publish time defaults to its header stamp, else the log time.

        Bytes on a contract key that do not even start like CDR go to a schemaless channel of the
        same topic, so they are kept without breaking the typed channel's decoders."""
        typename = self.type_of(key)
        raw = typename is not None and not looks_like_cdr(data)
        if raw:
            self.not_cdr[key] = self.not_cdr.get(key, 0) + 1
        cid = self.channel_id(key, raw)
        if publish_time_ns is None:
            publish_time_ns = None if raw else header_stamp_ns(data, typename)
            if publish_time_ns is None:
                publish_time_ns = log_time_ns
        count = self.counts[key]
        self._writer.add_message(cid, log_time_ns, data, publish_time_ns, sequence=count)
        self.counts[key] = count + 1

    def flush(self) -> None:
        """Close the chunk in progress and hand everything to the OS (survives a SIGKILL of this process)."""
        self._writer.flush()

    def close(self) -> None:
        """Write the last chunk, the summary and the index; the file is complete afterwards."""
        if self.closed:
            return
        self._writer.finish()
        self._file.close()
        self.closed = True

    def __enter__(self) -> "RunWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@dataclass(frozen=True)
class RawMessage:
    """One recorded message as it is in the file."""

    key: str
    typename: str | None  # None on a schemaless channel
    log_time: int  # ns, receive time
    publish_time: int  # ns
    data: bytes
    schema: str = ""  # the channel's ros2msg schema text as recorded ("" when schemaless or another encoding)


@dataclass
class ChunkScan:
    """What a record-by-record scan of a (possibly truncated) file found."""

    profile: str = ""
    complete: bool = False  # the footer was reached
    chunks: int = 0
    bad_tail: str = ""  # why the scan stopped early, if it did


def iter_records(path: str | Path, scan: ChunkScan | None = None) -> Iterator[Schema | Channel | Message]:
    """Schemas, channels and messages of every complete chunk (and loose record) in file order.

    Stops quietly at the first record that is cut short or fails its CRC, noting why in `scan`.
    """
    scan = scan if scan is not None else ChunkScan()
    with open(path, "rb") as stream:
        reader = StreamReader(stream, emit_chunks=True, validate_crcs=False)
        records = reader.records
        while True:
            try:
                record = next(records)
            except StopIteration:
                scan.complete = True
                return
            except (McapError, struct.error, ValueError, UnicodeDecodeError, EOFError) as exc:
                scan.bad_tail = f"{type(exc).__name__}: {exc}"
                return
            if isinstance(record, Header):
                scan.profile = record.profile
            elif isinstance(record, Chunk):
                try:
                    inner = breakup_chunk(record, validate_crc=True)
                except Exception as exc:  # a truncated chunk: short data, bad zstd frame, CRC
                    scan.bad_tail = f"chunk {scan.chunks}: {type(exc).__name__}: {exc}"
                    return
                scan.chunks += 1
                yield from (r for r in inner if isinstance(r, (Schema, Channel, Message)))
            elif isinstance(record, (Schema, Channel, Message)):
                yield record
            elif isinstance(record, Footer):
                scan.complete = True


def _has_index(path: str | Path) -> bool:
    try:
        with open(path, "rb") as stream:
            summary = make_reader(stream).get_summary()
            return summary is not None and len(summary.chunk_indexes) > 0
    except Exception:  # no footer or a torn summary: whatever mcap raises, the file is not indexed
        return False


def _raw(schema: Schema | None, channel: Channel, message: Message) -> RawMessage:
    typed = schema is not None and schema.id != 0
    text = schema.data.decode("utf-8", "replace") if typed and schema.encoding == SCHEMA_ENCODING else ""
    return RawMessage(
        key_of_topic(channel.topic),
        schema.name if typed else None,
        message.log_time,
        message.publish_time,
        bytes(message.data),
        text,
    )


def iter_messages(
    path: str | Path, log_time_order: bool = True, keys: Iterable[str] | None = None
) -> Iterator[RawMessage]:
    """Every message of a run file (only those on `keys`, if given). Uses the index when the file is
    complete (in log-time order, or file order when `log_time_order` is False, which is faster);
    a file cut short is scanned in file order up to its last complete chunk."""
    wanted = None if keys is None else {topic_of_key(k) for k in keys}
    if _has_index(path):
        with open(path, "rb") as stream:
            reader = make_reader(stream)
            topics = None if wanted is None else sorted(wanted)
            for schema, channel, message in reader.iter_messages(topics=topics, log_time_order=log_time_order):
                yield _raw(schema, channel, message)
        return
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    for record in iter_records(path):
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            if wanted is None or record.topic in wanted:
                channels[record.id] = record
        elif record.channel_id in channels:
            channel = channels[record.channel_id]
            yield _raw(schemas.get(channel.schema_id), channel, record)


def list_channels(path: str | Path) -> dict[str, str | None]:
    """key -> type (None when schemaless) of every channel, from the summary or a scan."""
    if _has_index(path):
        with open(path, "rb") as stream:
            summary = make_reader(stream).get_summary()
        return {
            key_of_topic(ch.topic): (summary.schemas[ch.schema_id].name if ch.schema_id in summary.schemas else None)
            for ch in summary.channels.values()
        }
    schemas: dict[int, str] = {}
    result: dict[str, str | None] = {}
    for record in iter_records(path):
        if isinstance(record, Schema):
            schemas[record.id] = record.name
        elif isinstance(record, Channel):
            result[key_of_topic(record.topic)] = schemas.get(record.schema_id)
    return result
