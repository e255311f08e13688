"""Reads a flight record v2 (MCAP, runtime/flight/mcap_writer.py; any MCAP writer's file with our header).

`open_record(path)` checks the magic, reads the footer and summary if they are there (`complete`), and finds
our header: the Metadata record named "lidarpilot" (through the summary's MetadataIndex, or by scanning the
data section's top-level records of a cut file, skipping over chunks). `messages()` then streams the data
section record by record - one chunk in memory at a time, never the whole file - and stops cleanly at the
last complete record of a cut file (a killed daemon, a full disk): `truncated_at_offset` and `cut_reason`
say where and why. `check()` reads every message and sums up what is there (`lidarpilot record check`).

Anything malformed is a RecordError (runtime/record.py's) naming the file and the byte offset:
"record FILE: offset N: ...". A chunk whose CRC-32 does not match is an error, not a cut: its bytes are
all there but wrong.
"""

from __future__ import annotations

import json
import struct
import zlib
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from runtime.files import InputFileError, open_regular
from runtime.flight.mcap_writer import MAGIC, Op
from runtime.record import RecordError

__all__ = ["open_record", "RecordFile", "McapMessage", "RecordCheck", "RecordError", "HEADER_NAME",
           "MAX_RECORD_BYTES"]

HEADER_NAME = "lidarpilot"
"""The Metadata record holding our header."""
MAX_RECORD_BYTES = 256 << 20
"""Longest record read into memory (our chunks are ~1 s of data, well under 1 MiB each): a longer one is refused."""
MAX_METADATA_KEPT = 1000
"""Metadata records `messages()` keeps (ours: the header and one per lidar identified)."""
_FOOTER_BYTES = 1 + 8 + 8 + 8 + 4  # opcode, length, summary_start, summary_offset_start, summary_crc
_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")
_RECORD_HEAD = struct.Struct("<BQ")
_MESSAGE_HEAD = struct.Struct("<HIQQ")


@dataclass(frozen=True, slots=True)
class McapMessage:
    topic: str
    schema_name: str
    message_encoding: str
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    data: bytes

    def json(self) -> Any:
        """The message's JSON (ValueError if it is not JSON)."""
        return json.loads(self.data)


@dataclass
class RecordCheck:
    """What `check()` found: complete or cut (and where), messages per topic, decisions readable, time span."""

    path: str
    complete: bool
    file_bytes: int
    messages: dict[str, int] = field(default_factory=dict)
    decisions: int = 0
    """/policy/decision messages whose JSON is an object with a decision number."""
    unreadable_decisions: int = 0
    chunks: int = 0
    t_first_ns: int | None = None
    t_last_ns: int | None = None
    truncated_at_offset: int | None = None
    cut_reason: str | None = None
    header: dict[str, Any] = field(default_factory=dict)
    lidar_setups: list[dict[str, Any]] = field(default_factory=list)
    """Each "lidar_setup" Metadata record (the device identified, after each reconnect), values parsed."""

    @property
    def bytes_lost(self) -> int:
        """Bytes after the last complete record (0 for a complete file)."""
        return 0 if self.truncated_at_offset is None else self.file_bytes - self.truncated_at_offset

    @property
    def span_s(self) -> float:
        return 0.0 if self.t_first_ns is None else (self.t_last_ns - self.t_first_ns) / 1e9

    def to_dict(self) -> dict[str, Any]:
        return {"path": self.path, "complete": self.complete, "file_bytes": self.file_bytes,
                "messages": dict(self.messages), "decisions": self.decisions,
                "unreadable_decisions": self.unreadable_decisions, "chunks": self.chunks,
                "t_first_ns": self.t_first_ns, "t_last_ns": self.t_last_ns, "span_s": self.span_s,
                "truncated_at_offset": self.truncated_at_offset, "bytes_lost": self.bytes_lost,
                "cut_reason": self.cut_reason, "lidar_setups": self.lidar_setups}


class _Cut(Exception):
    """The file ends inside a record (internal: turned into truncated_at_offset / cut_reason)."""

    def __init__(self, offset: int, reason: str):
        super().__init__(reason)
        self.offset, self.reason = offset, reason


