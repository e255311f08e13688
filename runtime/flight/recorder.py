"""`McapRecorder`: the flight record v2, a telemetry Sink (runtime/telemetry.py) writing MCAP (docs/record.md).

Opened with the daemon's header, it writes our header as the MCAP Metadata record "lidarpilot" (every value
JSON text: format "lidarpilot-flight-record", version 2, created_unix_s, lidarpilot_version, model, contract,
config), registers the channels of runtime/flight/channels.py, and then turns each decision into its six
messages and each event into a /events message. A lidar identified adds a "lidar_setup" Metadata record and
an /events message.

The caller's thread only encodes a decision's messages and queues them; the recorder's own thread writes
them into chunks of about one second of whole decisions (runtime/flight/mcap_writer.py), each handed to the
OS and synced to the disk (fsync, in that thread) when written, and also writes the open chunk when nothing
came for a second: a killed daemon, or a robot whose power is cut, loses at most the last second and the
queue, and `lidarpilot record check` reads the rest.

Failure semantics are FlightRecorder's (runtime/record.py): a write that fails (disk full, file size limit,
any OSError) never raises into the control loop; the file is closed with what was written so far, `error`
says what happened and later decisions count as dropped. `decisions_written` counts the decisions whose
messages are in the file (a decision in the chunk being filled is not, until the chunk is written).

`open_record(path, header)` is the daemon's factory: McapRecorder, or the JSON-lines FlightRecorder (v1)
for a path ending in ".jsonl".
"""

from __future__ import annotations

import json
import queue
import threading
import time
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import Any

from runtime.contract import PolicyContract
from runtime.flight.channels import (
    CHANNELS,
    MESSAGE_ENCODING,
    SCHEMA_ENCODING,
    T_DECISION,
    encode_event,
    encode_frame,
    encode_lidar_setup,
    log_time_ns,
)
from runtime.flight.mcap_writer import McapWriter, default_compression
from runtime.record import FORMAT, FlightRecorder
from runtime.telemetry import Event, unix_offset_s

__all__ = ["McapRecorder", "open_record", "RECORD_VERSION", "lidarpilot_version"]

RECORD_VERSION = 2
MIN_IDLE_S = 0.1
"""The writer thread waits at least this long for a message before it writes the open chunk (a chunk
interval of 0, a chunk per decision, must not make it spin)."""
PROFILE = "lidarpilot"


def lidarpilot_version() -> str:
    try:
        return importlib_metadata.version("lidarpilot")
    except importlib_metadata.PackageNotFoundError:
        return "unknown"


def _os_error_text(what: str, e: OSError) -> str:
    return f"{what} not written: {e.strerror or e}" + (f" (errno {e.errno})" if e.errno else "")


