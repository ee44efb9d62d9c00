"""Bytes to and from a printer over pyserial: serial ports, ptys, ``socket://``.

:class:`Transport` opens a port by device path or any pyserial URL
(``serial.serial_for_url``), resets the board through DTR, writes bytes and
reads whole lines.  It knows nothing of G-code; :mod:`printer.protocol`
decides what to write.  A vanished device (cable out, board off) raises
:class:`Disconnected`.
"""

from __future__ import annotations

import errno
import time

import serial
import serial.tools.list_ports

from slicer.errors import UserError

__all__ = ["Transport", "Disconnected", "list_ports"]


class Disconnected(Exception):
    """The port went away while open."""


def list_ports() -> list[tuple[str, str, str]]:
    """``(device, description, hardware id)`` of each serial port found."""
    return [(p.device, p.description or "", p.hwid or "")
            for p in sorted(serial.tools.list_ports.comports(), key=lambda p: p.device)]


class Transport:
    """One open serial connection that yields lines."""

    def __init__(self, port: str, baud: int = 115200, *, dtr_reset: bool = True):
        self.port = port
        self.baud = baud
        self.dtr_reset = dtr_reset
        self._ser: serial.SerialBase | None = None
        self._buf = bytearray()

    def open(self) -> None:
        """Open the port for this program alone (an advisory lock on POSIX,
        as every pyserial program that asks for one honours; Windows opens
        serial ports exclusively anyway).  A port that is missing, busy or
        refuses the baud rate is a :class:`UserError`."""
        if self.baud <= 0:
            raise UserError(f"bad baud rate {self.baud}; use e.g. --baud 115200 or 250000")
        try:
            self._ser = serial.serial_for_url(self.port, baudrate=self.baud, timeout=0,
                                              write_timeout=10, exclusive=True,
                                              do_not_open=True)
            self._ser.open()
        except OverflowError:
            self._ser = None
            raise UserError(f"bad baud rate {self.baud}: port {self.port} cannot be set to it; "
                            "use e.g. --baud 115200 or 250000") from None
        except (serial.SerialException, ValueError, OSError) as e:
            self._ser = None
            if getattr(e, "errno", None) in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EBUSY):
                raise UserError(f"port {self.port} is in use by another program "
                                "(another foamslicer print?); stop it first") from None
            raise UserError(f"cannot open port {self.port}: {e}; check the port "
                            "('foamslicer printer ports' lists them) and that no other "
                            "program holds it") from None
        if self.dtr_reset:
            self.reset_board()

    def reset_board(self) -> None:
        """Pulse DTR: an Arduino-style board reboots and says ``start``."""
        try:
            self._ser.dtr = False
            time.sleep(0.1)
            self._ser.dtr = True
        except (OSError, serial.SerialException, ValueError, AttributeError):
            pass                # ptys and sockets have no DTR line
        try:
            self._ser.reset_input_buffer()
        except (OSError, serial.SerialException):
            pass
        self._buf.clear()

    @property
    def is_open(self) -> bool:
        return self._ser is not None and self._ser.is_open

    def fileno(self) -> int | None:
        try:
            return self._ser.fileno()
        except Exception:
            return None

    def write(self, data: bytes) -> None:
        if not data:
            return
        try:
            self._ser.write(data)
        except (serial.SerialException, OSError) as e:
            raise Disconnected(f"writing to {self.port} failed: {e}") from None

    def read_lines(self, timeout: float) -> list[str]:
        """Lines (without endings) that arrived within ``timeout`` seconds.

        Returns as soon as at least one byte arrived; partial lines wait in a
        buffer for the next call.
        """
        ser = self._ser
        try:
            if ser.timeout != timeout:
                ser.timeout = timeout
            first = ser.read(1)
            if first:
                waiting = ser.in_waiting
                self._buf += first + (ser.read(waiting) if waiting else b"")
        except (serial.SerialException, OSError) as e:
            raise Disconnected(f"reading from {self.port} failed: {e}") from None
        if b"\n" not in self._buf:
            return []
        *lines, rest = self._buf.split(b"\n")
        self._buf = bytearray(rest)
        return [ln.rstrip(b"\r").decode("latin-1") for ln in lines]

    def close(self) -> None:
        if self._ser is not None:
            try:
                self._ser.close()
            except Exception:
                pass
            self._ser = None