class _Damaged(_Cut):
    """A chunk whose CRC-32 does not match (internal: an error in a complete file, the cut of a cut one)."""


class _Body:
    """A cursor over one record's body; a field that runs past its end is a RecordError at `offset`."""

    def __init__(self, data: bytes | memoryview, offset: int, error):
        self.data, self.pos, self.offset, self._error = data, 0, offset, error

    def take(self, n: int) -> bytes | memoryview:
        if self.pos + n > len(self.data):
            raise self._error(self.offset, f"a field runs past the end of its record ({len(self.data)} bytes)")
        b = self.data[self.pos:self.pos + n]
        self.pos += n
        return b

    def u16(self) -> int:
        return _U16.unpack(self.take(2))[0]

    def u32(self) -> int:
        return _U32.unpack(self.take(4))[0]

    def u64(self) -> int:
        return _U64.unpack(self.take(8))[0]

    def string(self) -> str:
        raw = self.take(self.u32())
        try:
            return bytes(raw).decode("utf-8")
        except UnicodeDecodeError:
            raise self._error(self.offset, "a string field is not UTF-8") from None

    def string_map(self) -> dict[str, str]:
        end = self.u32() + self.pos
        if end > len(self.data):
            raise self._error(self.offset, "a map field runs past the end of its record")
        out = {}
        while self.pos < end:
            k = self.string()
            out[k] = self.string()
        return out

    def rest(self) -> bytes | memoryview:
        return self.take(len(self.data) - self.pos)


