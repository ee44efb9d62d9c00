"""A Marlin printer emulated on a real pty, for the printer tests and benchmark.

The emulator owns the master side of ``os.openpty()``; the host under test
opens the slave by its device path (:attr:`MarlinEmulator.port`) with
pyserial, as it would ``/dev/ttyACM0``.  It behaves like Marlin 2 where the
host can tell:

- numbered lines are checked like Marlin (``N`` must be last + 1 unless the
  line is ``M110``; XOR checksum), errors are answered ``Error:...``,
  ``Resend: <last+1>``, ``ok`` and flush the receive buffer;
- a bounded receive buffer (``rx_size`` bytes, overrun bytes are lost) and a
  command buffer of ``bufsize`` slots filled only while a slot is free;
- ``ok`` or ``ok N<n> P<planner free> B<buffer free>`` (ADVANCED_OK);
- a planner of ``planner_size`` moves; moves, dwells, homing and heating take
  time, and a blocked command says ``echo:busy: processing`` every
  ``busy_interval`` seconds; heating waits report ``T:... W:?``;
- ``M105`` temperatures, ``M155`` auto-report, ``M115`` firmware and
  capabilities, ``M112`` (halt) and ``M108`` (end a heating wait) through
  the emergency parser, ``//action:``;
- bytes in both directions are paced at the configured baud rate (10 bits a
  byte), since a pty itself has no baud limit;
- faults (:class:`Faults`): corrupted bytes either way, lost ``ok``, an error
  without its ``ok``, a reset (``start``) or a disconnect after a given line,
  a halt, Marlin's ``Stopped`` state (``stop_at``: moves refused, still
  acknowledged, until ``M999``), host actions;
- ``heat_report="prusa"``: heating waits report as Prusa's firmware does
  (``T:... E:0 W:?`` for ``M109``, ``T:... E:0 B:...`` for ``M190``: no ``W:``);
- ``strip_comments``: Marlin's reader drops a line from ``;`` on, its
  checksum with it;
- ``password``: Marlin's PASSWORD_FEATURE, locked: every command but
  ``M511 P<password>`` is answered ``echo:Printer locked! (Unlock with M511
  or LCD)`` and acknowledged, and not run.

:class:`Dialect` words errors and resend requests differently (``rs <n>``,
no ``ok`` after an error) to check that the host only relies on
``Resend``/``rs`` and timeouts; Prusa's host actions (``// action:cancel``);
a firmware that sends ``M115``'s ``ok`` before its report (OctoPrint's
virtual printer with ``okBeforeCommandOutput``).

Run it alone: ``python tests/marlin_emulator.py --baud 250000`` prints the
port to connect to.
"""

from __future__ import annotations

import math
import multiprocessing
import os
import random
import re
import select
import string
import time
import tty
from collections import deque
from dataclasses import dataclass, field


@dataclass
class Faults:
    """What goes wrong, and when (probabilities per line)."""
    corrupt_in: float = 0.0        # a host line gets a byte changed or dropped
    corrupt_out: float = 0.0       # a printer line gets a byte changed
    lose_ok: float = 0.0           # an ``ok`` is never sent
    error_no_ok: float = 0.0       # a line error's closing ``ok`` is never sent
    reset_at: int | None = None    # reset (boot, ``start``) after executing line N
    reset_says: str = "start"      # a reset board's first line: boot noise, ``\xfe\x00start``
    disconnect_at: int | None = None  # close the port after executing line N
    replug_after: float | None = None  # then, with its state kept, a new port after this
    # the disconnect waits (past line N) until the command buffer holds this many lines more, so
    # that the board surely runs on through lines whose oks the host never saw: a loaded machine
    # that reads the host's lines late has an empty buffer at line N
    disconnect_buffered: int = 0
    halt_at: int | None = None     # ``Error:Printer halted`` after line N
    stop_at: int | None = None     # Marlin's stop() after line N: moves refused until M999
    actions: dict = field(default_factory=dict)  # line N -> ``//action:`` name
    seed: int = 1


