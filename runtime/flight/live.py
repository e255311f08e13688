"""The live view: the Foxglove WebSocket protocol v1 (subprotocol `foxglove.websocket.v1`) served from one thread.

`LiveServer` is a runtime.telemetry Sink. The control loop's `decision()` only checks the rate and, when some
client is subscribed, appends the frame's reference to a short queue; the server thread, which looks at that
queue every POLL_S while a client is subscribed, encodes the frame into its channels' messages (JSON) and
queues them to each subscribed client. What the loop pays: a clock read, a few comparisons and a deque append
(`lidarpilot bench live` measures it beside waking the server thread for each frame and beside encoding in the
loop, and the daemon's p99 with a client reading).

Bounds: at most `rate_hz` messages per channel per second (the frames beyond it are not even queued: counted
in `frames_rate_limited`); at most MAX_CLIENTS clients; each client a send queue of at most `max_queue_bytes`:
a client that does not read is dropped when its queue is full (logged, counted in `clients_dropped`), never
waited for. A handshake not complete in HANDSHAKE_TIMEOUT_S is dropped too.

Protocol (docs/live.md): on connect `serverInfo`, then one `advertise` of every channel (encoding "json",
schemaEncoding "jsonschema", schema = the JSON Schema as text); the client's `subscribe`/`unsubscribe` (ids
its own); then binary Message Data frames: opcode 0x01, subscription id u32 LE, timestamp u64 LE (Unix ns),
the JSON payload. A channel can be latched: its last message goes to each new subscriber at once (the
simulator's scene). Bound to 127.0.0.1 unless a host is given; another address is logged as a warning.
"""

from __future__ import annotations

import collections
import contextlib
import errno
import ipaddress
import json
import logging
import selectors
import socket
import struct
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from typing import Any

from runtime.flight import websocket as ws
from runtime.flight.channels import CHANNELS, Channel, encode_event, encode_frame, log_time_ns
from runtime.telemetry import DecisionFrame, Event, unix_offset_s

__all__ = ["LiveServer", "LiveServerError", "daemon_live_server", "parse_address", "SUBPROTOCOL", "DEFAULT_HOST",
           "DEFAULT_RATE_HZ", "MAX_CLIENTS"]

log = logging.getLogger("lidarpilot.live")

SUBPROTOCOL = "foxglove.websocket.v1"
DEFAULT_HOST = "127.0.0.1"
DEFAULT_RATE_HZ = 10.0
MAX_CLIENTS = 8
"""More connections than this are answered 503 and closed."""
HANDSHAKE_TIMEOUT_S = 5.0
MAX_QUEUE_BYTES = 4 << 20
"""A client's send queue (its unsent messages): ~40 s of every channel at 10 Hz. Full: the client is dropped."""
PENDING_FRAMES = 16
"""Frames handed over by the loop and not yet encoded by the server thread; older ones give way (counted)."""
PENDING_EVENTS = 256
"""Events waiting for their channel's rate; past this the oldest is dropped (counted)."""
POLL_S = 0.02
"""While a client is subscribed the server thread looks for handed-over frames this often, instead of being
woken by each: a wake-up makes it take the GIL and encode at once, while the thread that handed the frame over
waits for the GIL to come back (`lidarpilot bench live` measures both: benchmarks/results/2026-12-17-live.txt).
The view is at most this much later; 0: woken by each frame."""
_FRAME_KEY = "\0frame"
"""The rate gate's key for decision frames (all their channels go together)."""


class LiveServerError(RuntimeError):
    """The live view cannot listen where asked (the message is one line: address and reason)."""


