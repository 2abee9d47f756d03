"""Reading a run log back, closed or cut short, and the run's summary from it.

A log the writer closed ends with a summary section and the footer. A log cut short (the run
was killed, the machine lost power) ends wherever the last write stopped, possibly inside a
record. `read_log` walks the record framing (opcode, length) to the last complete record and
reads up to there with mcap's stream reader: such a log is `truncated`, not an error, and holds
everything up to the writer's last flush.
"""

from __future__ import annotations

import json
import struct
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap_ros2.decoder import DecoderFactory

from hexbot.command import Command
from hexbot.errors import HexbotError
from hexbot.telemetry import schemas

MAGIC = b"\x89MCAP0\r\n"
_RECORD_HEAD = struct.Struct("<BQ")


@dataclass
class LoggedMessage:
    """One decoded message: log time (ns), sequence number, and the ROS 2 message."""

    log_time: int
    sequence: int
    msg: object


@dataclass(frozen=True)
class TickCommand:
    """The walking command one gait tick followed, as the log holds it (/cmd)."""

    tick: int  # the /loop/tick index
    time: float  # s, the tick's time since the loop started
    command: Command


@dataclass
class RunLog:
    """What a log holds: metadata records, attachments and messages by topic."""

    path: Path
    truncated: bool  # the log was never closed (killed run): read up to its last complete record
    size: int  # bytes in the file
    readable: int  # bytes up to the last complete record
    metadata: dict[str, dict] = field(default_factory=dict)  # record name -> {key: JSON-decoded value}
    attachments: dict[str, bytes] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)  # messages per topic, decoded or not
    schemas: dict[str, str] = field(default_factory=dict)  # topic -> schema name
    messages: dict[str, list[LoggedMessage]] = field(default_factory=lambda: defaultdict(list))

    def topic(self, channel: schemas.Channel) -> list[LoggedMessage]:
        return self.messages.get(channel.topic, [])

    def commands(self) -> list[TickCommand]:
        """Each gait tick's command, in tick order (read with the /cmd topic; the ramps have none)."""
        return [TickCommand(m.msg.tick, m.msg.time, Command(m.msg.vx, m.msg.vy, m.msg.wz, m.msg.height,
                                                            m.msg.roll, m.msg.pitch))
                for m in self.topic(schemas.WALK_COMMANDS)]

    @property
    def run(self) -> dict:
        return self.metadata.get(schemas.RUN_METADATA, {})

    @property
    def report(self) -> dict | None:
        """The run report the run wrote as it closed the log, or None."""
        return self.metadata.get(schemas.REPORT_METADATA)


def read_log(path: str | Path, topics: Iterable[str] | None = None) -> RunLog:
    """Read a run log; decode the messages of `topics` (all when None), count every topic's."""
    path = Path(path)
    try:
        with path.open("rb") as f:
            readable, closed = _complete_prefix(f, path)
            f.seek(0)
            log = RunLog(path, not closed, path.stat().st_size, readable)
            _read_records(_Prefix(f, readable), log, set(topics) if topics is not None else None)
    except OSError as e:
        raise HexbotError(f"{path}: cannot read it ({e.strerror or e})") from None
    return log


def _complete_prefix(f, path: Path) -> tuple[int, bool]:
    """Bytes up to the end of the last complete record, and whether the log was closed (footer)."""
    if f.read(len(MAGIC)) != MAGIC:
        raise HexbotError(f"{path}: not an MCAP file (no MCAP magic at its start)")
    size = f.seek(0, 2)
    end = len(MAGIC)
    while True:
        f.seek(end)
        head = f.read(_RECORD_HEAD.size)
        if len(head) < _RECORD_HEAD.size:
            return end, False
        opcode, length = _RECORD_HEAD.unpack(head)
        if opcode == 0 or end + _RECORD_HEAD.size + length > size:
            return end, False  # zeros of a torn write, or a record the writer never finished
        if opcode == Opcode.FOOTER:
            closed = end + _RECORD_HEAD.size + length + len(MAGIC) <= size
            # A footer without the closing magic after it: read up to the footer, as truncated.
            return (end + _RECORD_HEAD.size + length + len(MAGIC), True) if closed else (end, False)
        end += _RECORD_HEAD.size + length


class _Prefix:
    """A binary file seen only up to `limit` bytes."""

    def __init__(self, f, limit: int):
        self.f, self.left = f, limit

    def read(self, n: int = -1) -> bytes:
        n = self.left if n < 0 else min(n, self.left)
        data = self.f.read(n)
        self.left -= len(data)
        return data


def _read_records(stream, log: RunLog, topics: set[str] | None) -> None:
    schemas_by_id: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    decoders: dict[int, object] = {}
    factory = DecoderFactory()
    counts: dict[str, int] = defaultdict(int)
    try:
        for record in StreamReader(stream).records:
            if isinstance(record, Message):
                channel = channels[record.channel_id]
                counts[channel.topic] += 1
                if topics is None or channel.topic in topics:
                    decoder = decoders.get(record.channel_id)
                    if decoder is None:
                        decoder = decoders[record.channel_id] = factory.decoder_for(
                            channel.message_encoding, schemas_by_id.get(channel.schema_id))
                    log.messages[channel.topic].append(
                        LoggedMessage(record.log_time, record.sequence, decoder(record.data)))
            elif isinstance(record, Schema):
                schemas_by_id[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
                log.schemas[record.topic] = schemas_by_id[record.schema_id].name if record.schema_id else ""
            elif isinstance(record, Metadata):
                log.metadata[record.name] = {k: _json(v) for k, v in record.metadata.items()}
            elif isinstance(record, Attachment):
                log.attachments[record.name] = record.data
    except McapError as e:
        if not (log.truncated and type(e).__name__ == "EndOfFile"):
            raise HexbotError(f"{log.path}: corrupt MCAP data ({e})") from None
    except (struct.error, ValueError, KeyError) as e:
        raise HexbotError(f"{log.path}: corrupt MCAP data ({e!r})") from None
    log.counts = dict(counts)


def _json(text: str):
    try:
        return json.loads(text)
    except ValueError:
        return text
