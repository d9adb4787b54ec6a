"""CAN adapters emulated for tests, speaking their real protocols, so the rig's side is
python-can's own interface code:

- :class:`SlcanAdapter`: a CANable-style serial adapter on a pseudo-terminal (the Lawicel /
  slcan ASCII protocol); python-can's ``slcan`` interface opens the pty's path;
- :class:`SocketcandServer`: a socketcand daemon on 127.0.0.1 serving one bus to any number
  of clients (python-can's ``socketcand`` interface): a remote bus that several processes
  share, as a real socketcand in front of a kernel CAN interface is.

The slcan emulator is the adapter *and* the bus behind it: frames the host sends are kept in
``sent`` (and given to ``on_frame``), frames put on the bus with :meth:`inject` reach the host.
"""

from __future__ import annotations

import os
import select
import threading
import time
import tty
from typing import Callable

# Lawicel bitrate codes (S0..S8)
SLCAN_BITRATES = {"0": 10_000, "1": 20_000, "2": 50_000, "3": 100_000, "4": 125_000,
                  "5": 250_000, "6": 500_000, "7": 750_000, "8": 1_000_000}


class SlcanAdapter:
    """A Lawicel/slcan adapter on a pty: ``path`` is the serial port the host opens.

    Answers as a CANable does: ``S<n>`` (bitrate), ``O``/``L``/``C`` (open, listen-only,
    close), ``V``/``v``/``N`` (versions, serial number), ``F`` (status flags), ``Z<n>``
    (timestamps), ``t``/``T`` (send a standard/extended frame: ``z``/``Z`` when accepted, BEL
    when the channel is closed or the line is malformed); a frame from the bus goes to the host
    as ``tIIILDD..`` / ``TIIIIIIIILDD..``."""

    def __init__(self, on_frame: Callable[[int, bytes, bool], None] | None = None) -> None:
        self._master, slave = os.openpty()
        tty.setraw(slave)
        self.path = os.ttyname(slave)
        self._slave = slave  # kept open: the pty lives while the emulator does
        self.on_frame = on_frame
        self.bitrate: int | None = None
        self.is_open = False
        self.listen_only = False
        self.sent: list[tuple[float, int, bytes, bool]] = []  # (time, id, data, extended)
        self.commands: list[str] = []  # every line the host wrote, in order
        self.errors = 0  # lines answered with BEL
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True, name="slcan-pty")
        self._thread.start()

    # ------------------------------------------------------------------ host -> adapter

    def _serve(self) -> None:
        buf = bytearray()
        while not self._stop.is_set():
            ready, _, _ = select.select([self._master], [], [], 0.05)
            if not ready:
                continue
            try:
                chunk = os.read(self._master, 4096)
            except OSError:  # the host side closed
                continue
            buf.extend(chunk)
            while b"\r" in buf:
                line, _, rest = bytes(buf).partition(b"\r")
                buf = bytearray(rest)
                self._answer(line.decode("ascii", "replace"))

    def _answer(self, line: str) -> None:
        with self._lock:
            self.commands.append(line)
        reply = self._reply(line)
        if reply == b"\a":
            self.errors += 1
        self._write(reply)

    def _reply(self, line: str) -> bytes:
        if not line:
            return b"\r"
        c, arg = line[0], line[1:]
        if c == "S":
            if self.is_open or arg not in SLCAN_BITRATES:
                return b"\a"
            self.bitrate = SLCAN_BITRATES[arg]
            return b"\r"
        if c in "OL":
            if self.is_open:
                return b"\a"
            self.is_open, self.listen_only = True, c == "L"
            return b"\r"
        if c == "C":
            self.is_open = False
            return b"\r"
        if c == "V":
            return b"V1013\r"
        if c == "v":
            return b"vSTM32\r"
        if c == "N":
            return b"NHIL1\r"
        if c == "F":
            return b"F00\r"
        if c in "Zs":
            return b"\r"
        if c in "tT":
            frame = self._parse(c, arg)
            if frame is None or not self.is_open or self.listen_only:
                return b"\a"
            ident, data, ext = frame
            with self._lock:
                self.sent.append((time.monotonic(), ident, data, ext))
            if self.on_frame is not None:
                self.on_frame(ident, data, ext)
            return b"Z\r" if ext else b"z\r"
        return b"\a"

    @staticmethod
    def _parse(kind: str, arg: str) -> tuple[int, bytes, bool] | None:
        n = 8 if kind == "T" else 3
        try:
            ident = int(arg[:n], 16)
            dlc = int(arg[n])
            data = bytes.fromhex(arg[n + 1:])
        except (ValueError, IndexError):
            return None
        if len(arg[:n]) != n or len(data) != dlc or dlc > 8:
            return None
        if ident > (0x1FFFFFFF if kind == "T" else 0x7FF):
            return None
        return ident, data, kind == "T"

    # ------------------------------------------------------------------ bus -> host

    def inject(self, ident: int, data: bytes, extended: bool = False) -> None:
        """A frame from the bus: the host reads it (only while the channel is open, as an
        adapter delivers nothing when closed)."""
        if not self.is_open:
            return
        head = f"T{ident:08X}" if extended else f"t{ident:03X}"
        self._write(f"{head}{len(data)}{bytes(data).hex().upper()}\r".encode())

    def _write(self, b: bytes) -> None:
        try:
            os.write(self._master, b)
        except OSError:
            pass

    def frames(self) -> list[tuple[float, int, bytes, bool]]:
        with self._lock:
            return list(self.sent)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        for fd in (self._master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass

    def __enter__(self) -> "SlcanAdapter":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class SocketcandServer:
    """A socketcand daemon on 127.0.0.1 with one bus (``channel``): every client that opened
    it in raw mode gets every frame the others send, as ``< frame ID SECS.USECS DATA >``
    (python-can's ``socketcand`` interface is the client; a remote bus, shared by any number
    of processes). The protocol's handshake as socketcand speaks it: ``< hi >``, then
    ``< open CHANNEL >`` -> ``< ok >``, ``< rawmode >`` -> ``< ok >``, then ``< send ID LEN
    B0 B1 ... >`` per frame; anything else is answered ``< error ... >``."""

    def __init__(self, channel: str = "vcan0") -> None:
        import socket

        self.channel = channel
        self._srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._srv.bind(("127.0.0.1", 0))
        self._srv.listen(16)
        self.port = self._srv.getsockname()[1]
        self._clients: list = []  # sockets in raw mode
        self._lock = threading.Lock()
        self.frames = 0  # frames relayed (sent by a client)
        self.errors = 0  # lines answered with an error
        self.opened = 0  # clients that opened the channel
        self.is_down = False  # the bus is down: connections closed, new ones refused
        self._conns: list = []
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._accept, daemon=True,
                                          name="socketcand-accept")]
        self._threads[0].start()

    def _accept(self) -> None:
        self._srv.settimeout(0.1)
        while not self._stop.is_set():
            try:
                conn, _ = self._srv.accept()
            except OSError:
                continue
            if self.is_down:  # as socketcand with its CAN interface down: no bus to open
                conn.close()
                continue
            with self._lock:
                self._conns.append(conn)
            th = threading.Thread(target=self._serve, args=(conn,), daemon=True,
                                  name="socketcand-client")
            self._threads.append(th)
            th.start()

    def _serve(self, conn) -> None:
        import socket

        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        conn.settimeout(0.1)
        state = "hello"
        buf = ""
        try:
            conn.sendall(b"< hi >")
            while not self._stop.is_set():
                try:
                    chunk = conn.recv(65536)
                except socket.timeout:
                    continue
                if not chunk:
                    break
                buf += chunk.decode("ascii", "replace")
                while ">" in buf:
                    start = buf.find("<")
                    end = buf.find(">")
                    if start == -1 or start > end:
                        buf = buf[end + 1:]
                        continue
                    line, buf = buf[start + 1:end].strip(), buf[end + 1:]
                    state = self._command(conn, state, line)
        except OSError:
            pass
        finally:
            with self._lock:
                if conn in self._clients:
                    self._clients.remove(conn)
                if conn in self._conns:
                    self._conns.remove(conn)
            conn.close()

    def _command(self, conn, state: str, line: str) -> str:
        words = line.split()
        if state == "hello" and words[:1] == ["open"]:
            if words[1:] != [self.channel]:
                return self._error(conn, state, f"no such bus {' '.join(words[1:])}")
            self.opened += 1
            conn.sendall(b"< ok >")
            return "bcm"
        if state == "bcm" and words == ["rawmode"]:
            with self._lock:
                self._clients.append(conn)
            conn.sendall(b"< ok >")
            return "raw"
        if state == "raw" and words[:1] == ["send"] and len(words) >= 3:
            try:
                ident, n = words[1], int(words[2], 16)
                data = bytes(int(b, 16) for b in words[3:])
                if len(data) != n or n > 8 or len(ident) not in (3, 8):
                    raise ValueError(line)
                int(ident, 16)
            except ValueError:
                return self._error(conn, state, "bad frame")
            t = time.time()
            out = f"< frame {ident} {t:.6f} {data.hex().upper()} >".encode()
            with self._lock:
                self.frames += 1
                others = [c for c in self._clients if c is not conn]
            for c in others:
                try:
                    c.sendall(out)
                except OSError:
                    pass
            return state
        return self._error(conn, state, f"unexpected '{line}'")

    def set_down(self, down: bool) -> None:
        """Take the bus down (every connection is closed, new ones are refused) or bring it
        back (clients connect again)."""
        import socket

        self.is_down = down
        if down:
            with self._lock:
                conns = list(self._conns)
            for c in conns:
                try:
                    c.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass

    def _error(self, conn, state: str, why: str) -> str:
        self.errors += 1
        conn.sendall(f"< error {why} >".encode())
        return state

    def close(self) -> None:
        self._stop.set()
        self._srv.close()
        for th in self._threads:
            th.join(timeout=2)

    def __enter__(self) -> "SocketcandServer":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
