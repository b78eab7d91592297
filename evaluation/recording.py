"""Reading a swarm recording (the MCAP file written by ``nodes/recorder.py``), whole, cut or damaged.

:func:`read_recording` gives every message of the file, per topic, decoded:

- a complete file (it ends with the MCAP magic) whose summary can be read is read chunk by
  chunk, by the summary's chunk index, with the summary's schemas and channels, so a damaged
  chunk costs only its own messages (:attr:`Recording.skipped`);
- any other file (a recorder killed before its footer, a damaged summary) is read
  sequentially, record by record; every complete chunk up to the cut is kept, the partial
  record at the end is dropped and :attr:`Recording.truncated` is set.

``evaluation.analyze`` makes the report of what was read.
"""

from __future__ import annotations

import contextlib
import io
import json
import struct
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from sys import intern
from typing import Any

from mcap.exceptions import EndOfFile, RecordLengthLimitExceeded
from mcap.records import Channel, Footer, Message, Schema
from mcap.stream_reader import StreamReader

from shared.schemas import SCHEMAS, MessageError, validate

MAGIC = b"\x89MCAP0\r\n"
PROGRESS_EVERY = 4096
"""Messages between two calls of :func:`read_recording`'s ``progress``."""
Progress = Callable[[Path, int, int], None]
"""``progress(path, bytes read, file size)``."""
CHUNK_OPCODE = 0x06
"""The opcode of an MCAP chunk record."""

@dataclass
class TopicData:
    """One topic (one MCAP channel) of a recording."""

    topic: str
    schema: str | None
    node: str | None
    messages: list[tuple[int, dict[str, Any]]] = field(default_factory=list)
    """(log_time_ns, decoded message) in file order (the recorder's receive order)."""
    schema_data: dict[str, Any] | None = None
    """The channel's JSON Schema, parsed."""
    message_encoding: str = "json"
    undecodable: int = 0
    """Messages whose payload was not a JSON object (not kept in ``messages``; counted in
    ``invalid`` as well)."""
    invalid: int = 0
    """Messages left out (not kept in ``messages``): not a JSON object, or JSON that does not fit
    its channel's schema of this project (a file written by another program, or damaged where no
    CRC looks)."""
    first_invalid: str | None = None
    """What was wrong with the first of them."""


@dataclass
class Recording:
    path: Path
    topics: dict[str, TopicData]
    truncated: bool
    """The file ends before its footer (a crashed recorder): what was read is every complete
    chunk before the cut."""
    error: str | None = None
    """Why reading stopped early, if it did."""
    orphans: int = 0
    """Messages of a channel never defined in the part read (should be 0)."""
    skipped: list[dict[str, Any]] = field(default_factory=list)
    """Damaged records (a chunk whose CRC or compression fails) that were skipped, each
    ``{offset, bytes, error}``: their messages are missing, the rest of the file was read."""

    parts: list[dict[str, Any]] = field(default_factory=list)
    """For a recording read from several files (:func:`read_recordings`): per file, in order,
    ``{path, messages, truncated, error, damaged}``; empty for one file."""

    @property
    def message_count(self) -> int:
        return sum(len(t.messages) for t in self.topics.values())


