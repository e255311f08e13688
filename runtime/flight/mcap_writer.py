"""A small MCAP writer: chunked, indexed, crash-safe, no dependency (the robot's install gains nothing).

MCAP (docs/record.md "The MCAP format" sums up the parts we use): the magic, a Header record, then the data
section, then DataEnd, the summary section and a Footer, the magic again. Every record is an opcode byte,
a uint64 little-endian length and its body.

What this writer puts in the data section, in order:
  Header; each Schema and Channel as it is registered (outside any chunk, so a streaming reader of a cut
  file knows them before any message); Metadata records as added; then Chunks, each followed by its
  MessageIndex records (one per channel in the chunk). A chunk's records are compressed with zstd (MCAP's
  "zstd") when `compression="zstd"` (the `zstandard` module: optional, `ZSTD_AVAILABLE`), else stored as they
  are ("" compression); `default_compression()` picks zstd where the module is installed.
A chunk is written, and the file flushed to the OS, when it holds `chunk_size` bytes or spans
`chunk_interval_s` of log time (after the message that makes it so; or, with auto_chunk=False, when the
caller says: runtime/flight/recorder.py ends chunks between decisions): a killed process loses at most the
chunk being filled, and memory holds one chunk plus one ChunkIndex per chunk written. `finish()` writes the
last chunk, DataEnd (with the data section's CRC-32), the summary (Schemas, Channels, Statistics,
MetadataIndex, ChunkIndex records, each group listed in a SummaryOffset) and the Footer.

Errors: OSError from the file goes to the caller (runtime/flight/recorder.py keeps it).
"""

from __future__ import annotations

import errno
import io
import os
import struct
import zlib
from pathlib import Path
from typing import IO

__all__ = ["McapWriter", "MAGIC", "Op", "COMPRESSIONS", "ZSTD_AVAILABLE", "default_compression"]

try:  # optional: not in the robot's base install (docs/record.md "Size")
    import zstandard as _zstd
except ImportError:  # pragma: no cover - depends on the install
    _zstd = None

ZSTD_AVAILABLE = _zstd is not None
COMPRESSIONS = ("", "zstd")
ZSTD_LEVEL = 1
"""zstd's fastest level: ~2.4x on a record's chunks for ~1.2 ms of CPU per second of A1 data (level 3: the
same ratio at twice the cost; measured on a daemon's record)."""


def default_compression() -> str:
    """'zstd' where the zstandard module is installed, else '' (chunks stored as they are)."""
    return "zstd" if ZSTD_AVAILABLE else ""

MAGIC = b"\x89MCAP0\r\n"


class Op:
    """MCAP record opcodes."""

    HEADER = 0x01
    FOOTER = 0x02
    SCHEMA = 0x03
    CHANNEL = 0x04
    MESSAGE = 0x05
    CHUNK = 0x06
    MESSAGE_INDEX = 0x07
    CHUNK_INDEX = 0x08
    ATTACHMENT = 0x09
    ATTACHMENT_INDEX = 0x0A
    STATISTICS = 0x0B
    METADATA = 0x0C
    METADATA_INDEX = 0x0D
    SUMMARY_OFFSET = 0x0E
    DATA_END = 0x0F


_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")
_RECORD_HEAD = struct.Struct("<BQ")
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, length, channel_id, sequence, log_time, publish_time


def _string(s: str) -> bytes:
    b = s.encode("utf-8")
    return _U32.pack(len(b)) + b


def _string_map(d: dict[str, str]) -> bytes:
    body = b"".join(_string(k) + _string(v) for k, v in d.items())
    return _U32.pack(len(body)) + body


def _record(op: int, body: bytes) -> bytes:
    return _RECORD_HEAD.pack(op, len(body)) + body


