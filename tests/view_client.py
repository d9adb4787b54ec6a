"""A bare WebSocket client of ``hil view`` for tests and bench/bench_view.py: the handshake, a few
client messages (any text, malformed ones included), and the choice to stop reading — which the
protocol's real clients never make on purpose. Standard library only."""

from __future__ import annotations

import base64
import json
import os
import socket
import struct
import time
from typing import Any


class RawClient:
    def __init__(self, host: str, port: int, subprotocol: str = "foxglove.sdk.v1",
                 rcvbuf: int | None = None, timeout: float = 10.0) -> None:
        self._next_sub = 1  # the next subscription id (the protocol refuses one in use)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        if rcvbuf is not None:  # before connect: the window the server may fill
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        self.sock.settimeout(timeout)
        self.sock.connect((host, port))
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall((f"GET / HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\n"
                           f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
                           f"Sec-WebSocket-Version: 13\r\nSec-WebSocket-Protocol: {subprotocol}"
                           f"\r\n\r\n").encode())
        buf = b""
        while b"\r\n\r\n" not in buf:
            got = self.sock.recv(4096)
            if not got:
                raise ConnectionError("closed during the handshake")
            buf += got
        head, self.buf = buf.split(b"\r\n\r\n", 1)
        self.status = head.split(b"\r\n", 1)[0].decode()
        if " 101 " not in self.status:
            raise ConnectionError(f"handshake refused: {self.status}")

    def send_text(self, text: str) -> None:
        self._send(0x1, text.encode())

    def send_json(self, obj: Any) -> None:
        self.send_text(json.dumps(obj))

    def send_binary(self, data: bytes) -> None:
        self._send(0x2, data)

    def _send(self, opcode: int, data: bytes) -> None:
        mask = os.urandom(4)
        n = len(data)
        if n < 126:
            head = struct.pack("!BB", 0x80 | opcode, 0x80 | n)
        elif n < 65536:
            head = struct.pack("!BBH", 0x80 | opcode, 0x80 | 126, n)
        else:
            head = struct.pack("!BBQ", 0x80 | opcode, 0x80 | 127, n)
        self.sock.sendall(head + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(data)))

    def _read(self, n: int) -> bytes:
        while len(self.buf) < n:
            got = self.sock.recv(65536)
            if not got:
                raise ConnectionError("closed")
            self.buf += got
        out, self.buf = self.buf[:n], self.buf[n:]
        return out

    def recv(self) -> tuple[int, bytes]:
        """One frame: (opcode, payload); text is opcode 1, binary 2, close 8."""
        b0, b1 = self._read(2)
        n = b1 & 0x7F
        if n == 126:
            n = struct.unpack("!H", self._read(2))[0]
        elif n == 127:
            n = struct.unpack("!Q", self._read(8))[0]
        return b0 & 0x0F, self._read(n)

    def recv_json_until(self, op: str, timeout: float = 10.0) -> dict[str, Any]:
        """The next JSON message with ``"op": op`` (others are skipped)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            kind, data = self.recv()
            if kind == 1:
                msg = json.loads(data)
                if msg.get("op") == op:
                    return msg
            elif kind == 8:
                raise ConnectionError("the server closed the connection")
        raise TimeoutError(f"no {op!r} message within {timeout} s")

    def channels(self, timeout: float = 10.0) -> dict[str, int]:
        """topic -> channel id, from the server's advertise message."""
        return {c["topic"]: c["id"] for c in self.recv_json_until("advertise", timeout)["channels"]}

    def subscribe(self, channel_ids: list[int]) -> None:
        """Subscribe to ``channel_ids``, each with a subscription id of its own (unique over
        this client's calls: the protocol refuses an id already in use)."""
        first = self._next_sub
        self._next_sub = first + len(channel_ids)
        self.send_json({"op": "subscribe", "subscriptions": [
            {"id": first + i, "channelId": c} for i, c in enumerate(channel_ids)]})

    def close(self) -> None:
        try:
            self.sock.close()
        except OSError:
            pass
