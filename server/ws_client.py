"""A raw WebSocket client of the telemetry endpoint (``/ws/telemetry``), for load and
back-pressure checks; the service itself does not use it.

:class:`RawClient` speaks just enough of RFC 6455 on a plain blocking socket with a tiny receive
buffer, so that a client which stops reading fills the server's buffers within a few frames
(what ``server.ws`` must survive without the loop or the other clients noticing). It is used by
``scripts/load_test.py`` (its stalling client) and ``tests/test_ws.py`` (the stalled-client
test). It lives in the package, not in the tests, because the script runs without them (it only
needs the repository on ``PYTHONPATH``, as for its other ``server`` imports).
"""

from __future__ import annotations

import base64
import os
import socket
import struct
from typing import Any
from urllib.parse import urlsplit

import orjson


class RawClient:
    """A WebSocket client on a plain socket (``url``: ``ws://host:port/path?query``) with a
    ``rcvbuf``-byte receive buffer; ``timeout`` s for every socket operation. Raises
    ConnectionError when the server does not switch protocols or closes the connection."""

    def __init__(self, url: str, rcvbuf: int = 4096, timeout: float = 30.0):
        u = urlsplit(url)
        self.sock = socket.socket()
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        self.sock.settimeout(timeout)
        self.sock.connect((u.hostname, u.port or 80))
        path = u.path + (f"?{u.query}" if u.query else "")
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall((f"GET {path} HTTP/1.1\r\nHost: {u.netloc}\r\nUpgrade: websocket\r\n"
                           f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                           f"Sec-WebSocket-Version: 13\r\n\r\n").encode())
        self.buf = b""
        while b"\r\n\r\n" not in self.buf:
            self._fill()
        head, self.buf = self.buf.split(b"\r\n\r\n", 1)
        if not head.startswith(b"HTTP/1.1 101"):
            raise ConnectionError(head.decode(errors="replace"))

    def _fill(self) -> None:
        chunk = self.sock.recv(65536)
        if not chunk:
            raise ConnectionError("closed by the server")
        self.buf += chunk

    def _take(self, n: int) -> bytes:
        while len(self.buf) < n:
            self._fill()
        out, self.buf = self.buf[:n], self.buf[n:]
        return out

    def _send(self, opcode: int, payload: bytes) -> None:
        """One masked frame (payloads below 64 KiB)."""
        mask = os.urandom(4)
        n = len(payload)
        head = bytes([0x80 | opcode]) + (bytes([0x80 | n]) if n < 126
                                         else bytes([0x80 | 126]) + struct.pack("!H", n))
        body = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
        self.sock.sendall(head + mask + body)

    def recv_text(self) -> bytes:
        """The payload of the next text message (pings answered, other control frames
        skipped); ConnectionError on a close frame."""
        while True:
            b0, b1 = self._take(2)
            n = b1 & 0x7F
            if n == 126:
                n = struct.unpack("!H", self._take(2))[0]
            elif n == 127:
                n = struct.unpack("!Q", self._take(8))[0]
            payload = self._take(n)
            opcode = b0 & 0x0F
            if opcode == 0x1:
                return payload
            if opcode == 0x8:
                raise ConnectionError(f"closed by the server: {payload[2:]!r}")
            if opcode == 0x9:
                self._send(0xA, payload)

    def recv(self) -> Any:
        """The next text message, parsed as JSON."""
        return orjson.loads(self.recv_text())

    def close(self) -> None:
        self.sock.close()