def read_recordings(paths: list[str | Path], progress: Progress | None = None) -> Recording:
    """Several files of one run's recording (a recorder restarted with ``--new-file`` writes on in
    ``RUN.1.mcap``, ...) read as one: every topic's messages from all files, in log-time order;
    ``truncated`` and ``error`` are the last file's (the recording's end), ``orphans`` and the
    damaged records (each with its file) are summed, and :attr:`Recording.parts` says what each
    file held and how long nothing was recorded before it. Files are taken in the order they were
    written (by their first message), whatever the order given; a file given twice, or files of
    different runs, are refused (ValueError). One path gives :func:`read_recording`'s result.
    ``progress`` is passed on to :func:`read_recording` for each file."""
    if not paths:
        raise ValueError("no recording given")
    seen: set[Path] = set()
    for p in paths:
        real = Path(p).resolve()
        if real in seen:
            raise ValueError(f"{p} is given twice")
        seen.add(real)
    recs = [read_recording(p, progress) for p in paths]
    if len(recs) == 1:
        return recs[0]
    runs = {str(r.path): sorted({t.split("/")[1] for t in r.topics if t.startswith("flock/") and t.count("/") >= 2})
            for r in recs}
    if len({tuple(v) for v in runs.values() if v}) > 1:
        raise ValueError("the files are of different runs: " + "; ".join(f"{p}: {', '.join(v) or '-'}"
                                                                           for p, v in runs.items()))

    def first_time(r: Recording) -> float:
        times = [td.messages[0][0] for td in r.topics.values() if td.messages]
        return min(times) if times else float("inf")

    def last_time(r: Recording) -> float:
        times = [td.messages[-1][0] for td in r.topics.values() if td.messages]
        return max(times) if times else float("-inf")

    recs.sort(key=first_time)  # the order they were written, whatever the order given
    for a, b in zip(recs, recs[1:], strict=False):
        # one recorder writes its files one after the other: files whose times overlap are copies,
        # or the work of two recorders at once, and merged they would count every message twice
        if first_time(b) < last_time(a):
            raise ValueError(f"{a.path} and {b.path} overlap in time ({_utc(first_time(b))} to "
                             f"{_utc(min(last_time(a), last_time(b)))}): the files of one recording follow "
                             "each other; is one a copy of the other, or written by a second recorder?")
    topics: dict[str, TopicData] = {}
    for rec in recs:
        for name, td in rec.topics.items():
            into = topics.get(name)
            if into is None:
                topics[name] = into = TopicData(td.topic, td.schema, td.node, schema_data=td.schema_data,
                                                message_encoding=td.message_encoding)
            into.messages.extend(td.messages)
            into.undecodable += td.undecodable
            into.invalid += td.invalid
            into.first_invalid = into.first_invalid or td.first_invalid
    for td in topics.values():
        td.messages.sort(key=lambda m: m[0])  # stable: file order among equal times
    last = recs[-1]
    skipped = [{**d, "file": str(r.path)} for r in recs for d in r.skipped]
    parts = []
    prev_end = None
    for r in recs:
        times = [t for td in r.topics.values() for t in (td.messages[0][0], td.messages[-1][0]) if td.messages]
        parts.append({"path": str(r.path), "messages": r.message_count, "truncated": r.truncated, "error": r.error,
                      "damaged": sum(1 for d in r.skipped if not d.get("summary")),  # a failed index loses nothing
                      "gap_before_s": (min(times) - prev_end) / 1e9 if times and prev_end is not None else None})
        prev_end = max(times) if times else prev_end
    return Recording(recs[0].path, topics, last.truncated, last.error, sum(r.orphans for r in recs), skipped, parts)


def _utc(ns: float) -> str:
    """A log time [ns since the epoch] as UTC to the millisecond."""
    return datetime.fromtimestamp(ns / 1e9, tz=UTC).strftime("%Y-%m-%d %H:%M:%S.%f")[:-3] + " UTC"


def _node_of(topic: str, channel: Channel, schema: str | None) -> str | None:
    if schema == "liveliness":
        return None
    node = channel.metadata.get("node") if channel.metadata else None
    if node:
        return node
    parts = topic.split("/")
    if len(parts) < 3:
        return None
    from shared.keys import node_of

    try:
        return node_of(topic)
    except (IndexError, ValueError):
        return None