def parse_address(text: str, *, what: str = "live") -> tuple[str, int]:
    """'[HOST:]PORT' -> (host, port); HOST defaults to 127.0.0.1, an IPv6 address goes in brackets ('[::1]:8765').
    PORT 0 picks a free port (tests). ValueError with one line naming `what`."""
    text = str(text).strip()
    host, sep, port_text = text.rpartition(":")
    if not sep:
        host = DEFAULT_HOST
    elif host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    elif ":" in host:
        raise ValueError(f"{what} {text!r}: an IPv6 host goes in brackets, e.g. [::1]:8765")
    if not host:
        raise ValueError(f"{what} {text!r}: empty host before ':' (expected [HOST:]PORT)")
    if not port_text.isdigit() or not 0 <= int(port_text) <= 65535:
        raise ValueError(f"{what} {text!r}: expected [HOST:]PORT with PORT 0-65535")
    return host, int(port_text)


class _RateGate:
    """At most rate_hz passes per key per second: a key passes when at least 1/rate_hz has gone since its last
    pass (so any window of 1 s holds at most ceil(rate_hz) passes of one key)."""

    def __init__(self, rate_hz: float, clock: Callable[[], float]):
        self.period_s = 1.0 / rate_hz
        self._clock = clock
        self._last: dict[str, float] = {}

    def allow(self, key: str, now: float | None = None) -> bool:
        now = self._clock() if now is None else now
        last = self._last.get(key)
        if last is not None and now - last < self.period_s - 1e-9:
            return False
        self._last[key] = now
        return True

    def wait_s(self, key: str) -> float:
        """How long until `key` passes again (0: now)."""
        last = self._last.get(key)
        return 0.0 if last is None else max(0.0, last + self.period_s - self._clock())


class _Client:
    __slots__ = ("sock", "peer", "open", "closing", "head", "reader", "out", "out_bytes", "offset", "subs",
                 "by_channel", "t_connect", "writing")

    def __init__(self, sock: socket.socket, peer: str, t: float):
        self.sock, self.peer, self.t_connect = sock, peer, t
        self.open = False
        self.closing = False
        self.head = bytearray()
        self.reader = ws.FrameReader()
        self.out: collections.deque[bytes] = collections.deque()
        self.out_bytes = 0
        self.offset = 0
        self.subs: dict[int, int] = {}
        """subscription id -> channel id"""
        self.by_channel: dict[int, int] = {}
        """channel id -> subscription id (one subscription per channel)"""
        self.writing = False


