"""Bytes to and from a printer over pyserial: serial ports, ptys, ``socket://``.

:class:`Transport` opens a port by device path or any pyserial URL
(``serial.serial_for_url``), resets the board through DTR, writes bytes and
reads whole lines.  It knows nothing of G-code; :mod:`printer.protocol`
decides what to write.  A vanished device (cable out, board off) raises
:class:`Disconnected`.
"""

from __future__ import annotations

import errno
import os
import time

try:                          # POSIX only: Windows opens a serial port for one program anyway
    import fcntl
    import termios
except ImportError:           # pragma: no cover - Windows
    fcntl = termios = None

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


#: the pyserial URL schemes that reach a printer over the network, whose URL needs ``host:port``
_NETWORK_SCHEMES = ("socket", "rfc2217")


def check_url(port: str) -> None:
    """A one-line UserError where ``port`` is a network URL (``socket://``, ``rfc2217://``) without a host
    and a port: pyserial would compare the missing port with a number and leak its ``TypeError``
    (``'<=' not supported between 'int' and 'NoneType'``), which says nothing of the fix."""
    import urllib.parse

    parts = urllib.parse.urlsplit(port)
    if parts.scheme.lower() not in _NETWORK_SCHEMES:
        return
    try:
        number = parts.port
    except ValueError:
        number = None
    if not parts.hostname or number is None:
        raise UserError(f"--port {port}: a {parts.scheme}:// URL needs host:port "
                        f"(e.g. {parts.scheme}://192.168.1.50:8888)")


class Transport:
    """One open serial connection that yields lines."""

    def __init__(self, port: str, baud: int = 115200, *, dtr_reset: bool = True):
        self.port = port
        self.baud = baud
        self.dtr_reset = dtr_reset
        self._ser: serial.SerialBase | None = None
        self._buf = bytearray()
        self._tty_excl = False      # TIOCEXCL set by this transport: cleared again on close

    def open(self) -> None:
        """Open the port for this program alone.  On POSIX that takes two locks:
        pyserial's ``exclusive=True`` (``flock``, which only programs that ask for
        it honour: pyserial's own default, ``exclusive=None``, asks for nothing), and
        then the tty's ``TIOCEXCL`` (:meth:`_hold_tty`), which makes the kernel refuse
        any later ``open()`` of the device with ``EBUSY`` whether it asks or not, so a
        plain ``serial.Serial(port)`` or ``cat`` cannot write into the job and have its
        ``ok`` taken for a line of the file.  Root (``CAP_SYS_ADMIN``) is not kept out
        by ``TIOCEXCL``.  Windows opens serial ports exclusively anyway.  A port that is
        missing, busy (``EBUSY`` from another program's ``TIOCEXCL``, or a ``flock``
        held) or refuses the baud rate is a :class:`UserError`."""
        if self.baud <= 0:
            raise UserError(f"bad baud rate {self.baud}; use e.g. --baud 115200 or 250000")
        check_url(self.port)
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
        self._hold_tty()
        if self.dtr_reset:
            self.reset_board()

    def _hold_tty(self) -> None:
        """Set ``TIOCEXCL`` on the open tty, so that the kernel refuses every later
        ``open()`` of it by a non-root program with ``EBUSY``; the ``flock`` alone
        only keeps out programs that ask for it.  Not a tty (``socket://``, a pipe)
        or no such ioctl: the ``flock`` is all there is, as before."""
        if fcntl is None or not hasattr(termios, "TIOCEXCL"):
            return
        fd = self.fileno()
        if fd is None:
            return
        try:
            if os.isatty(fd):
                fcntl.ioctl(fd, termios.TIOCEXCL)
                self._tty_excl = True
        except OSError:
            pass

    def _release_tty(self) -> None:
        """Clear ``TIOCEXCL`` (``TIOCNXCL``) before the port closes.  The kernel drops
        the flag with a serial device's last close, but a pty keeps it for as long as
        its master is open (a printer emulator, a serial-over-network bridge): left
        set, the next non-root open (the job's own resume) would fail with ``EBUSY``."""
        if not self._tty_excl:
            return
        self._tty_excl = False
        fd = self.fileno()
        if fd is None:
            return
        try:
            fcntl.ioctl(fd, termios.TIOCNXCL)
        except OSError:
            pass                # the device is gone: so is the flag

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
            self._release_tty()
            try:
                self._ser.close()
            except Exception:
                pass
            self._ser = None