class RecordFile:
    """One open flight record (a context manager). See the module's docstring."""

    def __init__(self, path: str | Path):
        self.path = str(path)
        try:
            self._f: IO[bytes] = open_regular(path)
        except InputFileError as e:
            raise RecordError(f"record {self.path}: {e}") from None
        try:
            self._open()
        except BaseException:
            self._f.close()
            raise

    def __enter__(self) -> RecordFile:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._f.close()

    def _error(self, offset: int, message: str) -> RecordError:
        return RecordError(f"record {self.path}: offset {offset}: {message}")

    # -- opening ------------------------------------------------------------------------------------
    def _open(self) -> None:
        self._f.seek(0, 2)
        self.file_bytes = self._f.tell()
        self._f.seek(0)
        magic = self._f.read(len(MAGIC))
        if magic != MAGIC:
            hint = ("it begins like a JSON-lines flight record (v1), which only `lidarpilot replay` reads"
                    if magic[:1] == b"{" else "not a flight record")
            raise self._error(0, f"not an MCAP file (bad magic): {hint}")
        self.profile = ""
        self.library = ""
        self.truncated_at_offset: int | None = None
        self.cut_reason: str | None = None
        self.metadata: list[tuple[str, dict[str, str]]] = []
        self.chunks_read = 0
        self._schemas: dict[int, tuple[str, str]] = {}
        self._channels: dict[int, tuple[str, int, str]] = {}
        try:
            head = self._read_record(len(MAGIC))
        except _Cut as cut:
            raise self._error(cut.offset, f"{cut.reason}: the file is cut short before any message") from None
        if head is None or head[0] != Op.HEADER:
            raise self._error(len(MAGIC), "the first record is not an MCAP Header" if head else
                              "the file ends before its MCAP Header")
        body = _Body(head[1], len(MAGIC), self._error)
        self.profile, self.library = body.string(), body.string()
        self._data_start = len(MAGIC) + 9 + len(head[1])
        self.summary_start = self._read_footer()
        self.complete = self.summary_start is not None
        try:
            header = self._header_from_summary() if self.complete else None
        except _Cut as cut:  # a summary record, or what an index points at, past the end of the file
            raise self._error(cut.offset, f"in the summary: {cut.reason}") from None
        if header is None:
            header = self._scan_for_header()
        if header is None:
            raise self._error(self._data_start, "an MCAP file without a lidarpilot header: not a flight record")
        self.header = header

    def _read_footer(self) -> int | None:
        """summary_start of a complete file (footer and magic at the end), else None."""
        if self.file_bytes < len(MAGIC) * 2 + _FOOTER_BYTES:
            return None
        self._f.seek(self.file_bytes - len(MAGIC) - _FOOTER_BYTES)
        tail = self._f.read(_FOOTER_BYTES + len(MAGIC))
        if tail[-len(MAGIC):] != MAGIC or tail[0] != Op.FOOTER or _U64.unpack(tail[1:9])[0] != 20:
            return None
        summary_start, _offsets_start, crc = struct.unpack("<QQI", tail[9:29])
        footer_at = self.file_bytes - len(MAGIC) - _FOOTER_BYTES
        if summary_start == 0:
            return footer_at  # complete, without a summary
        if not (self._data_start <= summary_start <= footer_at):
            raise self._error(footer_at, f"the footer's summary_start {summary_start} is outside the file")
        if crc:
            self._f.seek(summary_start)
            got = zlib.crc32(self._f.read(footer_at - summary_start + 25))
            if got != crc:
                raise self._error(summary_start, f"summary CRC-32 {got:#010x}, the footer says {crc:#010x}")
        return summary_start

    def _summary_records(self) -> Iterator[tuple[int, int, bytes]]:
        offset = self.summary_start
        end = self.file_bytes - len(MAGIC) - _FOOTER_BYTES
        while offset < end:
            rec = self._read_record(offset)
            if rec is None:
                raise self._error(offset, "a summary record runs past the footer")
            yield offset, rec[0], rec[1]
            offset += 9 + len(rec[1])

    def _header_from_summary(self) -> dict[str, Any] | None:
        for offset, op, data in self._summary_records():
            if op == Op.SCHEMA:
                self._schema(data, offset)
            elif op == Op.CHANNEL:
                self._channel(data, offset)
            elif op == Op.METADATA_INDEX:
                body = _Body(data, offset, self._error)
                at, _length, name = body.u64(), body.u64(), body.string()
                if name == HEADER_NAME:
                    rec = self._read_record(at)
                    if rec is None or rec[0] != Op.METADATA:
                        raise self._error(at, "the metadata index points at no Metadata record")
                    return self._header(rec[1], at)
        return None

    def _scan_for_header(self) -> dict[str, Any] | None:
        offset = self._data_start
        while True:
            try:
                rec = self._read_record(offset, skip_body_of=(Op.CHUNK, Op.MESSAGE, Op.MESSAGE_INDEX))
            except _Cut:
                return None
            if rec is None or rec[0] == Op.DATA_END:
                return None
            op, data, length = rec[0], rec[1], rec[2]
            if op == Op.METADATA:
                body = _Body(data, offset, self._error)
                if body.string() == HEADER_NAME:
                    return self._header(data, offset)
            offset += 9 + length

    def _header(self, data: bytes, offset: int) -> dict[str, Any]:
        body = _Body(data, offset, self._error)
        body.string()
        return _parse_values(body.string_map())

    # -- records ------------------------------------------------------------------------------------
    def _read_record(self, offset: int, skip_body_of: tuple[int, ...] = ()) -> tuple[int, bytes, int] | None:
        """(opcode, body, body length) of the record at `offset`; None exactly at the end of the file;
        _Cut when the file ends inside it. Bodies of the opcodes in skip_body_of are not read (b"")."""
        if offset >= self.file_bytes:
            return None
        self._f.seek(offset)
        head = self._f.read(9)
        if len(head) < 9:
            raise _Cut(offset, f"the file ends inside a record's 9-byte head ({len(head)} bytes there)")
        op, length = _RECORD_HEAD.unpack(head)
        if offset + 9 + length > self.file_bytes:
            raise _Cut(offset, f"a {_op_name(op)} record of {length} bytes, {self.file_bytes - offset - 9} there")
        if op in skip_body_of:
            return op, b"", length
        if length > MAX_RECORD_BYTES:
            raise self._error(offset, f"a {_op_name(op)} record of {length} bytes: longer than MAX_RECORD_BYTES")
        return op, self._f.read(length), length

    def _schema(self, data: bytes | memoryview, offset: int) -> None:
        body = _Body(data, offset, self._error)
        sid, name, encoding = body.u16(), body.string(), body.string()
        self._schemas[sid] = (name, encoding)

    def _channel(self, data: bytes | memoryview, offset: int) -> None:
        body = _Body(data, offset, self._error)
        cid, sid, topic, encoding = body.u16(), body.u16(), body.string(), body.string()
        self._channels[cid] = (topic, sid, encoding)

    def _message(self, data: bytes | memoryview, offset: int, topics: set[str] | None) -> McapMessage | None:
        if len(data) < _MESSAGE_HEAD.size:
            raise self._error(offset, f"a Message record of {len(data)} bytes, shorter than its 22-byte head")
        cid, seq, log_t, pub_t = _MESSAGE_HEAD.unpack_from(data)
        ch = self._channels.get(cid)
        if ch is None:
            raise self._error(offset, f"a message on channel {cid}, which no Channel record defined before it")
        topic, sid, encoding = ch
        if topics is not None and topic not in topics:
            return None
        schema_name = self._schemas.get(sid, ("", ""))[0]
        return McapMessage(topic, schema_name, encoding, log_t, pub_t, seq, bytes(data[_MESSAGE_HEAD.size:]))

    def _chunk_records(self, data: bytes, offset: int) -> memoryview:
        """The records inside a chunk, its size and CRC-32 checked."""
        body = _Body(data, offset, self._error)
        body.u64(), body.u64()
        size, crc, compression = body.u64(), body.u32(), body.string()
        records = body.take(body.u64())
        if compression:
            records = self._decompress(records, compression, size, offset)
        if len(records) != size:
            raise self._error(offset, f"a chunk of {len(records)} bytes that says it holds {size}")
        if crc and zlib.crc32(records) != crc:
            raise _Damaged(offset, f"chunk CRC-32 {zlib.crc32(records):#010x}, the chunk says {crc:#010x}: "
                           "its bytes are damaged")
        return memoryview(records)

    def _decompress(self, data: memoryview, compression: str, size: int, offset: int) -> bytes:
        """A chunk's records, decompressed: zstd (what lidarpilot writes where zstandard is installed) or lz4
        (other writers' default), each through its optional module."""
        try:
            if compression == "zstd":
                import zstandard

                return zstandard.ZstdDecompressor().decompress(bytes(data), max_output_size=size)
            if compression == "lz4":
                import lz4.frame

                return lz4.frame.decompress(bytes(data))
        except ImportError:
            module = "zstandard" if compression == "zstd" else "lz4"
            raise self._error(offset, f"a chunk compressed with {compression}: reading it needs the {module} module "
                              f"(pip install {module})") from None
        except Exception as e:  # zstandard.ZstdError, lz4's RuntimeError: the compressed bytes are damaged
            raise _Damaged(offset, f"a {compression} chunk that does not decompress ({type(e).__name__}: {e}): "
                           "its bytes are damaged") from None
        raise self._error(offset, f"a chunk compressed with {compression!r}, which this reader does not know "
                          "(zstd, lz4 or none)")

    def _chunk(self, view: memoryview, offset: int, topics: set[str] | None) -> Iterator[McapMessage]:
        pos = 0
        while pos < len(view):
            if pos + 9 > len(view):
                raise self._error(offset, f"a record inside the chunk at {pos} is cut short")
            op, length = _RECORD_HEAD.unpack_from(view, pos)
            if pos + 9 + length > len(view):
                raise self._error(offset, f"a record inside the chunk at {pos} runs past the chunk's end")
            rec = view[pos + 9:pos + 9 + length]
            if op == Op.MESSAGE:
                msg = self._message(rec, offset, topics)
                if msg is not None:
                    yield msg
            elif op == Op.SCHEMA:
                self._schema(rec, offset)
            elif op == Op.CHANNEL:
                self._channel(rec, offset)
            pos += 9 + length

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[McapMessage]:
        """Every message in file order (only those on `topics` if given), streaming; a cut file's stop at
        its last complete record (then `truncated_at_offset` / `cut_reason` are set)."""
        wanted = None if topics is None else set(topics)
        self.truncated_at_offset, self.cut_reason = None, None
        self.chunks_read = 0
        self.metadata: list[tuple[str, dict[str, str]]] = []
        """The Metadata records passed so far (name, values as written), the first MAX_METADATA_KEPT."""
        offset = self._data_start
        while True:
            try:
                rec = self._read_record(offset)
            except _Cut as cut:
                self.truncated_at_offset, self.cut_reason = cut.offset, cut.reason
                return
            if rec is None:
                if not self.complete:
                    self.truncated_at_offset, self.cut_reason = offset, (
                        "the file ends after a complete record, with no DataEnd, summary or footer: its writer stopped")
                return
            op, data, length = rec
            if op == Op.DATA_END:
                if not self.complete:
                    self.truncated_at_offset = offset + 9 + length
                    self.cut_reason = ("the file ends inside its summary section, after DataEnd: every message is "
                                       "there, the index is lost")
                return
            if op == 0 and not self.complete:  # zeros where a record should be: an end never written
                self.truncated_at_offset = offset
                self.cut_reason = "zero bytes where a record should begin (the end of the file was never written)"
                return
            if op == Op.CHUNK:
                try:
                    view = self._chunk_records(data, offset)
                except _Damaged as e:
                    if self.complete:
                        raise self._error(e.offset, e.reason) from None
                    # a cut file's damaged chunk: most likely its end, not written whole before a power loss
                    self.truncated_at_offset, self.cut_reason = e.offset, e.reason
                    return
                self.chunks_read += 1
                yield from self._chunk(view, offset, wanted)
            elif op == Op.MESSAGE:
                msg = self._message(data, offset, wanted)
                if msg is not None:
                    yield msg
            elif op == Op.SCHEMA:
                self._schema(data, offset)
            elif op == Op.CHANNEL:
                self._channel(data, offset)
            elif op == Op.METADATA and len(self.metadata) < MAX_METADATA_KEPT:
                body = _Body(data, offset, self._error)
                self.metadata.append((body.string(), body.string_map()))
            elif op in (Op.HEADER, Op.FOOTER):
                raise self._error(offset, f"a {_op_name(op)} record inside the data section")
            offset += 9 + length

    def check(self) -> RecordCheck:
        """Read every message: counts per topic, decisions readable, time span, complete or cut."""
        out = RecordCheck(self.path, self.complete, self.file_bytes, header=self.header)
        counts: Counter[str] = Counter()
        for msg in self.messages():
            counts[msg.topic] += 1
            if out.t_first_ns is None or msg.log_time_ns < out.t_first_ns:
                out.t_first_ns = msg.log_time_ns
            if out.t_last_ns is None or msg.log_time_ns > out.t_last_ns:
                out.t_last_ns = msg.log_time_ns
            if msg.topic == "/policy/decision":
                try:
                    d = msg.json()
                    ok = isinstance(d, dict) and isinstance(d.get("i"), int)
                except (ValueError, RecursionError):  # not JSON, not UTF-8, nested too deep
                    ok = False
                out.decisions += ok
                out.unreadable_decisions += not ok
        out.messages = dict(sorted(counts.items()))
        out.chunks = self.chunks_read
        out.lidar_setups = [_parse_values(values) for name, values in self.metadata if name == "lidar_setup"]
        out.truncated_at_offset, out.cut_reason = self.truncated_at_offset, self.cut_reason
        return out


def _parse_values(values: dict[str, str]) -> dict[str, Any]:
    """Metadata values as we write them (JSON text each); a value that is not JSON stays a string."""
    out: dict[str, Any] = {}
    for k, v in values.items():
        try:
            out[k] = json.loads(v)
        except (ValueError, RecursionError):
            out[k] = v
    return out


_OP_NAMES = {v: k.title().replace("_", "") for k, v in vars(Op).items() if k.isupper()}


def _op_name(op: int) -> str:
    return _OP_NAMES.get(op, f"opcode {op:#04x}")


def open_record(path: str | Path) -> RecordFile:
    """Open a flight record v2 (MCAP with our header); RecordError with "record FILE: offset N: ..." if not."""
    return RecordFile(path)