def read_recording(path: str | Path, progress: Progress | None = None) -> Recording:
    """Read every message of an MCAP recording; raises ``ValueError`` if it is not an MCAP file
    at all, never for a truncated or damaged one.

    A complete file (it ends with the magic) whose summary can be read is read chunk by chunk,
    by the summary's chunk index, with the schemas and channels of the summary: a damaged chunk
    is skipped (:attr:`Recording.skipped`) and costs only its own messages. Any other file (a
    recorder killed before its footer, a damaged summary) is read sequentially, record by
    record, up to the cut; a chunk that fails its CRC or decompression there is skipped too.
    ``progress(path, bytes read, file size)``, if given, is called every
    :data:`PROGRESS_EVERY` messages (a long file's reading takes seconds to minutes)."""
    path = Path(path)
    topics: dict[str, TopicData] = {}
    schemas: dict[int, Schema] = {}
    channels: dict[int, TopicData] = {}
    truncated = True
    error: str | None = None
    skipped: list[dict[str, Any]] = []
    count = {"orphans": 0, "messages": 0}
    size = path.stat().st_size

    def take(record: Any) -> None:
        nonlocal truncated
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            if record.id in channels:
                return
            sch = schemas.get(record.schema_id)
            name = sch.name if sch is not None else None
            doc = None
            if sch is not None and sch.encoding == "jsonschema":
                try:
                    doc = json.loads(sch.data)
                except ValueError:
                    doc = None
            td = topics.get(record.topic)
            if td is None:
                td = TopicData(record.topic, name, _node_of(record.topic, record, name), schema_data=doc,
                               message_encoding=record.message_encoding)
                topics[record.topic] = td
            channels[record.id] = td
        elif isinstance(record, Message):
            count["messages"] += 1
            if progress is not None and count["messages"] % PROGRESS_EVERY == 0:
                progress(path, f.tell(), size)
            td = channels.get(record.channel_id)
            if td is None:
                count["orphans"] += 1
                return
            try:
                msg = json.loads(record.data)
            except (ValueError, UnicodeDecodeError):
                msg = None
            if isinstance(msg, dict) and td.schema in SCHEMAS:
                try:
                    validate(msg, td.schema)
                except MessageError as exc:
                    td.invalid += 1
                    td.first_invalid = td.first_invalid or str(exc)
                    return
            if isinstance(msg, dict):
                # one copy of each key and of each short string value (schema, run, node) for the whole
                # file, not one per message: half the memory a recording's messages take
                msg = {intern(k): (intern(v) if type(v) is str and len(v) <= 64 else v) for k, v in msg.items()}
                td.messages.append((record.log_time, msg))
            else:  # not JSON, or JSON that is not an object: no message of this project, left out and said so
                td.undecodable += 1
                td.invalid += 1
                td.first_invalid = td.first_invalid or (
                    "its payload is not JSON" if msg is None else f"its payload is JSON but not an object: {msg!r:.60}")
        elif isinstance(record, Footer):
            truncated = False  # the trailing magic is still checked by the reader

    with open(path, "rb") as f:
        head = f.read(len(MAGIC))
        if len(head) == len(MAGIC) and head != MAGIC:
            raise ValueError(f"{path} is not an MCAP file")
        if len(head) < len(MAGIC):
            if not MAGIC.startswith(head):
                raise ValueError(f"{path} is not an MCAP file")
            return Recording(path, topics, True, "the file is empty" if not head else
                             f"the file ends at byte {len(head)}, inside the MCAP magic", 0)
        # a file that ends with the magic has its end (a footer before it): what fails inside it is
        # damage, not a cut
        complete, summary = _file_end(f, size, skipped)
        if summary is not None:
            for sch in sorted(summary.schemas.values(), key=lambda x: x.id):
                take(sch)
            for ch in sorted(summary.channels.values(), key=lambda x: x.id):
                take(ch)
            for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
                f.seek(ci.chunk_start_offset)
                try:
                    records = _chunk_records(f.read(ci.chunk_length), ci.chunk_length)
                except Exception as exc:  # noqa: BLE001 - a damaged chunk costs its own messages only
                    skipped.append({"offset": ci.chunk_start_offset, "bytes": ci.chunk_length,
                                    "error": _describe(exc)})
                    continue
                for record in records:
                    take(record)
            truncated = False
        else:
            error, damaged_end = _read_sequentially(f, size, complete, take, skipped)
            if damaged_end:  # a complete file, damaged where no summary can lead past it: not a cut
                truncated = False
            elif error is not None:  # stopped early: the file ends before its end, whatever was read
                truncated = True
    for td in topics.values():
        td.messages.sort(key=lambda m: m[0])  # stable: file order among equal times
    return Recording(path, topics, truncated, error, count["orphans"], skipped)


def _chunk_records(data: bytes, length: int) -> list[Any]:
    """The records inside one chunk record (``data``, its bytes as the chunk index gives them),
    its CRC checked; raises on anything that is not one whole, sound chunk."""
    if len(data) != length or len(data) < 9 or data[0] != CHUNK_OPCODE \
            or int.from_bytes(data[1:9], "little") != length - 9:
        raise ValueError("no chunk record at the offset and length the summary gives")
    out: list[Any] = []
    reader = StreamReader(io.BytesIO(data), skip_magic=True, validate_crcs=True, record_size_limit=length)
    with contextlib.suppress(EndOfFile):  # raised once the chunk's records are all out
        out.extend(reader.records)
    return out