@dataclass
class Dialect:
    """How the firmware words things."""
    advanced_ok: bool = True
    resend: str = "Resend: {n}"
    ok_after_error: bool = True
    err_checksum: str = "Error:checksum mismatch, Last Line: {last}"
    err_line: str = "Error:Line Number is not Last Line Number+1, Last Line: {last}"
    err_no_checksum: str = "Error:No Checksum with line number, Last Line: {last}"
    err_no_line: str = "Error:No Line Number with checksum, Last Line: {last}"
    autoreport_temp: bool = True
    emergency_parser: bool = True
    wait_after: float | None = None   # say ``wait`` when idle this long (NO_TIMEOUTS)
    machine: str = "Emulated Foam Printer"
    action: str = "//action:"         # Prusa's firmware: "// action:" (MSG_OCTOPRINT_CANCEL...)
    ok_before_output: bool = False    # M115's ok, then its report


#: a firmware that words errors its own way and sends no ``ok`` after one
OTHER_DIALECT = Dialect(advanced_ok=False, resend="rs {n}", ok_after_error=False,
                        err_checksum="Error:bad sum on {last}", err_line="Error: expected {n} got other",
                        err_no_checksum="Error:cs? {last}", err_no_line="Error:n? {last}",
                        autoreport_temp=False, emergency_parser=False)

_WORD = re.compile(r"([A-Z])([-+]?\d*\.?\d+)")
#: Marlin's STR_ERR_STOPPED
STR_ERR_STOPPED = ("Printer stopped due to errors. Fix the error and use M999 to restart. "
                   "(Temperature is reset. Set it after restarting)")
_PRINTABLE = (string.ascii_letters + string.digits + " .-*:").encode()


def _cs(data: bytes) -> int:
    c = 0
    for b in data:
        c ^= b
    return c