class LiveServer:
    """A Foxglove WebSocket server of `channels` (see the module's docstring); a runtime.telemetry Sink.

    channels: runtime.flight.channels.Channel-likes (topic, schema_name, schema as a dict); latched: the topics
    whose last message each new subscriber gets at once. encode_frame: (DecisionFrame, unix_offset_s) ->
    [(topic, JSON bytes)] (runtime/flight/channels.py), run on the server thread (or in the loop with
    encode_in_loop=True: the benchmark's comparison). encode_event: (Event, unix_offset_s) -> (topic, bytes).
    poll_s: see POLL_S.
    clock: monotonic seconds, for the rate (tests pass a fake one). `start()` binds and starts the thread
    (LiveServerError when it cannot listen); the Sink methods never raise."""

    def __init__(self, channels: Sequence[Channel], *, host: str = DEFAULT_HOST, port: int = 8765,
                 rate_hz: float = DEFAULT_RATE_HZ,
                 latched: Iterable[str] = (),
                 encode_frame: Callable[[DecisionFrame, float], Iterable[tuple[str, bytes]]] | None = None,
                 encode_event: Callable[[Event, float], tuple[str, bytes]] | None = None,
                 name: str = "lidarpilot", clock: Callable[[], float] = time.monotonic,
                 max_queue_bytes: int = MAX_QUEUE_BYTES, max_clients: int = MAX_CLIENTS,
                 encode_in_loop: bool = False, poll_s: float = POLL_S, socket_sndbuf: int | None = None,
                 handshake_timeout_s: float = HANDSHAKE_TIMEOUT_S):
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz!r}")
        self.channels = list(channels)
        self._ids = {c.topic: i + 1 for i, c in enumerate(self.channels)}
        if len(self._ids) != len(self.channels):
            raise ValueError("two channels with one topic")
        self._latched_ids = {self._ids[t] for t in latched}
        self.host, self.port, self.rate_hz, self.name = host, int(port), float(rate_hz), name
        self.path = f"ws://{host}:{port}"
        self.error: str | None = None
        self._encode_frame, self._encode_event = encode_frame, encode_event
        self._clock = clock
        self._gate = _RateGate(self.rate_hz, clock)
        self.max_queue_bytes, self.max_clients = int(max_queue_bytes), int(max_clients)
        self.encode_in_loop = encode_in_loop
        self.poll_s = float(poll_s)
        self.handshake_timeout_s = float(handshake_timeout_s)
        self._sndbuf = socket_sndbuf
        self._pending: collections.deque = collections.deque(maxlen=PENDING_FRAMES)
        self._events: collections.deque = collections.deque(maxlen=PENDING_EVENTS)
        self._latched: dict[int, tuple[bytes, int]] = {}
        self._clients: list[_Client] = []
        self._subscribed: set[int] = set()
        """Channel ids some client is subscribed to (read by the loop without a lock: a set swapped whole)."""
        self._unix_offset_s = unix_offset_s()
        self._listen: socket.socket | None = None
        self._wake_r: socket.socket | None = None
        self._wake_w: socket.socket | None = None
        self._sel: selectors.BaseSelector | None = None
        self._thread: threading.Thread | None = None
        self._stopping = False
        self._metadata: dict[str, str] = {}
        self.counts: collections.Counter[str] = collections.Counter()

    # -- start / stop ------------------------------------------------------------------------------
    def start(self) -> LiveServer:
        """Listen and start the server thread. LiveServerError (one line) when the address cannot be used."""
        where = f"{self.host}:{self.port}"
        try:
            infos = socket.getaddrinfo(self.host, self.port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
        except socket.gaierror as e:
            raise LiveServerError(f"live {where}: unknown host {self.host!r} ({e.strerror})") from None
        family, kind, proto, _, addr = infos[0]
        sock = socket.socket(family, kind, proto)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # a restart within TIME_WAIT binds again
            sock.bind(addr)
            sock.listen(self.max_clients)
            sock.setblocking(False)
        except OSError as e:
            sock.close()
            why = {errno.EADDRINUSE: "the port is already in use (another lidarpilot run --live, or another "
                                     "server: pick another port)",
                   errno.EACCES: "permission denied (a port below 1024 needs privileges)",
                   errno.EADDRNOTAVAIL: "not an address of this machine"}.get(e.errno, e.strerror or str(e))
            raise LiveServerError(f"live {where}: cannot listen: {why}") from None
        self._listen = sock
        self.host, self.port = addr[0], sock.getsockname()[1]
        self.path = f"ws://{self._url_host()}:{self.port}"
        with contextlib.suppress(ValueError):
            if not ipaddress.ip_address(self.host).is_loopback:
                log.warning("live view listening on %s:%d: reachable from the network, not only this machine",
                            self.host, self.port)
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._sel = selectors.DefaultSelector()
        self._sel.register(sock, selectors.EVENT_READ, None)
        self._sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        self._thread = threading.Thread(target=self._serve, name="live-view", daemon=True)
        self._thread.start()
        log.info("live view on %s (Foxglove WebSocket, %g Hz per channel)", self.path, self.rate_hz)
        return self

    def _url_host(self) -> str:
        return f"[{self.host}]" if ":" in self.host else self.host

    @property
    def subscribed(self) -> frozenset[int]:
        """The channel ids some client is subscribed to now."""
        return frozenset(self._subscribed)

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def close(self) -> None:
        """Stop the thread (each client gets a close frame, best effort) and release the port; never raises."""
        self._stopping = True
        self._wake()
        th = self._thread
        if th is not None and th is not threading.current_thread():
            th.join(2.0)
        for s in (self._wake_r, self._wake_w, self._listen):
            if s is not None:
                with contextlib.suppress(OSError):
                    s.close()

    # -- the Sink side (any thread; returns at once, never raises) ---------------------------------
    def open(self, header: dict[str, Any]) -> None:
        try:
            self._unix_offset_s = unix_offset_s()
            model = header.get("model") or {}
            self._metadata = {k: str(v) for k, v in (("model", model.get("path") or model.get("name")),
                                                    ("version", header.get("version"))) if v}
        except Exception as e:  # a header of another shape: the metadata is only informative
            self.counts["header_unreadable"] += 1
            log.debug("live view: header not read: %s", e)

    def lidar_setup(self, setup: dict[str, Any]) -> None:
        pass

    def decision(self, frame: DecisionFrame) -> None:
        try:
            self.counts["frames_offered"] += 1
            if not self._subscribed:
                return
            if not self._gate.allow(_FRAME_KEY):
                self.counts["frames_rate_limited"] += 1
                return
            if len(self._pending) == self._pending.maxlen:
                self.counts["frames_overtaken"] += 1
            if self.encode_in_loop:
                self._pending.append(("encoded", self._encoded(frame), self._ns(frame.t_s)))
            else:
                self._pending.append(("frame", frame, self._ns(frame.t_s)))
            if not self.poll_s:
                self._wake()
        except Exception as e:  # never into the loop; the view goes on with the next frame
            self._count_error("decision_errors", e)

    def event(self, event: Event) -> None:
        try:
            if self._encode_event is None or not self._subscribed:
                return
            if len(self._events) == self._events.maxlen:
                self.counts["events_dropped"] += 1
            self._events.append(event)
            if not self.poll_s:
                self._wake()
        except Exception as e:
            self._count_error("event_errors", e)

    def publish(self, topic: str, payload: bytes | Callable[[], bytes], t_s: float | None = None) -> bool:
        """Send one message on `topic` (any thread), within its rate; `payload` may be a function, called only
        when the message goes out. A latched channel keeps it for later subscribers. True if it went out."""
        cid = self._ids.get(topic)
        if cid is None:
            raise KeyError(f"live view: no channel {topic!r}")
        latched = cid in self._latched_ids
        if not (latched or cid in self._subscribed) or not self._gate.allow(topic):
            return False
        data = payload() if callable(payload) else payload
        self._pending.append(("message", (topic, data), self._ns(self._clock() if t_s is None else t_s)))
        if not self.poll_s:
            self._wake()
        return True

    def stats(self) -> dict[str, Any]:
        c = self.counts
        return {"address": self.path, "rate_hz": self.rate_hz, "clients": len(self._clients),
                "subscriptions": sum(len(cl.by_channel) for cl in list(self._clients)),
                "clients_total": c["clients_total"], "clients_dropped": c["clients_dropped"],
                "clients_refused": c["clients_refused"], "frames_offered": c["frames_offered"],
                "frames_rate_limited": c["frames_rate_limited"], "frames_overtaken": c["frames_overtaken"],
                "frames_sent": c["frames_sent"], "messages_sent": c["messages_sent"], "bytes_sent": c["bytes_sent"],
                "events_sent": c["events_sent"], "events_dropped": c["events_dropped"],
                "encode_errors": c["encode_errors"], "decision_errors": c["decision_errors"],
                "event_errors": c["event_errors"]}

    def _count_error(self, kind: str, e: Exception) -> None:
        """A frame or event that could not be handled: counted, the first of each kind logged; the view goes on."""
        self.counts[kind] += 1
        if self.counts[kind] == 1:
            log.error("live view: %s: %s: %s (counted in the report from now on)", kind.replace("_", " "),
                      type(e).__name__, e)

    def _ns(self, t_s: float) -> int:
        return log_time_ns(t_s, self._unix_offset_s)

    def _wake(self) -> None:
        w = self._wake_w
        if w is not None:
            with contextlib.suppress(OSError):  # full (already woken) or closed: either way nothing to do
                w.send(b"\0")

    def _encoded(self, frame: DecisionFrame) -> list[tuple[str, bytes]]:
        return list(self._encode_frame(frame, self._unix_offset_s)) if self._encode_frame is not None else []

    # -- the server thread -------------------------------------------------------------------------
    def _serve(self) -> None:
        sel = self._sel
        try:
            while not self._stopping:
                timeout = 0.5
                if self.poll_s and (self._subscribed or self._pending):
                    timeout = self.poll_s
                if self._events:
                    timeout = min(timeout, max(self._gate.wait_s("\0event"), 0.005))
                if any(not c.open for c in self._clients):
                    timeout = min(timeout, 0.25, self.handshake_timeout_s / 2)
                for key, _mask in sel.select(timeout):
                    if key.data is None:
                        self._accept()
                    elif key.data == "wake":
                        with contextlib.suppress(OSError):
                            while self._wake_r.recv(4096):
                                pass
                    else:
                        self._service(key.data, _mask)
                self._drain()
                self._release_events()
                self._expire_handshakes()
        except Exception as e:  # the view stops; the robot does not
            self.error = f"server thread: {type(e).__name__}: {e}"
            log.error("live view stopped: %s", self.error)
        finally:
            for c in list(self._clients):
                with contextlib.suppress(OSError):
                    if c.open:
                        c.sock.send(ws.close_frame(1001, "server stopping"))
                self._drop(c, None)
            sel.close()

    def _accept(self) -> None:
        try:
            sock, addr = self._listen.accept()
        except (BlockingIOError, InterruptedError):
            return
        except OSError as e:
            log.warning("live view: accept failed: %s", e)
            return
        peer = f"{addr[0]}:{addr[1]}"
        if len(self._clients) >= self.max_clients:
            self.counts["clients_refused"] += 1
            with contextlib.suppress(OSError):
                sock.setblocking(False)
                sock.send(ws.http_error("503 Service Unavailable", f"at most {self.max_clients} live clients"))
            sock.close()
            log.warning("live view: client %s refused: already %d clients", peer, self.max_clients)
            return
        sock.setblocking(False)
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            if self._sndbuf:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, self._sndbuf)
        c = _Client(sock, peer, time.monotonic())
        self._clients.append(c)
        self.counts["clients_total"] += 1
        self._sel.register(sock, selectors.EVENT_READ, c)

    def _service(self, c: _Client, mask: int) -> None:
        if mask & selectors.EVENT_WRITE:
            self._flush(c)
        if mask & selectors.EVENT_READ and c in self._clients:
            try:
                data = c.sock.recv(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as e:
                self._drop(c, f"read failed: {e}")
                return
            if not data:
                self._drop(c, None)
                return
            try:
                self._received(c, data)
            except Exception as e:  # one client's odd message closes that client, never the server
                log.warning("live view: client %s: message not handled (%s: %s): closing it", c.peer,
                            type(e).__name__, e)
                self._close(c, 1011, "internal error")

    def _received(self, c: _Client, data: bytes) -> None:
        if not c.open:
            c.head += data
            end = c.head.find(b"\r\n\r\n")
            if end < 0:
                if len(c.head) > ws.MAX_REQUEST_BYTES:
                    self._reject(c, ws.HandshakeError("request head too long",
                                                      "431 Request Header Fields Too Large"))
                return
            head, data = bytes(c.head[:end + 4]), bytes(c.head[end + 4:])
            c.head = bytearray()
            try:
                reply = ws.handshake_response(ws.parse_request(head), SUBPROTOCOL)
            except ws.HandshakeError as e:
                self._reject(c, e)
                return
            c.open = True
            self._queue(c, reply)
            self._send_json(c, {"op": "serverInfo", "name": self.name, "capabilities": [],
                                "metadata": self._metadata, "sessionId": str(time.time_ns())})
            self._send_json(c, {"op": "advertise", "channels": [
                {"id": self._ids[ch.topic], "topic": ch.topic, "encoding": "json", "schemaName": ch.schema_name,
                 "schema": json.dumps(ch.schema, separators=(",", ":")), "schemaEncoding": "jsonschema"}
                for ch in self.channels]})
            log.info("live view: client %s connected", c.peer)
            if not data:
                return
        try:
            messages = c.reader.feed(data)
        except ws.ProtocolError as e:
            self._close(c, e.code, str(e))
            return
        for op, payload in messages:
            if c not in self._clients or c.closing:
                return
            if op == ws.OP_TEXT:
                self._on_text(c, payload)
            elif op == ws.OP_BINARY:
                self._status(c, 2, "binary client messages are not supported (no clientPublish)")
            elif op == ws.OP_PING:
                self._queue(c, ws.encode_frame(ws.OP_PONG, payload))
            elif op == ws.OP_CLOSE:
                code = struct.unpack("!H", payload[:2])[0] if len(payload) >= 2 else 1000
                self._close(c, code if code in (1000, 1001) else 1000, "")
                return

    def _on_text(self, c: _Client, payload: bytes) -> None:
        try:
            msg = json.loads(payload)
        except ValueError:
            self._status(c, 2, "not JSON")
            return
        op = msg.get("op") if isinstance(msg, dict) else None
        items = msg.get("subscriptions" if op == "subscribe" else "subscriptionIds") if op else None
        if op in ("subscribe", "unsubscribe") and not isinstance(items, list):
            self._status(c, 2, f"{op}: expected a list of {'subscriptions' if op == 'subscribe' else 'ids'}")
        elif op == "subscribe":
            for sub in items:
                self._subscribe(c, sub)
        elif op == "unsubscribe":
            for sid in items:
                cid = c.subs.pop(sid, None) if isinstance(sid, int) else None
                if cid is not None:
                    del c.by_channel[cid]
            self._update_subscribed()
        else:
            self._status(c, 1, f"op {op!r} is not supported by this server")

    def _subscribe(self, c: _Client, sub: Any) -> None:
        sid = sub.get("id") if isinstance(sub, dict) else None
        cid = sub.get("channelId") if isinstance(sub, dict) else None
        if not isinstance(sid, int) or not 0 <= sid < 1 << 32 or not isinstance(cid, int):
            self._status(c, 2, f"subscription {sub!r}: needs an integer id (u32) and channelId")
        elif cid not in self._ids.values():
            self._status(c, 2, f"subscription {sid}: no channel {cid}")
        elif sid in c.subs:
            self._status(c, 2, f"subscription id {sid} is in use")
        elif cid in c.by_channel:
            self._status(c, 1, f"channel {cid} is already subscribed (subscription {c.by_channel[cid]})")
        else:
            c.subs[sid], c.by_channel[cid] = cid, sid
            self._update_subscribed()
            latched = self._latched.get(cid)
            if latched is not None:
                self._queue(c, self._data_frame(sid, latched[1], latched[0]))

    def _update_subscribed(self) -> None:
        self._subscribed = {cid for c in self._clients for cid in c.by_channel}

    # -- sending -----------------------------------------------------------------------------------
    def _drain(self) -> None:
        while self._pending:
            kind, item, ts = self._pending.popleft()
            if kind == "frame":
                try:
                    item = self._encoded(item)
                except Exception as e:
                    self._count_error("encode_errors", e)
                    continue
                self.counts["frames_sent"] += 1
            elif kind == "message":
                item = [item]
            else:  # "encoded" in the loop
                self.counts["frames_sent"] += 1
            for topic, data in item:
                self._broadcast(topic, data, ts)

    def _release_events(self) -> None:
        while self._events and self._gate.allow("\0event"):
            event = self._events.popleft()
            try:
                topic, data = self._encode_event(event, self._unix_offset_s)
            except Exception as e:
                self._count_error("encode_errors", e)
                continue
            self.counts["events_sent"] += 1
            self._broadcast(topic, data, self._ns(event.t_s))

    def _broadcast(self, topic: str, data: bytes, ts_ns: int) -> None:
        cid = self._ids.get(topic)
        if cid is None:
            self.counts["unknown_topic"] += 1
            return
        if cid in self._latched_ids:
            self._latched[cid] = (data, ts_ns)
        for c in list(self._clients):
            sid = c.by_channel.get(cid)
            if sid is not None and not c.closing:
                self._queue(c, self._data_frame(sid, ts_ns, data))
                self.counts["messages_sent"] += 1

    @staticmethod
    def _data_frame(sid: int, ts_ns: int, data: bytes) -> bytes:
        return ws.encode_frame(ws.OP_BINARY, b"\x01" + struct.pack("<IQ", sid, ts_ns) + data)

    def _send_json(self, c: _Client, msg: dict[str, Any]) -> None:
        self._queue(c, ws.encode_frame(ws.OP_TEXT, json.dumps(msg, separators=(",", ":")).encode("utf-8")))

    def _status(self, c: _Client, level: int, message: str) -> None:
        self._send_json(c, {"op": "status", "level": level, "message": message})

    def _queue(self, c: _Client, data: bytes) -> None:
        if c not in self._clients:
            return
        if c.out_bytes + len(data) > self.max_queue_bytes:
            self.counts["clients_dropped"] += 1
            self._drop(c, f"not reading: send queue full ({c.out_bytes} bytes queued): dropped", level=logging.WARNING)
            return
        c.out.append(data)
        c.out_bytes += len(data)
        self._flush(c)

    def _flush(self, c: _Client) -> None:
        try:
            while c.out:
                chunk = c.out[0]
                n = c.sock.send(memoryview(chunk)[c.offset:])
                self.counts["bytes_sent"] += n
                c.offset += n
                if c.offset < len(chunk):
                    break
                c.out.popleft()
                c.out_bytes -= len(chunk)
                c.offset = 0
        except (BlockingIOError, InterruptedError):
            pass
        except OSError as e:
            self._drop(c, f"write failed: {e}")
            return
        if not c.out and c.closing:
            self._drop(c, None)
            return
        want = bool(c.out)
        if want != c.writing and c in self._clients:
            c.writing = want
            self._sel.modify(c.sock, selectors.EVENT_READ | (selectors.EVENT_WRITE if want else 0), c)

    def _close(self, c: _Client, code: int, reason: str) -> None:
        """Send a close frame, then drop the client once its queue is out."""
        if reason:
            log.info("live view: client %s: closing (%d %s)", c.peer, code, reason)
        self._queue(c, ws.close_frame(code, reason))
        c.closing = True
        if c in self._clients:
            self._flush(c)

    def _reject(self, c: _Client, e: ws.HandshakeError) -> None:
        log.info("live view: client %s refused: %s", c.peer, e)
        with contextlib.suppress(OSError):
            c.sock.send(ws.http_error(e.status, str(e)))
        self._drop(c, None)

    def _drop(self, c: _Client, why: str | None, level: int = logging.INFO) -> None:
        if c not in self._clients:
            return
        self._clients.remove(c)
        with contextlib.suppress(KeyError, ValueError, OSError):
            self._sel.unregister(c.sock)
        with contextlib.suppress(OSError):
            c.sock.close()
        self._update_subscribed()
        if why:
            log.log(level, "live view: client %s: %s", c.peer, why)
        else:
            log.info("live view: client %s disconnected", c.peer)

    def _expire_handshakes(self) -> None:
        now = time.monotonic()
        limit = self.handshake_timeout_s
        for c in [c for c in self._clients if not c.open and now - c.t_connect > limit]:
            self._drop(c, f"no WebSocket handshake within {limit:g} s: dropped")


def daemon_live_server(address: str, rate_hz: float, contract: Any, **options: Any) -> LiveServer:
    """The daemon's live view at '[HOST:]PORT': the flight record's channels (runtime/flight/channels.py), each
    decision encoded with the model's contract. Not started (`start()` binds: LiveServerError)."""
    host, port = parse_address(address)
    return LiveServer(CHANNELS, host=host, port=port, rate_hz=rate_hz,
                      encode_frame=lambda frame, offset_s: encode_frame(frame, contract, offset_s),
                      encode_event=encode_event, **options)