def _read_sequentially(f, size: int, complete: bool, take, skipped: list) -> tuple[str | None, bool]:
    """Read the file record by record from its start, passing each to ``take``; returns (why the
    reading stopped early, or None; whether it stopped on damage in a complete file)."""
    f.seek(0)
    # validate_crcs checks each chunk's CRC, and a chunk is yielded only once it is complete, so
    # a cut chunk is dropped whole. No record can be longer than the file: a damaged length is
    # refused rather than read for ever.
    reader = StreamReader(f, validate_crcs=True, record_size_limit=size)
    last_good = 0  # where the last record read whole ends
    while True:
        try:
            for record in reader.records:
                last_good = f.tell()
                take(record)
            if f.tell() < size:  # the closing magic read, and bytes after it: appended to the file
                skipped.append({"offset": f.tell(), "bytes": size - f.tell(), "trailing": True,
                                "error": "bytes after the recording's end (its footer and closing magic), not read"})
            return None, False
        except Exception as exc:  # noqa: BLE001 - a cut, a bad CRC, a damaged chunk or record frame
            end = f.tell()
            short = isinstance(exc, (EndOfFile, struct.error, EOFError, RecordLengthLimitExceeded))
            if not short and last_good < end < size:
                # the damaged record was read whole (its frame is sound): skip it, read on after it
                skipped.append({"offset": last_good, "bytes": end - last_good, "error": _describe(exc)})
                last_good = end
                reader = StreamReader(f, skip_magic=True, validate_crcs=True, record_size_limit=size)
                continue
            if complete:  # the file has its end but no readable summary: the rest cannot be found
                skipped.append({"offset": last_good, "bytes": size - last_good, "error": _describe(exc)})
                return (_unreadable(last_good, size, exc), True)
            # no end of file: a cut (a killed recorder: a record that runs past the end, or claims a
            # length beyond it), or damage before the end of what is there
            if end >= size or isinstance(exc, RecordLengthLimitExceeded):
                return _cut(last_good, size), False
            return _unreadable(last_good, size, exc), False


FOOTER_SIZE = 1 + 8 + 8 + 8 + 4
"""Opcode, record length, summary_start, summary_offset_start, summary_crc."""


def _summary_crc_ok(f, size: int) -> bool:
    """Whether the summary section passes the footer's CRC (MCAP: a CRC32 of every byte from the
    summary's start through the footer's summary_offset_start; 0 means none was written). The
    mcap reader does not check it, so a damaged channel or schema record there would go unseen."""
    footer = size - len(MAGIC) - FOOTER_SIZE
    if footer < len(MAGIC):
        return False
    f.seek(footer)
    raw = f.read(FOOTER_SIZE)
    opcode, _length, start, _offset_start, crc = struct.unpack("<BQQQI", raw)
    if opcode != 0x02:
        return False
    if crc == 0 or start == 0:
        return True
    if not len(MAGIC) <= start <= footer:
        return False
    f.seek(start)
    return zlib.crc32(f.read(footer - start) + raw[:FOOTER_SIZE - 4]) == crc


def _file_end(f, size: int, skipped: list[dict[str, Any]] | None = None) -> tuple[bool, Any]:
    """Whether the open file ends with the MCAP magic, and then its summary if it can be read,
    passes its CRC and indexes its chunks (else None: the file is then read record by record; a
    summary that fails its CRC is noted in ``skipped``)."""
    if size < 2 * len(MAGIC):
        return False, None
    f.seek(size - len(MAGIC))
    if f.read(len(MAGIC)) != MAGIC:
        return False, None
    if not _summary_crc_ok(f, size):
        if skipped is not None:
            start = size - len(MAGIC) - FOOTER_SIZE
            skipped.append({"offset": start, "bytes": FOOTER_SIZE, "summary": True,
                            "error": "the summary section or the footer fails its check (CRC); the file was read "
                                     "record by record instead"})
        return True, None
    try:
        from mcap.reader import make_reader

        f.seek(0)
        summary = make_reader(f).get_summary()
    except Exception:  # noqa: BLE001 - a damaged summary: sequential reading only
        return True, None
    if summary is None or not summary.chunk_indexes:
        return True, None
    return True, summary


def _describe(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__


def _cut(last_good: int, size: int) -> str:
    """Why a file that simply stops (a killed recorder) was read no further."""
    if size <= len(MAGIC):
        return f"the file holds only the {size}-byte MCAP magic: no record"
    if last_good >= size:
        return f"the file ends at byte {size}, after its last complete record, without a footer"
    if last_good <= len(MAGIC):
        return f"the file ends at byte {size}, inside its first record (nothing after the MCAP magic is whole)"
    return f"the file ends at byte {size}, inside the record that starts at byte {last_good} (cut short: no footer)"


def _unreadable(last_good: int, size: int, exc: BaseException) -> str:
    return (f"unreadable record at byte {last_good} of {size} ({_describe(exc)}): the rest of the file, "
            f"{size - last_good} bytes, was not read")