class McapRecorder:
    """The MCAP flight record (see the module's docstring). Every Sink method returns at once and never raises:
    the caller's thread only encodes (~0.4 ms a decision) and queues; the file is written by the recorder's
    own thread ("flight-record"), so a disk that stalls never stalls the decision. A queue that is full (the
    disk has not taken `queue_bytes` of messages, ~50 s of A1 decisions) drops the decision (counted in
    `decisions_dropped`, `queue_dropped`) rather than wait. The bound is in bytes, not items, so that a burst
    (a simulation faster than real time, a test) that only starves the writer thread of the CPU for a while
    is kept whole."""

    QUEUE_BYTES = 16 << 20
    """Encoded messages waiting for the writer thread at most, by default (~400 A1 decisions of ~39 kB)."""
    CLOSE_TIMEOUT_S = 10.0
    """close() waits this long for the writer thread to finish the file."""

    def __init__(self, path: str | Path, header: dict[str, Any], *, chunk_interval_s: float = 1.0,
                 chunk_size: int = 1 << 20, queue_bytes: int = QUEUE_BYTES, compression: str | None = None):
        self.path = str(path)
        self.queue_bytes = int(queue_bytes)
        self._queued_bytes = 0
        self.error: str | None = None
        self.decisions = 0
        """Decisions handed to the recorder (written, waiting or dropped)."""
        self.decisions_written = 0
        """Decisions whose messages are in the file (in a chunk written to it)."""
        self.events = 0
        self.queue_dropped = 0
        """Decisions and events dropped because the writer thread was behind (a stalled disk)."""
        self.chunk_interval_s = chunk_interval_s
        self.compression = default_compression() if compression is None else compression
        """The chunks' compression: 'zstd' where the zstandard module is installed (None asks for that), or ''."""
        self._bytes = 0
        self._chunks = 0
        self._decisions_added = 0
        self._last_t_s: float | None = None
        self._count_lock = threading.Lock()  # decisions/events are counted from any thread (the log handler's)
        self._q: queue.SimpleQueue = queue.SimpleQueue()  # bounded by _put, in bytes
        self._offset_s = unix_offset_s()
        self._topic_ids: dict[str, int] = {}
        self._w: McapWriter | None = None
        self._closed = False
        self._thread: threading.Thread | None = None
        version = lidarpilot_version()
        head = {"format": FORMAT, "version": RECORD_VERSION, "created_unix_s": time.time(),
                "lidarpilot_version": version, **header}
        try:
            self._contract = PolicyContract.from_metadata(header["contract"])
        except (KeyError, ValueError) as e:  # the daemon's header always has one: a caller's mistake
            self.error = f"header not written: no readable contract in it ({type(e).__name__}: {e})"
            return
        try:
            self._w = McapWriter(self.path, profile=PROFILE, library=f"lidarpilot {version}",
                                 chunk_size=chunk_size, chunk_interval_s=chunk_interval_s, auto_chunk=False,
                                 fsync=True, compression=self.compression)
            schema_ids: dict[str, int] = {}
            for ch in CHANNELS:
                if ch.schema_name not in schema_ids:
                    schema_ids[ch.schema_name] = self._w.register_schema(
                        ch.schema_name, SCHEMA_ENCODING, json.dumps(ch.schema, separators=(",", ":")).encode())
                self._topic_ids[ch.topic] = self._w.register_channel(ch.topic, MESSAGE_ENCODING,
                                                                     schema_ids[ch.schema_name])
            self._w.add_metadata("lidarpilot", {k: json.dumps(v, sort_keys=True, default=str)
                                                for k, v in head.items()})
            self._bytes = self._w.bytes_written
        except OSError as e:
            self._failed("header", e)
            return
        self._thread = threading.Thread(target=self._run, name="flight-record", daemon=True)
        self._thread.start()

    @property
    def failed(self) -> bool:
        return self.error is not None

    @property
    def decisions_dropped(self) -> int:
        """Decisions not in the file: after a failure, dropped from a full queue, or lost with a failed chunk."""
        return self.decisions - self.decisions_written

    def stats(self) -> dict[str, Any]:
        """For the daemon's report: FlightRecorder's keys plus format, compression, events, bytes, chunks,
        queue_dropped."""
        return {"path": self.path, "format": "mcap", "compression": self.compression or "none",
                "decisions_written": self.decisions_written,
                "decisions_dropped": self.decisions_dropped, "events": self.events, "bytes": self._bytes,
                "chunks": self._chunks, "queue_dropped": self.queue_dropped, "error": self.error}

    # -- the writer thread ------------------------------------------------------------------------------
    def _failed(self, what: str, e: OSError) -> None:
        """Close the file after a write error, without raising; keep the first error."""
        if self.error is None:
            self.error = _os_error_text(what, e)
        w, self._w = self._w, None
        if w is not None:
            self._bytes, self._chunks = w.bytes_written, w.chunks_written
            try:
                w.close()
            except OSError:
                return  # the descriptor is closed all the same

    def _write_chunk(self) -> None:
        w = self._w
        w.write_chunk()
        self.decisions_written = self._decisions_added
        self._bytes, self._chunks = w.bytes_written, w.chunks_written

    def _run(self) -> None:
        """Take queued items until the end (None): messages into chunks, a chunk out when due - or when
        nothing came for chunk_interval_s (the daemon waiting for its lidar: what it has is written)."""
        while True:
            try:
                item = self._q.get(timeout=max(self.chunk_interval_s, MIN_IDLE_S))
            except queue.Empty:
                if self._w is not None and self._w.buffered_messages:
                    self._guarded(self._write_chunk, "a chunk")
                continue
            if item is None:
                self._guarded(self._finish, "the record's end")
                return
            with self._count_lock:
                self._queued_bytes -= item[3]
            if self._w is not None:
                self._guarded(self._take, item[0], item)

    def _guarded(self, fn, what: str, *args: Any) -> None:
        try:
            fn(*args)
        except OSError as e:
            self._failed(what, e)
        except Exception as e:  # never expected; the record stops, the daemon goes on
            self._failed(what, OSError(f"{type(e).__name__}: {e}"))

    def _take(self, item: tuple) -> None:
        kind, payload, t_ns, _size = item
        w = self._w
        if kind == "metadata":
            w.add_metadata(*payload)
            return
        for topic, data in payload:
            w.add_message(self._topic_ids[topic], t_ns, t_ns, data)
            if topic == T_DECISION:
                self._decisions_added += 1
        if w.chunk_due:  # after a whole decision or event: a chunk holds whole decisions
            self._write_chunk()
        else:
            self._bytes = w.bytes_written

    def _finish(self) -> None:
        w = self._w
        if w is None:
            return
        w.finish()
        self.decisions_written = self._decisions_added
        self._bytes, self._chunks = w.bytes_written, w.chunks_written
        self._w = None

    def _put(self, kind: str, payload: Any, t_ns: int, size: int) -> None:
        with self._count_lock:
            if self._queued_bytes + size > self.queue_bytes:
                self.queue_dropped += 1
                return
            self._queued_bytes += size
        self._q.put((kind, payload, t_ns, size))

    # -- the Sink interface ---------------------------------------------------------------------------
    def open(self, header: dict[str, Any]) -> None:
        """Opened in __init__ (the header is its first metadata record)."""

    def lidar_setup(self, setup: dict[str, Any]) -> None:
        if self._w is None or self._closed:
            return
        try:
            meta = encode_lidar_setup(setup)
        except Exception as e:
            self._give_up(f"lidar setup not encoded: {type(e).__name__}: {e}")
            return
        self._put("metadata", ("lidar_setup", meta), 0, sum(len(k) + len(v) for k, v in meta.items()))
        text = ", ".join(f"{k} {setup[k]}" for k in ("model", "mode", "sample_rate_hz", "baudrate") if k in setup)
        # at the time of the last decision or event: the daemon's clock (which may not be time.monotonic())
        t_s = time.monotonic() if self._last_t_s is None else self._last_t_s
        self.event(Event(t_s, "lidar_setup", "info", "lidar", f"lidar identified: {text}"))

    def decision(self, frame: Any) -> None:
        with self._count_lock:
            self.decisions += 1
        self._last_t_s = frame.t_s
        if self._w is None or self._closed:
            return
        try:
            messages = encode_frame(frame, self._contract, self._offset_s)
        except Exception as e:  # a frame we cannot encode: the record ends here, whole; never raise into the loop
            self._give_up(f"decision {frame.i} not encoded: {type(e).__name__}: {e}")
            return
        self._put("decision", messages, log_time_ns(frame.t_s, self._offset_s), sum(len(d) for _, d in messages))

    def event(self, event: Event) -> None:
        with self._count_lock:
            self.events += 1
        self._last_t_s = event.t_s
        if self._w is None or self._closed:
            return
        try:
            message = encode_event(event, self._offset_s)
        except Exception as e:
            self._give_up(f"event {event.kind!r} not encoded: {type(e).__name__}: {e}")
            return
        self._put("event", [message], log_time_ns(event.t_s, self._offset_s), len(message[1]))

    def _give_up(self, error: str) -> None:
        """Stop recording: what is queued is written and the file finished (a complete record up to here)."""
        if self.error is None:
            self.error = error
        self._end()

    def _end(self) -> None:
        if not self._closed:
            self._closed = True
            self._q.put(None)

    def close(self) -> None:
        """Write what is queued, the last chunk, the summary and the footer, and close (never raises; waits
        CLOSE_TIMEOUT_S at most for a stalled disk)."""
        self._end()
        t = self._thread
        if t is None:
            return
        t.join(self.CLOSE_TIMEOUT_S)
        if t.is_alive() and self.error is None:
            self.error = f"the record's end not written: the disk took no write for {self.CLOSE_TIMEOUT_S:g} s"


def open_record(path: str | Path, header: dict[str, Any]) -> McapRecorder | FlightRecorder:
    """The daemon's flight record for `--record PATH`: JSON lines (v1) for a .jsonl path, MCAP (v2) otherwise."""
    if str(path).lower().endswith(".jsonl"):
        return FlightRecorder(path, header)
    return McapRecorder(path, header)
