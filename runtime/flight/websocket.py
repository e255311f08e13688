"""The server side of RFC 6455 (WebSocket) on the standard library: the robot's install gains no dependency.

Only what a live view needs: the HTTP upgrade handshake (Sec-WebSocket-Accept, one subprotocol chosen from the
client's list), server frames (unmasked, never fragmented), and an incremental reader of client frames (masked,
as RFC 6455 section 5.1 requires of every client frame; text/binary messages fragmented over continuation frames
reassembled; ping, pong and close between the fragments). Everything is bounded: the request head, one message,
the frames buffered. Violations raise `ProtocolError` with the close code to send (1002 protocol error, 1007 bad
UTF-8, 1009 too big). docs/live.md has the parts of the RFC this relies on.
"""

from __future__ import annotations

import base64
import hashlib
import struct

__all__ = ["ProtocolError", "HandshakeError", "Request", "parse_request", "accept_key", "handshake_response",
           "http_error", "encode_frame", "close_frame", "FrameReader", "OP_CONT", "OP_TEXT", "OP_BINARY",
           "OP_CLOSE", "OP_PING", "OP_PONG", "MAX_REQUEST_BYTES"]

GUID = "258EAFA5-E914-47DA-95CA-C5AB0DC85B11"
"""RFC 6455 section 1.3: the key's SHA-1 is taken over the key followed by this fixed string."""
OP_CONT, OP_TEXT, OP_BINARY, OP_CLOSE, OP_PING, OP_PONG = 0x0, 0x1, 0x2, 0x8, 0x9, 0xA
_DATA_OPS = (OP_TEXT, OP_BINARY)
_CONTROL_OPS = (OP_CLOSE, OP_PING, OP_PONG)
MAX_REQUEST_BYTES = 8192
"""Longest HTTP request head accepted (a browser's is ~600 bytes)."""
CLOSE_PROTOCOL, CLOSE_BAD_DATA, CLOSE_TOO_BIG = 1002, 1007, 1009


class ProtocolError(Exception):
    """The peer broke RFC 6455; `code` is the close status to send."""

    def __init__(self, message: str, code: int = CLOSE_PROTOCOL):
        super().__init__(message)
        self.code = code


class HandshakeError(Exception):
    """The upgrade request cannot be accepted; `status` is the HTTP status line's code and reason."""

    def __init__(self, message: str, status: str = "400 Bad Request"):
        super().__init__(message)
        self.status = status


class Request:
    """A parsed HTTP request head: method, path, headers (lower-case names)."""

    __slots__ = ("method", "path", "headers")

    def __init__(self, method: str, path: str, headers: dict[str, str]):
        self.method, self.path, self.headers = method, path, headers

    def tokens(self, name: str) -> list[str]:
        """A comma-separated header's values, stripped (case kept)."""
        return [t.strip() for t in self.headers.get(name, "").split(",") if t.strip()]


def parse_request(head: bytes) -> Request:
    """The request head (through the blank line) -> Request; HandshakeError for anything but a WebSocket upgrade."""
    try:
        text = head.decode("iso-8859-1")
    except UnicodeDecodeError:  # pragma: no cover - latin-1 decodes every byte
        raise HandshakeError("request head is not text") from None
    lines = text.split("\r\n")
    parts = lines[0].split(" ")
    if len(parts) != 3 or not parts[2].startswith("HTTP/1."):
        raise HandshakeError(f"not an HTTP/1.1 request line: {lines[0][:80]!r}")
    method, path, _version = parts
    headers: dict[str, str] = {}
    for line in lines[1:]:
        if not line:
            continue
        name, sep, value = line.partition(":")
        if not sep:
            raise HandshakeError(f"malformed header line {line[:80]!r}")
        key = name.strip().lower()
        headers[key] = f"{headers[key]}, {value.strip()}" if key in headers else value.strip()
    req = Request(method, path, headers)
    if method != "GET":
        raise HandshakeError(f"method {method} (a WebSocket upgrade is a GET)", "405 Method Not Allowed")
    if "websocket" not in (t.lower() for t in req.tokens("upgrade")):
        raise HandshakeError("not a WebSocket upgrade (Upgrade: websocket missing)", "426 Upgrade Required")
    if "upgrade" not in (t.lower() for t in req.tokens("connection")):
        raise HandshakeError("Connection: Upgrade missing")
    if headers.get("sec-websocket-version") != "13":
        raise HandshakeError(f"Sec-WebSocket-Version {headers.get('sec-websocket-version')!r} (13 is served)",
                             "426 Upgrade Required")
    key = headers.get("sec-websocket-key", "")
    try:
        raw = base64.b64decode(key, validate=True)
    except ValueError:
        raw = b""
    if len(raw) != 16:
        raise HandshakeError("Sec-WebSocket-Key is not 16 bytes in base64")
    return req


def accept_key(key: str) -> str:
    """Sec-WebSocket-Accept for a client's Sec-WebSocket-Key (RFC 6455 section 4.2.2)."""
    return base64.b64encode(hashlib.sha1((key + GUID).encode("ascii")).digest()).decode("ascii")


