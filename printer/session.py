"""One live connection: a transport and a protocol driven together.

:class:`Session` moves bytes between :class:`printer.transport.Transport` and
:class:`printer.protocol.MarlinProtocol` (write what the protocol wants sent,
read lines, let time pass), writes the transcript and hands back the
protocol's events.  Jobs and one-off commands are built on it.
"""

from __future__ import annotations

import time
from typing import Callable

from .protocol import Config, Connected, Fatal, MarlinProtocol
from .transport import Disconnected, Transport

__all__ = ["Session", "ConnectFailed"]


class ConnectFailed(Exception):
    """The handshake did not finish: ``kind`` and ``message`` as in Fatal."""

    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind
        self.message = message


class Session:
    """A transport, a protocol, an optional transcript, one clock."""

    def __init__(self, transport: Transport, config: Config | None = None, *,
                 transcript=None, clock: Callable[[], float] = time.monotonic):
        self.transport = transport
        config = config or Config()
        if config.baud is None:
            config.baud = transport.baud
        self.protocol = MarlinProtocol(config)
        self.transcript = transcript
        self.clock = clock
        self.received: list[str] = []     # filled only when keep_lines is set
        self.keep_lines = False

    def open(self) -> None:
        self.transport.open()
        self.protocol.open(self.clock())

    def flush_output(self) -> None:
        """Send what the protocol queued, logging it first (write-ahead).

        The transcript reaches the OS before the bytes reach the port, so a
        host killed mid-job (SIGKILL, power) never leaves lines on the wire
        that its transcript lacks: a resume can then match the printer's last
        line number to the command the old job sent with it.
        """
        out = self.protocol.take_output()
        if out:
            if self.transcript is not None:
                self.transcript.sent(out)
                self.transcript.flush()
            self.transport.write(out)

    def step(self, timeout: float = 0.05) -> list:
        """Write, read for up to ``timeout`` s, tick; the events that came.

        A vanished port becomes a ``Fatal("lost", ...)`` event.
        """
        proto = self.protocol
        try:
            self.flush_output()
            now = self.clock()
            deadline = proto.next_deadline(now)
            if deadline is not None:
                timeout = max(0.0, min(timeout, deadline - now))
            lines = self.transport.read_lines(timeout)
            for line in lines:
                if self.transcript is not None:
                    self.transcript.received(line)
                if self.keep_lines:
                    self.received.append(line)
                proto.receive(line, self.clock())
                self.flush_output()
            proto.tick(self.clock())
            self.flush_output()
        except Disconnected as e:
            proto._fatal("lost", f"connection lost: {e}")
        return proto.take_events()

    def connect(self, on_event: Callable | None = None) -> Connected:
        """Open and handshake; raises :class:`ConnectFailed`."""
        self.open()
        while True:
            connected = None
            for ev in self.step(0.05):
                if on_event:
                    on_event(ev)
                if isinstance(ev, Fatal):
                    raise ConnectFailed(ev.kind, ev.message)
                if isinstance(ev, Connected):
                    connected = ev
            if connected is not None:
                return connected

    def close(self) -> None:
        self.transport.close()
