"""CAN captures: the run's ``can.log`` (candump format) and the readers of .log/.asc/.blf."""

from __future__ import annotations

import io
import os
import threading
import time
from pathlib import Path
from typing import Any

from hil.transport.can.config import BusClosedError, BusConfigError, Frame

_TEXT_FORMATS = (".log", ".asc")


_FORMATS = (*_TEXT_FORMATS, ".blf")


class CaptureWriter:
    """Writes frames (both directions, with timestamps) to a python-can log file.

    The format follows the suffix: ``.log`` (candump -L, the default choice), ``.asc``,
    ``.blf``. Text formats are flushed to the OS after every frame, so a capture survives a
    killed process (not a power cut: no fsync); BLF compresses in blocks and is complete only
    after :meth:`close`. Timestamps are ``frame.t + time_offset``; the default offset turns
    the monotonic bus clock into Unix time, as candump writes.
    """

    def __init__(self, path: str | os.PathLike[str], *, channel: str = "can0",
                 time_offset: float | None = None, append: bool = False) -> None:
        """``append``: add to an existing ``.log`` (a restarted node's capture goes on where
        its predecessor's ended); the other formats are written whole."""
        import can

        self.path = Path(path)
        suffix = self.path.suffix.lower()
        if suffix not in _FORMATS:
            raise BusConfigError(f"capture file must end in {', '.join(_FORMATS)}, got "
                                 f"{self.path.name!r}")
        self._can = can
        self._offset = time.time() - time.monotonic() if time_offset is None else time_offset
        # .log lines are formatted here (python-can's CanutilsLogWriter format, which its
        # reader and candump's tools read): a frame costs a string and one write, not a
        # can.Message and the writer's generic path (the driver writes 11 frames a step)
        self._log = None
        self._writer: Any = None
        if suffix == ".log":
            self._log = open(self.path, "a" if append else "w", encoding="ascii")
            self._log_ch = f"can{channel}" if str(channel).isdigit() else str(channel)
            self._first_t: float | None = None
        else:
            if append:
                raise BusConfigError(f"only a .log capture can be appended to, not "
                                     f"{self.path.name!r}")
            self._channel = 1
            self._writer = {".asc": can.ASCWriter, ".blf": can.BLFWriter}[suffix](self.path)
        self._flush = suffix in _TEXT_FORMATS
        self._lock = threading.Lock()
        self._closed = False
        self.frames_written = 0

    def write(self, frame: Frame, rx: bool | None = None) -> None:
        """Write one frame; ``rx`` overrides ``frame.is_rx`` (direction seen by this node)."""
        if self._log is not None:
            self._write_log(frame, frame.is_rx if rx is None else bool(rx))
            return
        if rx is not None:
            frame = frame._replace(is_rx=bool(rx))
        msg = self._can.Message(timestamp=self._time(frame),
                                arbitration_id=frame.arbitration_id,
                                is_extended_id=frame.is_extended_id, data=frame.data,
                                is_rx=frame.is_rx, channel=self._channel, is_fd=False)
        with self._lock:
            if self._closed:
                raise BusClosedError(f"capture {self.path} is closed")
            self._writer.on_message_received(msg)
            if self._flush:
                self._writer.file.flush()
            self.frames_written += 1

    def _time(self, frame: Frame) -> float:
        """A frame's capture time: the interface's own stamp of a received frame (kernel or
        hardware, Frame.stamp) where it gave one, else the bus clock on the Unix clock."""
        stamp = frame.stamp
        if frame.is_rx and stamp is not None:
            return stamp
        return frame.t + self._offset

    def _write_log(self, frame: Frame, is_rx: bool) -> None:
        t = self._time(frame._replace(is_rx=is_rx))
        ident = (f"{frame.arbitration_id:08X}" if frame.is_extended_id
                 else f"{frame.arbitration_id:03X}")
        with self._lock:
            if self._closed:
                raise BusClosedError(f"capture {self.path} is closed")
            if self._first_t is None:
                self._first_t = t
            elif t < self._first_t:  # as python-can's writer: never before the first frame
                t = self._first_t
            self._log.write(f"({t:f}) {self._log_ch} {ident}#{bytes(frame.data).hex().upper()}"
                            f" {'R' if is_rx else 'T'}\n")
            self._log.flush()
            self.frames_written += 1

    def write_sent(self, arbitration_id: int, data: bytes, is_extended_id: bool = False,
                   t: float | None = None) -> None:
        """Write a frame this node sent, stamped ``t`` (default: ``time.monotonic()`` now).
        A bus opened with ``capture=`` does this (and the received side) by itself."""
        self.write(Frame(time.monotonic() if t is None else t, arbitration_id, bytes(data),
                         bool(is_extended_id), False))

    def close(self) -> None:
        with self._lock:
            if not self._closed:
                self._closed = True
                if self._log is not None:
                    self._log.close()
                else:
                    self._writer.stop()

    def __enter__(self) -> CaptureWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_capture(path: str | os.PathLike[str]) -> list[Frame]:
    """Data frames of a capture (.log, .asc, .blf), in file order, ``t`` as written.

    A ``.log`` cut short by a crash is read up to its last complete line."""
    import can

    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in _FORMATS:
        raise BusConfigError(f"capture file must end in {', '.join(_FORMATS)}, got {p.name!r}")
    if not p.is_file():
        raise FileNotFoundError(f"no capture file {str(p)!r}")
    if suffix == ".log":
        text = p.read_text(errors="replace")
        if text and not text.endswith("\n"):
            text = text[: text.rfind("\n") + 1]
        reader: Any = can.CanutilsLogReader(io.StringIO(text))
    else:
        reader = can.LogReader(p)
    out = []
    try:
        for msg in reader:
            if msg.is_error_frame or msg.is_remote_frame or msg.is_fd:
                continue
            out.append(Frame(float(msg.timestamp), msg.arbitration_id, bytes(msg.data),
                             bool(msg.is_extended_id), bool(msg.is_rx)))
    except (ValueError, IndexError) as e:
        raise BusConfigError(f"{p}: not a readable {suffix} capture ({e})") from e
    finally:
        reader.stop()
    return out