def handshake_response(req: Request, subprotocol: str) -> bytes:
    """101 Switching Protocols with the chosen subprotocol; HandshakeError if the client did not offer it."""
    if subprotocol not in req.tokens("sec-websocket-protocol"):
        offered = ", ".join(req.tokens("sec-websocket-protocol")) or "none"
        raise HandshakeError(f"subprotocol {subprotocol} required (offered: {offered})")
    return ("HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
            f"Sec-WebSocket-Accept: {accept_key(req.headers['sec-websocket-key'])}\r\n"
            f"Sec-WebSocket-Protocol: {subprotocol}\r\n\r\n").encode("ascii")


def http_error(status: str, message: str) -> bytes:
    """A plain-text HTTP error response that closes the connection."""
    body = (message + "\n").encode("utf-8", "replace")
    return (f"HTTP/1.1 {status}\r\nContent-Type: text/plain; charset=utf-8\r\nContent-Length: {len(body)}\r\n"
            "Connection: close\r\n\r\n").encode("ascii") + body


def encode_frame(opcode: int, payload: bytes) -> bytes:
    """One final, unmasked frame (a server never masks: RFC 6455 section 5.1)."""
    n = len(payload)
    if n < 126:
        head = struct.pack("!BB", 0x80 | opcode, n)
    elif n < 1 << 16:
        head = struct.pack("!BBH", 0x80 | opcode, 126, n)
    else:
        head = struct.pack("!BBQ", 0x80 | opcode, 127, n)
    return head + payload


def close_frame(code: int, reason: str = "") -> bytes:
    return encode_frame(OP_CLOSE, struct.pack("!H", code) + reason.encode("utf-8")[:120])


def _unmask(payload: bytes, mask: bytes) -> bytes:
    n = len(payload)
    if not n:
        return payload
    key = int.from_bytes((mask * (n // 4 + 1))[:n], "little")
    return (int.from_bytes(payload, "little") ^ key).to_bytes(n, "little")


class FrameReader:
    """Bytes from a client in, complete messages out: `feed(data)` returns [(opcode, payload)], where opcode is
    OP_TEXT or OP_BINARY (a whole message, fragments joined; text payloads checked UTF-8) or a control opcode
    (payload as sent). Raises ProtocolError; after it the connection is to be closed with its code."""

    def __init__(self, max_message_bytes: int = 1 << 16):
        self.max_message_bytes = max_message_bytes
        self._buf = bytearray()
        self._frag_op: int | None = None
        self._frag: list[bytes] = []
        self._frag_len = 0

    def feed(self, data: bytes) -> list[tuple[int, bytes]]:
        self._buf += data
        out: list[tuple[int, bytes]] = []
        while True:
            frame = self._next_frame()
            if frame is None:
                return out
            msg = self._message(*frame)
            if msg is not None:
                out.append(msg)

    def _next_frame(self) -> tuple[bool, int, bytes] | None:
        buf = self._buf
        if len(buf) < 2:
            return None
        b0, b1 = buf[0], buf[1]
        if b0 & 0x70:
            raise ProtocolError("reserved bits set (no extension was negotiated)")
        if not b1 & 0x80:
            raise ProtocolError("unmasked frame from a client")
        fin, opcode, n = bool(b0 & 0x80), b0 & 0x0F, b1 & 0x7F
        at = 2
        if n == 126:
            if len(buf) < 4:
                return None
            n, at = struct.unpack_from("!H", buf, 2)[0], 4
        elif n == 127:
            if len(buf) < 10:
                return None
            n, at = struct.unpack_from("!Q", buf, 2)[0], 10
        if opcode in _CONTROL_OPS and (n > 125 or not fin):
            raise ProtocolError("control frame longer than 125 bytes or fragmented")
        if n > self.max_message_bytes:
            raise ProtocolError(f"frame of {n} bytes (at most {self.max_message_bytes})", CLOSE_TOO_BIG)
        if len(buf) < at + 4 + n:
            return None
        mask = bytes(buf[at:at + 4])
        payload = _unmask(bytes(buf[at + 4:at + 4 + n]), mask)
        del buf[:at + 4 + n]
        return fin, opcode, payload

    def _message(self, fin: bool, opcode: int, payload: bytes) -> tuple[int, bytes] | None:
        if opcode in _CONTROL_OPS:
            return opcode, payload
        if opcode in _DATA_OPS:
            if self._frag_op is not None:
                raise ProtocolError("a new message began inside a fragmented one")
            if fin:
                return self._whole(opcode, payload)
            self._frag_op, self._frag, self._frag_len = opcode, [payload], len(payload)
            return None
        if opcode == OP_CONT:
            if self._frag_op is None:
                raise ProtocolError("continuation frame without a message to continue")
            self._frag_len += len(payload)
            if self._frag_len > self.max_message_bytes:
                raise ProtocolError(f"message over {self.max_message_bytes} bytes", CLOSE_TOO_BIG)
            self._frag.append(payload)
            if not fin:
                return None
            op, data = self._frag_op, b"".join(self._frag)
            self._frag_op, self._frag, self._frag_len = None, [], 0
            return self._whole(op, data)
        raise ProtocolError(f"reserved opcode 0x{opcode:x}")

    @staticmethod
    def _whole(opcode: int, payload: bytes) -> tuple[int, bytes]:
        if opcode == OP_TEXT:
            try:
                payload.decode("utf-8")
            except UnicodeDecodeError:
                raise ProtocolError("text message is not UTF-8", CLOSE_BAD_DATA) from None
        return opcode, payload
