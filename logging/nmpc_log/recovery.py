"""Rebuild a valid MCAP file from one cut short by a crash (`nmpc-lbf record --recover IN OUT`).

The input is read record by record (mcap's StreamReader, chunks checked against their CRC) up to
the first record that is incomplete; every schema, channel and message found before it is written
to a new file with the same writer as the recorder, which then gets a summary and an index.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from mcap.records import Channel, Message, Schema
from mcap.writer import Writer

from nmpc_log.mcap_io import LIBRARY, PROFILE, ChunkScan, iter_records


@dataclass(frozen=True)
class Recovery:
    source: Path
    target: Path
    messages: int
    channels: int
    chunks: int
    first_log_time: int | None
    last_log_time: int | None
    source_complete: bool
    stopped_because: str

    def describe(self) -> str:
        span = (
            f"{(self.last_log_time - self.first_log_time) * 1e-9:.2f} s"
            if self.first_log_time is not None
            else "no messages"
        )
        state = (
            "the input was complete" if self.source_complete else f"input cut: {self.stopped_because or 'end of file'}"
        )
        return (
            f"recovered {self.messages} messages on {self.channels} channels from {self.chunks} chunks "
            f"({span}) into {self.target}; {state}"
        )


def recover(source: str | Path, target: str | Path) -> Recovery:
    """Copy every complete chunk's schemas, channels and messages of `source` into a finished `target`."""
    source, target = Path(source), Path(target)
    if source.resolve() == target.resolve():
        raise ValueError("recover writes a new file: OUT must differ from IN")
    scan = ChunkScan()
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    messages, first, last = 0, None, None
    target.parent.mkdir(parents=True, exist_ok=True)
    with open(target, "wb") as out:
        writer = Writer(out)
        started = False
        for record in iter_records(source, scan):
            if not started:
                writer.start(profile=scan.profile or PROFILE, library=f"{LIBRARY} recovery")
                started = True
            if isinstance(record, Schema):
                if record.id not in schema_ids:
                    schema_ids[record.id] = writer.register_schema(record.name, record.encoding, record.data)
            elif isinstance(record, Channel):
                if record.id not in channel_ids:
                    channel_ids[record.id] = writer.register_channel(
                        record.topic, record.message_encoding, schema_ids.get(record.schema_id, 0), record.metadata
                    )
            elif isinstance(record, Message) and record.channel_id in channel_ids:
                writer.add_message(
                    channel_ids[record.channel_id], record.log_time, record.data, record.publish_time, record.sequence
                )
                messages += 1
                first = record.log_time if first is None else min(first, record.log_time)
                last = record.log_time if last is None else max(last, record.log_time)
        if not started:
            writer.start(profile=scan.profile or PROFILE, library=f"{LIBRARY} recovery")
        writer.finish()
    return Recovery(source, target, messages, len(channel_ids), scan.chunks, first, last, scan.complete, scan.bad_tail)