class McapWriter:
    """Writes one MCAP file. `path_or_file`: a path (created or truncated) or a binary file object (written
    from its current state on; not closed by finish() unless we opened it)."""

    def __init__(self, path_or_file: str | Path | IO[bytes], profile: str = "lidarpilot",
                 library: str = "lidarpilot", *, chunk_size: int = 1 << 20, chunk_interval_s: float = 1.0,
                 auto_chunk: bool = True, fsync: bool = False, compression: str = ""):
        if compression not in COMPRESSIONS:
            raise ValueError(f"compression must be one of {COMPRESSIONS}, got {compression!r}")
        if compression == "zstd" and not ZSTD_AVAILABLE:
            raise ValueError("compression 'zstd' needs the zstandard module (pip install zstandard)")
        self.compression = compression
        self._compressor = _zstd.ZstdCompressor(level=ZSTD_LEVEL) if compression == "zstd" else None
        if isinstance(path_or_file, (str, Path)):
            self._f: IO[bytes] = open(path_or_file, "wb")  # noqa: SIM115 - closed in finish()/close()
            self._own = True
        else:
            self._f, self._own = path_or_file, False
        self.chunk_size = int(chunk_size)
        self.chunk_interval_ns = int(chunk_interval_s * 1e9)
        self.auto_chunk = auto_chunk
        """False: the caller writes chunks (when `chunk_due`), so that a chunk ends where it wants (a decision's
        messages all in one chunk)."""
        self.fsync = fsync
        """True: each flush also asks the OS to put the file on the disk (fsync), so a power loss loses no
        more than a crash of the process; a file that cannot be synced (a pipe, a device) is only flushed."""
        self.bytes_written = 0
        self.chunks_written = 0
        self.finished = False
        self._crc = 0  # the data section's CRC-32, as written
        self._schemas: list[bytes] = []
        self._channels: list[bytes] = []
        self._channel_ids: set[int] = set()
        self._metadata_index: list[bytes] = []
        self._chunk_index: list[bytes] = []
        self._counts: dict[int, int] = {}
        self._t_first: int | None = None
        self._t_last = 0
        self._new_chunk()
        self._write(MAGIC + _record(Op.HEADER, _string(profile) + _string(library)))
        self.flush()

    # -- the data section ---------------------------------------------------------------------------
    def _write(self, data: bytes) -> None:
        self._f.write(data)
        self._crc = zlib.crc32(data, self._crc)
        self.bytes_written += len(data)

    def flush(self) -> None:
        """Hand what was written to the OS (not the open chunk: that is written when full); with `fsync`,
        wait until the OS has it on the disk."""
        self._f.flush()
        if self.fsync:
            try:
                os.fsync(self._f.fileno())
            except OSError as e:
                if e.errno not in (errno.EINVAL, errno.ENOTSUP, errno.EROFS):
                    raise
                self.fsync = False  # this kind of file cannot be synced: flushing is all there is
            except (AttributeError, io.UnsupportedOperation):  # a file object without a descriptor
                self.fsync = False

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema_id = len(self._schemas) + 1
        rec = _record(Op.SCHEMA, _U16.pack(schema_id) + _string(name) + _string(encoding) + _U32.pack(len(data)) + data)
        self._schemas.append(rec)
        self._write(rec)
        return schema_id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: dict[str, str] | None = None) -> int:
        channel_id = len(self._channels)
        rec = _record(Op.CHANNEL, _U16.pack(channel_id) + _U16.pack(schema_id) + _string(topic)
                      + _string(message_encoding) + _string_map(metadata or {}))
        self._channels.append(rec)
        self._channel_ids.add(channel_id)
        self._write(rec)
        return channel_id

    def add_metadata(self, name: str, metadata: dict[str, str]) -> None:
        """A Metadata record, written (and flushed) at once, outside chunks."""
        offset = self.bytes_written
        rec = _record(Op.METADATA, _string(name) + _string_map(metadata))
        self._write(rec)
        self._metadata_index.append(_record(Op.METADATA_INDEX, _U64.pack(offset) + _U64.pack(len(rec)) + _string(name)))
        self.flush()

    def _new_chunk(self) -> None:
        self._chunk: list[bytes] = []
        self._chunk_len = 0
        self._chunk_crc = 0
        self._chunk_start: int | None = None
        self._chunk_end = 0
        self._chunk_msgs: dict[int, list[tuple[int, int]]] = {}

    def add_message(self, channel_id: int, log_time_ns: int, publish_time_ns: int, data: bytes,
                    sequence: int | None = None) -> None:
        """Buffer one message into the open chunk (written when full). `sequence` defaults to the channel's
        message count."""
        if channel_id not in self._channel_ids:
            raise ValueError(f"channel {channel_id} was not registered")
        n = self._counts.get(channel_id, 0)
        rec = _MESSAGE_HEAD.pack(Op.MESSAGE, 22 + len(data), channel_id, n if sequence is None else sequence,
                                 log_time_ns, publish_time_ns) + data
        self._counts[channel_id] = n + 1
        self._chunk_msgs.setdefault(channel_id, []).append((log_time_ns, self._chunk_len))
        self._chunk.append(rec)
        self._chunk_len += len(rec)
        self._chunk_crc = zlib.crc32(rec, self._chunk_crc)
        if self._chunk_start is None:
            self._chunk_start = self._chunk_end = log_time_ns
        self._chunk_start = min(self._chunk_start, log_time_ns)
        self._chunk_end = max(self._chunk_end, log_time_ns)
        if self._t_first is None or log_time_ns < self._t_first:
            self._t_first = log_time_ns
        self._t_last = max(self._t_last, log_time_ns)
        if self.auto_chunk and self.chunk_due:
            self.write_chunk()

    @property
    def chunk_due(self) -> bool:
        """The open chunk holds `chunk_size` bytes or spans `chunk_interval_s`."""
        return bool(self._chunk) and (self._chunk_len >= self.chunk_size
                                      or self._chunk_end - self._chunk_start >= self.chunk_interval_ns)

    def write_chunk(self) -> None:
        """Write the open chunk (if it holds any message) and its MessageIndex records, then flush."""
        if not self._chunk:
            return
        records = b"".join(self._chunk)
        size = len(records)
        if self._compressor is not None:
            records = self._compressor.compress(records)
        chunk_offset = self.bytes_written
        body = (_U64.pack(self._chunk_start) + _U64.pack(self._chunk_end) + _U64.pack(size)
                + _U32.pack(self._chunk_crc) + _string(self.compression) + _U64.pack(len(records)))
        head = _RECORD_HEAD.pack(Op.CHUNK, len(body) + len(records))
        index_offsets: list[tuple[int, int]] = []
        index_start = chunk_offset + len(head) + len(body) + len(records)
        indexes = []
        pos = index_start
        for cid in sorted(self._chunk_msgs):
            entries = self._chunk_msgs[cid]
            rec = _record(Op.MESSAGE_INDEX, _U16.pack(cid) + _U32.pack(16 * len(entries))
                          + b"".join(_U64.pack(t) + _U64.pack(o) for t, o in entries))
            index_offsets.append((cid, pos))
            indexes.append(rec)
            pos += len(rec)
        index_bytes = b"".join(indexes)
        self._write(head + body)
        self._write(records)
        self._write(index_bytes)
        offsets_map = b"".join(_U16.pack(c) + _U64.pack(o) for c, o in index_offsets)
        self._chunk_index.append(_record(Op.CHUNK_INDEX, _U64.pack(self._chunk_start) + _U64.pack(self._chunk_end)
                                         + _U64.pack(chunk_offset) + _U64.pack(len(head) + len(body) + len(records))
                                         + _U32.pack(len(offsets_map)) + offsets_map + _U64.pack(len(index_bytes))
                                         + _string(self.compression) + _U64.pack(len(records)) + _U64.pack(size)))
        self.chunks_written += 1
        self._new_chunk()
        self.flush()

    @property
    def buffered_messages(self) -> int:
        """Messages in the open chunk (not in the file yet)."""
        return len(self._chunk)

    # -- the end ------------------------------------------------------------------------------------
    def finish(self) -> None:
        """Write the last chunk, DataEnd, the summary and the footer; close the file if we opened it."""
        if self.finished:
            return
        self.write_chunk()
        self._write(_record(Op.DATA_END, _U32.pack(self._crc)))
        summary_start = self.bytes_written
        counts = b"".join(_U16.pack(c) + _U64.pack(n) for c, n in sorted(self._counts.items()))
        stats = _record(Op.STATISTICS, _U64.pack(sum(self._counts.values())) + _U16.pack(len(self._schemas))
                        + _U32.pack(len(self._channels)) + _U32.pack(0) + _U32.pack(len(self._metadata_index))
                        + _U32.pack(self.chunks_written) + _U64.pack(self._t_first or 0) + _U64.pack(self._t_last)
                        + _U32.pack(len(counts)) + counts)
        groups = [(Op.SCHEMA, self._schemas), (Op.CHANNEL, self._channels), (Op.STATISTICS, [stats]),
                  (Op.METADATA_INDEX, self._metadata_index), (Op.CHUNK_INDEX, self._chunk_index)]
        summary = bytearray()
        offsets = bytearray()
        for op, recs in groups:
            if not recs:
                continue
            start = summary_start + len(summary)
            data = b"".join(recs)
            summary += data
            offsets += _record(Op.SUMMARY_OFFSET, bytes([op]) + _U64.pack(start) + _U64.pack(len(data)))
        summary_offset_start = summary_start + len(summary)
        tail = bytes(summary) + bytes(offsets)
        footer_head = _RECORD_HEAD.pack(Op.FOOTER, 20) + _U64.pack(summary_start) + _U64.pack(summary_offset_start)
        crc = zlib.crc32(tail + footer_head)
        self._f.write(tail + footer_head + _U32.pack(crc) + MAGIC)
        self.bytes_written += len(tail) + len(footer_head) + 4 + len(MAGIC)
        self.finished = True
        self.flush()
        if self._own:
            self._f.close()

    def close(self) -> None:
        """Close the file without finishing it (after a write error): what was written stays readable."""
        self.finished = True
        if self._own:
            self._f.close()