class MarlinEmulator:
    """One emulated printer; :meth:`run` is its loop (thread or process)."""

    def __init__(self, baud: int = 115200, *, pace: bool = True, bufsize: int = 4,
                 rx_size: int = 128, planner_size: int = 16,
                 dialect: Dialect | None = None, faults: Faults | None = None,
                 boot_delay: float | None = 0.2, busy_interval: float = 2.0,
                 move_time_scale: float = 0.0, dwell_scale: float = 1.0,
                 home_time: float = 0.0, heat_rate: float = 50.0,
                 report_interval: float = 1.0, heat_report: str = "marlin",
                 strip_comments: bool = False, max_line: int | None = None,
                 press_after: float | None = None, password: int | None = None):
        self.baud = baud
        self.pace = pace
        self.bt = 10.0 / baud
        self.bufsize = bufsize
        self.rx_size = rx_size
        self.planner_size = planner_size
        self.dialect = dialect or Dialect()
        self.faults = faults or Faults()
        self.boot_delay = boot_delay
        self.busy_interval = busy_interval
        self.move_time_scale = move_time_scale
        self.dwell_scale = dwell_scale
        self.home_time = home_time
        self.heat_rate = heat_rate
        self.report_interval = report_interval
        self.heat_report = heat_report
        self.strip_comments = strip_comments
        self.max_line = max_line            # keep this many bytes of a line (a small MAX_CMD_SIZE)
        self.press_after = press_after      # M0/M1: the user presses the button after this (s)
        self.password = password            # PASSWORD_FEATURE: locked until M511 P<password>
        self.refused: list[str] = []       # moves a stopped printer acknowledged, not ran
        self.rng = random.Random(self.faults.seed)
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        self.port = os.ttyname(self.slave)
        self.executed: list[str] = []      # commands executed, in order
        self.executed_n: list[int | None] = []
        self.stats = dict(line_errors=0, resend_requests=0, corrupted_in=0, corrupted_out=0,
                          lost_oks=0, errors_without_ok=0, overruns=0, resets=0, busy=0,
                          bytes_in=0, bytes_out=0, halted=0, waits=0, heat_breaks=0)
        self.connected = True
        self._boot(time.monotonic(), first=True)

    # ---------------------------------------------------------- state

    def _boot(self, now: float, first: bool = False) -> None:
        self.last_n = 0
        self.wire_in: deque = deque()       # (arrival time, line bytes)
        self.wire_end = now
        self.partial = bytearray()          # host bytes read, no newline yet
        self.rx = bytearray()
        self.queue: deque = deque()         # (n, command)
        self.current = None                 # command being executed: dict
        self.planner: deque = deque()       # end times of planned moves
        self.out = bytearray()
        self.tx_clock = now
        self.temps = {"T": [20.0, 0.0], "B": [20.0, 0.0]}
        self.last_heat = now
        self.autoreport = 0.0
        self.next_report = math.inf
        self.halted = False
        self.stopped = False                # Marlin's MF_STOPPED: moves refused until M999
        self.last_input = now
        self.next_wait = 0.0                # NO_TIMEOUTS: the next ``wait`` when idle
        if first and self.boot_delay is not None:
            self.boot_at = now + self.boot_delay
        elif not first:
            self.boot_at = now
        else:
            self.boot_at = math.inf

    # ---------------------------------------------------------- output

    def _say(self, text: str, kind: str = "") -> None:
        f = self.faults
        if kind == "ok" and f.lose_ok and self.rng.random() < f.lose_ok:
            self.stats["lost_oks"] += 1
            return
        data = bytearray(text.encode("latin-1"))
        if f.corrupt_out and data and self.rng.random() < f.corrupt_out:
            i = self.rng.randrange(len(data))
            data[i] = self._other_byte(data[i])
            self.stats["corrupted_out"] += 1
        if not self.out:
            self.tx_clock = max(self.tx_clock, time.monotonic())
        self.out += data + b"\n"

    def _other_byte(self, b: int) -> int:
        while True:
            c = self._PRINT[self.rng.randrange(len(self._PRINT))]
            if c != b:
                return c

    _PRINT = _PRINTABLE

    def _flush_out(self, now: float) -> None:
        if not self.out or not self.connected:
            return
        if self.pace:
            if now < self.tx_clock:
                return
            n = min(len(self.out), int((now - self.tx_clock) / self.bt) + 1)
        else:
            n = len(self.out)
        try:
            written = os.write(self.master, bytes(self.out[:n]))
        except BlockingIOError:
            return
        except OSError:
            return
        del self.out[:written]
        self.stats["bytes_out"] += written
        if self.pace:
            self.tx_clock += written * self.bt

    # ----------------------------------------------------------- input

    def _read_host(self, now: float) -> None:
        try:
            data = os.read(self.master, 65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            return
        if not data:
            return
        self.stats["bytes_in"] += len(data)
        self.partial += data
        while True:
            i = self.partial.find(b"\n")
            if i < 0:
                break
            line = bytes(self.partial[:i + 1])
            del self.partial[:i + 1]
            f = self.faults
            if f.corrupt_in and len(line) > 1 and self.rng.random() < f.corrupt_in:
                b = bytearray(line)
                j = self.rng.randrange(len(b) - 1)
                if self.rng.random() < 0.1:
                    del b[j]
                else:
                    b[j] = self._other_byte(b[j])
                line = bytes(b)
                self.stats["corrupted_in"] += 1
            start = max(now, self.wire_end)
            self.wire_end = start + len(line) * self.bt if self.pace else now
            self.wire_in.append((self.wire_end, line))

    def _deliver(self, now: float) -> None:
        """Lines whose last byte has arrived go to the receive buffer; the
        main loop keeps up with the wire, so each is parsed as it lands."""
        while self.wire_in and self.wire_in[0][0] <= now:
            self._parse()
            _, line = self.wire_in.popleft()
            self.last_input = now
            if self.boot_at < math.inf:
                continue                    # still in the bootloader: input is lost
            if (self.dialect.emergency_parser and not self.halted
                    and line.strip().split(b"*")[0].endswith(b"M112")):
                self._kill("Error:Printer halted. kill() called!")
                continue
            if (self.dialect.emergency_parser and self.current is not None
                    and self.current["wait"] in ("heat", "user")
                    and line.strip().split(b"*")[0].endswith(b"M108")):
                self.current["wait"] = None     # wait_for_heatup = false; M108 still queues
                self.stats["heat_breaks"] += 1
            if self.halted:
                continue
            if self.max_line is not None and len(line) > self.max_line + 1:
                line = line[:self.max_line] + b"\n"   # Marlin drops the rest, checksum and all
            space = self.rx_size - len(self.rx)
            if len(line) > space:
                self.stats["overruns"] += len(line) - space
                line = line[:max(0, space)]
            self.rx += line

    # --------------------------------------------------------- parsing

    def _line_error(self, template: str) -> None:
        d = self.dialect
        self.stats["line_errors"] += 1
        self._say(template.format(last=self.last_n, n=self.last_n + 1))
        self.rx.clear()                      # Marlin flushes its receive buffer
        self.stats["resend_requests"] += 1
        self._say(d.resend.format(n=self.last_n + 1))
        if d.ok_after_error:
            if self.faults.error_no_ok and self.rng.random() < self.faults.error_no_ok:
                self.stats["errors_without_ok"] += 1
            else:
                self._say("ok", "ok")

    def _parse(self) -> None:
        while len(self.queue) < self.bufsize and not self.halted:
            i = self.rx.find(b"\n")
            if i < 0:
                return
            raw = bytes(self.rx[:i])
            del self.rx[:i + 1]
            if self.strip_comments and b";" in raw:
                raw = raw[:raw.find(b";")]      # Marlin: a comment runs to the end of the line
            text = raw.decode("latin-1").strip()
            if not text:
                continue
            d = self.dialect
            n = None
            if text[0] == "N":
                m = re.match(r"N(\d+)\s*", text)
                if not m:
                    self._line_error(d.err_line)
                    continue
                n = int(m.group(1))
                star = text.rfind("*")         # Marlin: strrchr, the checksum follows the last '*'
                is_m110 = "M110" in text
                if n != self.last_n + 1 and not is_m110:
                    self._line_error(d.err_line)
                    continue
                if star < 0:
                    self._line_error(d.err_no_checksum)
                    continue
                digits = re.match(r"\d*", text[star + 1:]).group(0)
                if not digits or int(digits) != _cs(text[:star].encode("latin-1")):
                    self._line_error(d.err_checksum)
                    continue
                cmd = text[m.end():star].strip()
                if is_m110:
                    pm = re.search(r"M110\s*N(\d+)", cmd)
                    self.last_n = int(pm.group(1)) if pm else n
                else:
                    self.last_n = n
            else:
                if "*" in text:
                    self._line_error(d.err_no_line)
                    continue
                cmd = text
            self.queue.append((n, cmd))

    # -------------------------------------------------------- execution

    def _words(self, cmd: str) -> tuple[str, dict]:
        head, _, rest = cmd.partition(" ")
        return head.upper(), {k: float(v) for k, v in _WORD.findall(rest.upper())}

    def _temp_text(self) -> str:
        t, b = self.temps["T"], self.temps["B"]
        return f"T:{t[0]:.2f} /{t[1]:.2f} B:{b[0]:.2f} /{b[1]:.2f} @:0 B@:0"

    def _heat(self, now: float) -> None:
        dt = now - self.last_heat
        self.last_heat = now
        for v in self.temps.values():
            goal = v[1] if v[1] > 0 else 20.0
            step = self.heat_rate * dt
            v[0] = min(goal, v[0] + step) if v[0] < goal else max(goal, v[0] - step)

    def _start(self, n, cmd: str, now: float) -> dict:
        """Begin a command: returns its execution record."""
        code, p = self._words(cmd)
        job = {"n": n, "cmd": cmd, "code": code, "until": now, "wait": None,
               "next_busy": now + self.busy_interval, "reply": None}
        if self.password is not None and code != "M511":
            # gcode.cpp, process_parsed_command: STR_PRINTER_LOCKED, then ok_to_send()
            self._say("echo:Printer locked! (Unlock with M511 or LCD)")
            job["refused"] = True
        elif code == "M511":
            if self.password is not None and p.get("P") == self.password:
                self.password = None            # Password::authentication_check()
            elif self.password is not None:
                self._say("Incorrect Password")
        elif self.stopped and code in ("G0", "G1", "G2", "G3"):
            # Marlin 2's queue: "Movement commands give an alert when the machine is stopped"
            self._say(STR_ERR_STOPPED)
            job["refused"] = True
        elif code == "M999":
            self.stopped = False
        elif code in ("G0", "G1", "G2", "G3"):
            if self.move_time_scale > 0:
                dist = math.sqrt(sum(p.get(a, 0.0) ** 2 for a in "XYZ")) or 1.0
                feed = p.get("F", 3000.0) / 60.0
                job["move"] = dist / feed * self.move_time_scale
                job["wait"] = "planner"
        elif code == "G4":
            dwell = p.get("P", 0.0) / 1000.0 + p.get("S", 0.0)
            job["dwell"] = dwell * self.dwell_scale
            job["wait"] = "drain"
        elif code == "G28":
            job["dwell"] = self.home_time
            job["wait"] = "drain"
        elif code == "M400":
            job["dwell"] = 0.0
            job["wait"] = "drain"
        elif code in ("M104", "M109"):
            self.temps["T"][1] = p.get("S", 0.0)
            if code == "M109":
                job["wait"] = "heat"
                job["heater"] = "T"
        elif code in ("M140", "M190"):
            self.temps["B"][1] = p.get("S", 0.0)
            if code == "M190":
                job["wait"] = "heat"
                job["heater"] = "B"
        elif code == "M105":
            job["reply"] = "ok " + self._temp_text()
        elif code == "M155":
            self.autoreport = p.get("S", 0.0)
            self.next_report = now + self.autoreport if self.autoreport else math.inf
        elif code == "M115":
            d = self.dialect
            report = ["FIRMWARE_NAME:Marlin 2.1.2.1 (emulator) SOURCE_CODE_URL:"
                      "github.com/MarlinFirmware/Marlin PROTOCOL_VERSION:1.0 "
                      f"MACHINE_TYPE:{d.machine} EXTRUDER_COUNT:1 UUID:00000000-0000"]
            for cap, on in (("SERIAL_XON_XOFF", False), ("BINARY_FILE_TRANSFER", False),
                            ("EEPROM", True), ("AUTOREPORT_TEMP", d.autoreport_temp),
                            ("ADVANCED_OK", d.advanced_ok),
                            ("EMERGENCY_PARSER", d.emergency_parser),
                            ("HOST_ACTION_COMMANDS", True), ("PROMPT_SUPPORT", False)):
                report.append(f"Cap:{cap}:{int(on)}")
            if d.ok_before_output:
                job["after_ok"] = report
            else:
                for line in report:
                    self._say(line)
        elif code == "M112":
            self._kill("Error:Printer halted. kill() called!")
        elif code == "M118":                  # the text on the serial port, as it is
            self._say(cmd.partition(" ")[2])
        elif code in ("M0", "M1"):            # wait for the user (HOST_PROMPT_SUPPORT's prompt)
            for line in ("prompt_end", "prompt_begin M0/1 Break Called", "prompt_button Continue",
                         "prompt_show"):
                self._say(self.dialect.action + line)
            job["wait"] = "user"
            job["next_busy"] = now
            job["until"] = now + self.press_after if self.press_after is not None else math.inf
        return job

    def _blocked(self, job: dict, now: float) -> bool:
        """True while the command cannot finish yet."""
        while self.planner and self.planner[0] <= now:
            self.planner.popleft()
        w = job["wait"]
        if w is None:
            return False
        if w == "planner":
            if len(self.planner) >= self.planner_size:
                return True
            start = self.planner[-1] if self.planner else now
            self.planner.append(max(start, now) + job["move"])
            job["wait"] = None
            return False
        if w == "drain":
            if self.planner:
                return True
            job["wait"] = "dwell"
            job["until"] = now + job["dwell"]
            return now < job["until"]
        if w == "dwell":
            return now < job["until"]
        if w == "user":
            if now >= job["until"]:
                return False
            if now >= job["next_busy"]:
                job["next_busy"] = now + self.busy_interval
                self._say("echo:busy: paused for user")
            return True
        if w == "heat":
            v = self.temps[job["heater"]]
            if v[0] >= v[1] - 1.0:
                return False
            if now >= job.get("next_temp", 0.0):
                job["next_temp"] = now + self.report_interval
                if self.heat_report == "prusa":
                    t, b = self.temps["T"], self.temps["B"]
                    self._say(f"T:{t[0]:.1f} E:0 W:?" if job["heater"] == "T"
                              else f"T:{t[0]:.1f} E:0 B:{b[0]:.1f}")
                else:
                    self._say(" " + self._temp_text() + " W:?")
            job["next_busy"] = now + self.busy_interval
            return True
        return False

    def _ack(self, job: dict, now: float) -> None:
        self.queue.popleft()
        if job.get("refused"):
            self.refused.append(job["cmd"])
        else:
            self.executed.append(job["cmd"])
            self.executed_n.append(job["n"])
        if job["reply"]:
            self._say(job["reply"], "ok")
        elif self.dialect.advanced_ok:
            free = self.planner_size - len(self.planner)
            nn = f"N{job['n']} " if job["n"] is not None else ""
            # B counts the slots free with this command still in the buffer (Marlin 2)
            self._say(f"ok {nn}P{free} B{self.bufsize - len(self.queue) - 1}", "ok")
        else:
            self._say("ok", "ok")
        for line in job.get("after_ok", ()):
            self._say(line)
        n, f = job["n"], self.faults
        if n is not None:
            if n in f.actions:
                self._say(self.dialect.action + f.actions[n])
            if f.halt_at == n:
                f.halt_at = None
                self._kill("Error:Printer halted. kill() called!")
            if f.stop_at == n:
                f.stop_at = None
                self.stop()
            if f.reset_at == n:
                f.reset_at = None
                self.reset(now)
            elif (f.disconnect_at is not None and n >= f.disconnect_at
                  and len(self.queue) >= f.disconnect_buffered):
                f.disconnect_at = None
                self.disconnect()

    def stop(self) -> None:
        """Marlin's ``stop()`` (a heater error on a build that stops rather than kills): heaters
        off, ``Error:`` and the message once, then every move refused (and acknowledged)."""
        if not self.stopped:
            self.stopped = True
            self.stats["stopped"] = self.stats.get("stopped", 0) + 1
            for v in self.temps.values():
                v[1] = 0.0
            self._say("Error:" + STR_ERR_STOPPED)

    def _kill(self, message: str) -> None:
        self.halted = True
        self.stats["halted"] += 1
        self.queue.clear()
        self.current = None
        self._say(message)

    def reset(self, now: float | None = None) -> None:
        """A spurious reset: everything buffered is lost; the board says start."""
        self.stats["resets"] += 1
        keep_out = bytes(self.out)             # what was already on its way
        self._boot(now or time.monotonic())
        self.out += keep_out

    def disconnect(self) -> None:
        """The cable comes out: the pty goes away.  The board runs on: it
        executes what it had buffered, its answers go nowhere."""
        self.connected = False
        data = bytes(self.out)          # what was said goes out, then the line dies
        while data:
            try:
                data = data[os.write(self.master, data):]
            except BlockingIOError:
                time.sleep(0.001)
            except OSError:
                break
        time.sleep(0.1)
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass
        self.out.clear()
        self.wire_in.clear()                # bytes on the cable are lost
        self.partial.clear()
        if self.faults.replug_after is not None:
            self.replug_at = time.monotonic() + self.faults.replug_after

    replug_at = math.inf
    _ctl = None

    def _replug(self) -> None:
        """The cable goes back in: a new device node, the same board."""
        self.replug_at = math.inf
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        self.port = os.ttyname(self.slave)
        self.out.clear()
        self.connected = True
        self.stats["replugs"] = self.stats.get("replugs", 0) + 1
        if self._ctl is not None:
            self._ctl.send(("port", self.port))

    def _execute(self, now: float) -> None:
        while not self.halted:
            if self.current is None:
                if not self.queue:
                    return
                n, cmd = self.queue[0]
                self.current = self._start(n, cmd, now)
                if self.halted:
                    return
            job = self.current
            if self._blocked(job, now):
                if self.busy_interval and now >= job["next_busy"]:
                    job["next_busy"] = now + self.busy_interval
                    self.stats["busy"] += 1
                    self._say("echo:busy: processing")
                return
            self.current = None
            self._ack(job, now)
            self._parse()

    # -------------------------------------------------------------- loop

    def _next_event(self, now: float) -> float:
        t = now + 0.005
        if self.wire_in:
            t = min(t, self.wire_in[0][0])
        if self.out and self.pace:
            t = min(t, self.tx_clock)
        if self.current is not None:
            t = min(t, self.current.get("until", t), now + 0.001)
        return max(0.0, t - now)

    def step(self, now: float) -> None:
        if self.replug_at <= now:
            self._replug()
        if self.boot_at <= now:
            self.boot_at = math.inf
            self.rx.clear()
            for line in ("start" if not self.stats["resets"] else self.faults.reset_says,
                         "echo:Marlin 2.1.2.1 (emulator)",
                         "echo: Last Updated: 2024-01-01", "echo:Free Memory: 4096"):
                self._say(line)
        self._read_host(now)
        self._deliver(now)
        self._heat(now)
        self._parse()
        self._execute(now)
        if self.autoreport and now >= self.next_report and not self.halted:
            self.next_report = now + self.autoreport
            self._say(" " + self._temp_text())
        d = self.dialect
        if d.wait_after and not self.queue and self.current is None and not self.halted:
            if now - self.last_input >= d.wait_after and now >= self.next_wait:
                self.next_wait = now + d.wait_after
                self.stats["waits"] += 1
                self._say("wait")
        self._flush_out(now)

    def run(self, ctl=None, stop=None) -> None:
        """Serve until ``stop`` (an Event) is set or ``ctl`` (a Connection) says so."""
        self._ctl = ctl
        fds = []
        while True:
            if stop is not None and stop.is_set():
                return
            now = time.monotonic()
            fds = [self.master] if self.connected else []
            if ctl is not None:
                fds.append(ctl.fileno())
            timeout = self._next_event(now)
            r, _, _ = select.select(fds, [], [], timeout)
            if ctl is not None and ctl.fileno() in r:
                msg = ctl.recv()
                if msg == "stop":
                    return
            self.step(time.monotonic())

    def results(self) -> dict:
        return {"executed": self.executed, "executed_n": self.executed_n, "refused": self.refused,
                "stats": dict(self.stats), "port": self.port,
                "temps": {k: list(v) for k, v in self.temps.items()}}


class EmulatorProcess:
    """A :class:`MarlinEmulator` in its own process (no GIL shared with the host).

    Use as a context manager; :meth:`stop` returns the emulator's results:
    ``executed`` (commands in execution order), ``executed_n``, ``stats``.
    """

    def __init__(self, **kwargs):
        self.emu = MarlinEmulator(**kwargs)
        self.port = self.emu.port
        ctx = multiprocessing.get_context("fork")
        self._parent, child = ctx.Pipe()
        self._proc = ctx.Process(target=self._serve, args=(child,), daemon=True)
        self._proc.start()
        child.close()
        os.close(self.emu.master)          # the child holds the pty now
        os.close(self.emu.slave)
        self._results = None

    def _serve(self, conn) -> None:
        self._parent.close()
        self.emu.run(ctl=conn)
        conn.send(self.emu.results())
        conn.close()

    _ctl = None

    def next_port(self, timeout: float = 10.0) -> str:
        """The new device path after a replug (see Faults.replug_after)."""
        if not self._parent.poll(timeout):
            raise TimeoutError("the emulator did not come back")
        kind, port = self._parent.recv()
        assert kind == "port"
        self.port = port
        return port

    def stop(self) -> dict:
        if self._results is None:
            self._parent.send("stop")
            while True:
                msg = self._parent.recv()
                if isinstance(msg, dict):
                    break
            self._results = msg
            self._proc.join(5)
        return self._results

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        try:
            self.stop()
        except (EOFError, OSError, BrokenPipeError):
            pass
        if self._proc.is_alive():
            self._proc.kill()


def main(argv=None) -> int:
    import argparse
    ap = argparse.ArgumentParser(description="Emulated Marlin printer on a pty")
    ap.add_argument("--baud", type=int, default=115200)
    ap.add_argument("--bufsize", type=int, default=4)
    ap.add_argument("--no-advanced-ok", action="store_true")
    ap.add_argument("--corrupt", type=float, default=0.0)
    ap.add_argument("--lose-ok", type=float, default=0.0)
    a = ap.parse_args(argv)
    emu = MarlinEmulator(a.baud, bufsize=a.bufsize, dialect=Dialect(advanced_ok=not a.no_advanced_ok),
                         faults=Faults(corrupt_in=a.corrupt, lose_ok=a.lose_ok), boot_delay=None)
    print(emu.port, flush=True)
    try:
        emu.run()
    except KeyboardInterrupt:
        print(emu.stats)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
