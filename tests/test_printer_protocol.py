"""The Marlin protocol state machine, fed by hand and by hypothesis."""

from __future__ import annotations

import re

import pytest
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from printer.protocol import (
    Config,
    Confirmed,
    Connected,
    Fatal,
    HostAction,
    MarlinProtocol,
    Notice,
    Temperatures,
    checksum,
    clean_command,
    format_line,
    is_start,
    parse_temperatures,
    printer_stopped,
    renumbers,
)

# ----------------------------------------------------------------- helpers

def sent_lines(proto) -> list[str]:
    return [ln for ln in proto.take_output().decode().splitlines() if ln]


def number(line: str) -> int:
    return int(re.match(r"N(\d+) ", line).group(1))


def handshake(proto, now=0.0, ok_suffix="", caps=()):
    """Drive the handshake: start, M110 ok, M115 answer and ok."""
    proto.open(now)
    proto.receive("start", now)
    out = sent_lines(proto)
    assert out == [format_line(0, "M110 N0").decode().strip()]
    proto.receive("ok" + ok_suffix.format(n=0), now)
    out = sent_lines(proto)
    assert out == [format_line(1, "M115").decode().strip()]
    proto.receive("FIRMWARE_NAME:Marlin 2.1.2 MACHINE_TYPE:Foamer EXTRUDER_COUNT:1", now)
    for cap in caps:
        proto.receive(f"Cap:{cap}:1", now)
    proto.receive("ok" + ok_suffix.format(n=1), now)
    return proto.take_events()


# ------------------------------------------------------------------ lines

def test_checksum_and_format_match_marlin():
    assert checksum("N0 M110 N0") == 125       # the well-known value hosts send
    assert format_line(0, "M110 N0") == b"N0 M110 N0*125\n"
    line = format_line(12, "G1 X1 Y2").decode()
    body, cs = line.strip().split("*")
    assert int(cs) == checksum(body)


def test_clean_command_strips_comments_blanks_and_numbers():
    assert clean_command("G1 X1 ; move") == "G1 X1"
    assert clean_command("   ; only a comment") == ""
    assert clean_command("\t\n") == ""
    assert clean_command("N42 G28*17") == "G28"
    assert clean_command("  M104 S200  ") == "M104 S200"


def test_clean_command_strips_a_line_number_without_a_checksum():
    """``N10 G28`` goes out as ``N<n> G28*..``, not ``N<n> N10 G28*..``."""
    assert clean_command("N10 G28") == "G28"
    assert clean_command("n7 G1 X5 ; move") == "G1 X5"
    assert clean_command("N10G28") == "G28"
    assert clean_command("M117 N10 left alone") == "M117 N10 left alone"


def test_clean_command_drops_a_byte_order_mark():
    """A file read as plain UTF-8 starts with U+FEFF where Notepad wrote it: never on the wire."""
    assert clean_command("\ufeffG28\n") == "G28"
    assert clean_command("\ufeff  N5 G1 X1*12") == "G1 X1"
    assert clean_command("\ufeff; foamslicer: foam = cone") == ""
    assert clean_command("\ufeff") == ""


def test_parse_temperatures():
    t = parse_temperatures("ok T:200.1 /200.0 B:60.0 /60.0 @:127 B@:0")
    assert t == {"T": (200.1, 200.0), "B": (60.0, 60.0)}
    t = parse_temperatures(" T0:21.5 /0.0 T1:22.0 /0.0 B:20.0 /0.0 @:0 B@:0")
    assert t["T0"] == (21.5, 0.0) and t["T1"] == (22.0, 0.0)
    assert parse_temperatures("echo:busy: processing") == {}


# -------------------------------------------------------------- handshake

def test_handshake_reads_firmware_caps_and_sizes_window_from_B():
    p = MarlinProtocol()
    ev = handshake(p, ok_suffix=" N{n} P15 B7", caps=["ADVANCED_OK", "AUTOREPORT_TEMP",
                                                      "EMERGENCY_PARSER"])
    conn = [e for e in ev if isinstance(e, Connected)]
    assert len(conn) == 1
    assert conn[0].firmware["MACHINE_TYPE"] == "Foamer"
    assert conn[0].capabilities["ADVANCED_OK"] and conn[0].capabilities["EMERGENCY_PARSER"]
    assert p.window == 8                      # B7 free while the acked command holds one
    # auto-report is switched on first thing
    assert sent_lines(p) == [format_line(2, "M155 S2").decode().strip()]


def test_one_line_at_a_time_when_printer_reports_nothing():
    p = MarlinProtocol()
    handshake(p)
    assert p.window == 1
    for i in range(5):
        p.send(f"G1 X{i}", i)
    assert len(sent_lines(p)) == 1
    p.receive("ok", 0.1)
    assert len(sent_lines(p)) == 1


def test_no_start_means_m110_after_connect_timeout():
    p = MarlinProtocol(Config(connect_timeout=2.0))
    p.open(0.0)
    p.tick(1.9)
    assert p.take_output() == b""
    p.tick(2.0)
    assert p.take_output() == format_line(0, "M110 N0")


# --------------------------------------------------------------- streaming

def ready(window=None, **cfg):
    p = MarlinProtocol(Config(window=window, **cfg))
    handshake(p)
    p.take_events()
    return p


def test_window_limits_lines_in_flight_and_ok_n_confirms_through_n():
    p = ready(window=4)
    for i in range(10):
        p.send(f"G1 X{i}", i)
    out = sent_lines(p)
    assert [number(x) for x in out] == [2, 3, 4, 5]
    p.receive("ok N4 P10 B1", 0.1)            # 2, 3 and 4 done (a lost ok for 2, 3)
    assert [e.tag for e in p.take_events() if isinstance(e, Confirmed)] == [0, 1, 2]
    assert [number(x) for x in sent_lines(p)] == [6, 7, 8]


def test_resend_resends_from_the_asked_line_without_skipping():
    p = ready(window=4)
    for i in range(8):
        p.send(f"G1 X{i}", i)
    sent_lines(p)                              # N2..N5
    p.receive("ok", 0.01)                      # N2 done
    assert [number(x) for x in sent_lines(p)] == [6]
    p.receive("Error:checksum mismatch, Last Line: 2", 0.02)
    p.receive("Resend: 3", 0.02)
    p.receive("ok", 0.02)                      # the ok that closes the error
    p.tick(0.05)                               # after the wire drained
    out = sent_lines(p)
    assert [number(x) for x in out] == [3]     # line 3 alone until taken
    assert p.resends == 1
    p.receive("Error:Line Number is not Last Line Number+1, Last Line: 2", 0.06)
    p.receive("Resend: 3", 0.06)               # an echo from N4: no second resend
    p.receive("ok", 0.06)
    assert sent_lines(p) == [] and p.resends == 1
    p.receive("ok", 0.07)                      # N3 taken: the window opens again
    assert [number(x) for x in sent_lines(p)] == [4, 5, 6, 7]


def test_rs_dialect_and_unknown_error_text():
    p = ready()
    p.send("G1 X1", 0)
    sent_lines(p)
    p.receive("Error: whatever the firmware says", 0.01)   # wording we do not know
    assert p.state == "ready" and p.errors == 1
    p.receive("rs 2", 0.01)
    p.tick(0.1)
    assert sent_lines(p) == []                 # waiting a moment for the error's ok
    p.tick(0.3)                                # none came: this firmware sends none
    assert [number(x) for x in sent_lines(p)] == [2]


def test_busy_keeps_the_line_waiting_without_timeouts():
    p = ready(response_timeout=1.0)
    p.send("G28", 0)
    sent_lines(p)
    t = 0.0
    for _ in range(20):                        # 10 s of homing
        t += 0.5
        p.receive("echo:busy: processing", t)
        p.tick(t)
        assert p.busy                          # what the time left leaves out of the printer's pace
    assert p.timeouts == 0 and sent_lines(p) == []
    p.receive("ok", t)
    assert p.idle and not p.busy


def test_heating_reports_with_W_are_progress():
    p = ready(response_timeout=1.0)
    p.send("M109 S200", 0)
    sent_lines(p)
    for i in range(1, 30):
        p.receive(f" T:{20 + i:.1f} /200.0 B:20.0 /0.0 @:0 B@:0 W:?", i * 0.5)
        p.tick(i * 0.5)
    assert p.timeouts == 0 and p.state == "ready"
    assert p.temperatures["T"] == (49.0, 200.0)
    assert p.busy                              # heating: busy with one command
    p.receive("ok", 15.0)
    assert not p.busy
    p.receive(" T:200.0 /200.0 B:20.0 /0.0 @:0 B@:0", 16.0)      # an autoreport: not a wait
    assert not p.busy


def test_prusa_heating_reports_without_W_are_progress():
    """Prusa's firmware heats the bed (M190) saying ``T:.. E:0 B:..``, no ``W:``, no ok for
    minutes: with a heating wait unconfirmed, any temperature report is the printer at work (the
    host once gave up after 4 timeouts, blaming the line's length)."""
    p = ready(response_timeout=1.0, window=4)
    p.send("M140 S60", "a")
    p.send("M190 S60", "b")
    p.send("G28", "c")
    assert [number(x) for x in sent_lines(p)] == [2, 3, 4]
    p.receive("ok", 0.01)                     # M140
    t = 0.0
    for _ in range(240):                      # two minutes of heating, a report every 0.5 s
        t += 0.5
        p.receive(f"T:20.1 E:0 B:{min(60.0, 20 + t / 3):.1f}", t)
        p.tick(t)
        assert p.busy
    assert p.timeouts == 0 and p.state == "ready" and sent_lines(p) == []
    assert p.temperatures["B"] == (60.0, None)
    p.receive("ok", t + 0.1)
    p.receive("ok", t + 0.2)
    assert p.idle and not p.busy
    assert [e.tag for e in p.take_events() if isinstance(e, Confirmed)] == ["a", "b", "c"]


def test_heating_reports_count_after_a_probe_behind_a_lost_ok():
    """The ok of the line before the wait was lost: the probe puts that line alone on the wire,
    and the wait's reports still keep the host waiting."""
    p = ready(response_timeout=1.0, window=4)
    p.send("G28", "a")
    p.send("M109 S200", "b")
    sent_lines(p)
    t = 0.0
    for _ in range(3):
        t += 0.9                              # no report for a while: a probe
        p.tick(t)
    p.take_output()
    assert p.timeouts == 1
    for _ in range(60):
        t += 0.5
        p.receive("T:150.0 E:0 W:?" if _ % 2 else "T:150.0 E:0", t)
        p.tick(t)
    assert p.timeouts == 1 and p.state == "ready"


def test_a_silent_heating_wait_is_not_blamed_on_the_line_length():
    p = ready(response_timeout=1.0)
    p.send("M190 S60", "a")
    sent_lines(p)
    t = 0.0
    while p.state != "halted" and t < 60:
        t += 0.25
        p.receive("echo:Bed heating", t)       # no temperatures in it
        p.tick(t)
        p.take_output()
    fatal = [e for e in p.take_events() if isinstance(e, Fatal)]
    assert fatal and fatal[0].kind == "unanswered"
    msg = fatal[0].message
    assert "no ok for line 2 ('M190 S60'), a heating wait" in msg and "receive buffer" not in msg
    assert "--timeout longer than the heating" in msg


def test_lost_ok_recovered_by_probe():
    p = ready(response_timeout=1.0)
    p.send("G1 X1", "a")
    p.send("G1 X2", "b")
    assert [number(x) for x in sent_lines(p)] == [2]
    p.tick(1.0)                               # the ok never came
    assert [number(x) for x in sent_lines(p)] == [2]
    # the printer had run it: it refuses the copy and names the next line
    p.receive("Error:Line Number is not Last Line Number+1, Last Line: 2", 1.1)
    p.receive("Resend: 3", 1.1)
    p.receive("ok", 1.1)
    assert [e.tag for e in p.take_events() if isinstance(e, Confirmed)] == ["a"]
    p.tick(1.2)
    assert [number(x) for x in sent_lines(p)] == [3]


def test_wait_probes_at_once():
    p = ready(response_timeout=100.0)
    p.send("G1 X1", "a")
    sent_lines(p)
    p.receive("wait", 1.0)
    assert [number(x) for x in sent_lines(p)] == [2]


def test_silent_printer_is_lost_within_bounded_time():
    p = ready(response_timeout=1.0)
    p.send("G1 X1", "a")
    sent_lines(p)
    t = 0.0
    while p.state != "halted" and t < 60:
        t += 0.1
        p.tick(t)
        p.take_output()
    fatal = [e for e in p.take_events() if isinstance(e, Fatal)]
    assert fatal and fatal[0].kind == "lost"
    assert t <= (p.config.lost_after + 1) * p.config.response_timeout + 0.2


def test_autoreports_do_not_keep_an_unanswered_line_alive():
    """A printer that reports temperatures (M155) but acknowledges nothing
    ends the session as unanswered within about (lost_after + 1) timeouts."""
    p = ready(response_timeout=1.0)
    p.send("G1 X1", "a")
    sent_lines(p)
    t = 0.0
    while p.state != "halted" and t < 60:
        t += 0.25
        p.receive(" T:20.0 /0.0 B:20.0 /0.0 @:0 B@:0", t)
        p.tick(t)
        p.take_output()
    fatal = [e for e in p.take_events() if isinstance(e, Fatal)]
    assert fatal and fatal[0].kind == "unanswered"
    assert "no ok for line 2 ('G1 X1')" in fatal[0].message
    assert t <= (p.config.lost_after + 1) * p.config.response_timeout + 0.3


def test_a_line_too_long_for_the_firmware_is_never_sent():
    p = ready()
    p.send("M117 " + "A" * 100, "a")
    assert sent_lines(p) == []
    fatal = [e for e in p.take_events() if isinstance(e, Fatal)]
    assert fatal and fatal[0].kind == "too_long" and "MAX_CMD_SIZE" in fatal[0].message


def test_temperatures_from_ok_and_autoreport():
    p = ready()
    p.send("M105", "t")
    sent_lines(p)
    p.receive("ok T:199.5 /200.0 B:59.0 /60.0 @:80 B@:30", 0.1)
    p.receive(" T:200.0 /200.0 B:60.0 /60.0 @:80 B@:30", 1.1)
    temps = [e for e in p.take_events() if isinstance(e, Temperatures)]
    assert temps[0].values["T"] == (199.5, 200.0)
    assert temps[-1].values["B"] == (60.0, 60.0)
    assert p.idle


def test_host_actions():
    p = ready()
    for a in ("pause", "resume", "cancel"):
        p.receive(f"//action:{a}", 0.1)
    p.receive("//action:notification Printing foam", 0.1)
    names = [(e.name, e.args) for e in p.take_events() if isinstance(e, HostAction)]
    assert names == [("pause", ""), ("resume", ""), ("cancel", ""),
                     ("notification", "Printing foam")]


def test_prusa_host_actions_with_a_space():
    """Prusa's firmware writes ``// action:cancel`` (MSG_OCTOPRINT_CANCEL), ``// action:paused``,
    ``// action:resumed``: host actions as much as Marlin's ``//action:`` (a Stop print on its LCD
    once streamed the rest of the file on)."""
    p = ready()
    for line in ("// action:paused", "// action:resumed", "// action:cancel", "// a comment"):
        p.receive(line, 0.1)
    names = [e.name for e in p.take_events() if isinstance(e, HostAction)]
    assert names == ["paused", "resumed", "cancel"]


@pytest.mark.parametrize("closing_ok", [True, False])
def test_a_reset_printer_asked_where_it_stands_lets_the_refusals_ok_pass(closing_ok):
    """A resume asks with ``N2000000000 M105``; a reset Marlin refuses it with ``Resend: 1`` and
    then ``ok`` (flush_and_request_resend).  That ok is no answer to ``N0 M110 N0``: taken for it,
    every ok after it confirmed the line before its own (M115's before its report came: no
    firmware, no capabilities).  A firmware with no ok after a resend request gets the sync line
    all the same."""
    p = MarlinProtocol(Config())
    p.open(0.0, ask_position=True)
    assert sent_lines(p) == [format_line(MarlinProtocol.ASK_N, "M105").decode().strip()]
    p.receive("Error:Line Number is not Last Line Number+1, Last Line: 0", 0.01)
    p.receive("Resend: 1", 0.01)
    assert sent_lines(p) == []                 # not yet: the refusal's ok comes first
    if closing_ok:
        p.receive("ok", 0.011)
    p.tick(0.1)
    assert sent_lines(p) == [format_line(0, "M110 N0").decode().strip()]
    p.receive("ok", 0.11)
    assert sent_lines(p) == [format_line(1, "M115").decode().strip()]
    p.receive("FIRMWARE_NAME:Marlin 2.1.2 MACHINE_TYPE:Foamer", 0.12)
    p.receive("Cap:AUTOREPORT_TEMP:1", 0.12)
    p.receive("ok", 0.12)
    connected = [e for e in p.take_events() if isinstance(e, Connected)]
    assert len(connected) == 1 and connected[0].firmware["FIRMWARE_NAME"] == "Marlin 2.1.2"
    assert connected[0].capabilities == {"AUTOREPORT_TEMP": True}
    assert sent_lines(p) == [format_line(2, "M155 S2").decode().strip()]


def test_firmware_and_capabilities_that_follow_m115s_ok_are_read():
    """A firmware that acknowledges a command before its output (OctoPrint's
    okBeforeCommandOutput) sends M115's report after its ok: the host waits for it
    (``output_grace`` after each of its lines) before it is ready, so the firmware, the
    capabilities and ``M155`` are not lost."""
    p = MarlinProtocol(Config())
    p.open(0.0)
    p.receive("start", 0.0)
    p.receive("ok", 0.01)
    sent_lines(p)
    p.receive("ok", 0.02)                      # M115's, before its report
    p.tick(0.1)
    assert not any(isinstance(e, Connected) for e in p.take_events()) and sent_lines(p) == []
    p.receive("FIRMWARE_NAME:Marlin 2.1.2 MACHINE_TYPE:Foamer", 0.15)
    p.receive("Cap:AUTOREPORT_TEMP:1", 0.3)
    p.tick(0.45)
    assert p.state == "identifying"
    assert p.next_deadline(0.45) == pytest.approx(0.5)
    p.tick(0.5)
    connected = [e for e in p.take_events() if isinstance(e, Connected)]
    assert len(connected) == 1 and connected[0].firmware["MACHINE_TYPE"] == "Foamer"
    assert connected[0].capabilities == {"AUTOREPORT_TEMP": True}
    assert sent_lines(p) == [format_line(2, "M155 S2").decode().strip()]


LOCKED = "echo:Printer locked! (Unlock with M511 or LCD)"


def test_a_locked_printer_ends_the_session_at_the_first_line_it_refuses():
    """Marlin's PASSWORD_FEATURE answers every command but M511 with ``Printer locked!`` and an
    ok: the handshake's M115 refused, the session still connects (``printer send "M511 P..."``
    must get through); a line refused after it ends the session halted, naming M511 and the LCD,
    and its ok confirms nothing (a job once streamed the whole file and said ``done``)."""
    p = MarlinProtocol(Config(autoreport_interval=0))
    p.open(0.0)
    p.receive("start", 0.0)
    p.receive("ok", 0.01)
    p.receive(LOCKED, 0.02)                    # M115
    p.receive("ok", 0.02)
    p.tick(0.3)
    ev = p.take_events()
    assert [e for e in ev if isinstance(e, Notice) and e.kind == "locked"]
    assert [e for e in ev if isinstance(e, Connected)] and not [e for e in ev if isinstance(e, Fatal)]
    p.send("G1 X0", 0)
    sent_lines(p)
    p.receive(LOCKED, 0.4)
    p.receive("ok", 0.4)
    ev = p.take_events()
    fatal = [e for e in ev if isinstance(e, Fatal)]
    assert [f.kind for f in fatal] == ["halted"] and "M511" in fatal[0].message
    assert "LCD" in fatal[0].message and p.confirmed_tag is None
    assert not [e for e in ev if isinstance(e, Confirmed)]


def test_a_resent_lines_timeout_says_how_long_it_waited():
    """A resent line is given ``resend_timeout``, not ``response_timeout``: the note says so."""
    p = ready(response_timeout=5.0, resend_timeout=1.0)
    p.send("G1 X0", 0)
    sent_lines(p)
    p.receive("Error:checksum mismatch, Last Line: 1", 0.1)
    p.receive("Resend: 2", 0.1)
    p.receive("ok", 0.1)
    p.tick(0.2)
    assert [number(x) for x in sent_lines(p)] == [2]
    p.take_events()
    p.tick(1.3)
    notes = [e.message for e in p.take_events() if isinstance(e, Notice) and e.kind == "timeout"]
    assert notes == ["no ok for 1 s: asking the printer where it stands"]


def test_start_mid_job_and_halt_are_fatal():
    p = ready()
    p.send("G1 X1", 0)
    sent_lines(p)
    p.receive("start", 0.5)
    f = [e for e in p.take_events() if isinstance(e, Fatal)]
    assert f[0].kind == "reset" and p.state == "halted"
    p.send("G1 X2", 1)
    assert sent_lines(p) == []
    q = ready()
    q.receive("Error:Printer halted. kill() called!", 0.1)
    assert [e.kind for e in q.take_events() if isinstance(e, Fatal)] == ["halted"]


STOPPED = ("Printer stopped due to errors. Fix the error and use M999 to restart. "
           "(Temperature is reset. Set it after restarting)")


@pytest.mark.parametrize("line, stopped", [
    ("Error:" + STOPPED, True),                               # Marlin's stop()
    (STOPPED, True),                                          # Marlin 2, on each refused move
    ("echo:" + STOPPED, True),
    ("Error:Printer halted. kill() called!", True),
    ("!! Printer halted", True),
    ("Error:Thermal Runaway, system stopped! Heater_ID: 0", True),
    ("Error:MAXTEMP triggered, system stopped! Heater_ID: bed", True),
    ("Error:MINTEMP triggered, system stopped! Heater_ID: 0", True),
    ("Error:Heating failed, system stopped! Heater_ID: 0", True),
    ("Error: Extruder switched off. MAXTEMP triggered !", True),    # Marlin 1.0
    ("Error:Heater switched off. Temperature difference between temp sensors is too high !", True),
    ("Error:checksum mismatch, Last Line: 12", False),
    ("Error:Line Number is not Last Line Number+1, Last Line: 12", False),
    ("Error:No Checksum with line number, Last Line: 12", False),
    ("Error:No Line Number with checksum, Last Line: 12", False),
    ('echo:Unknown command: "G999"', False),
    ("Error: whatever the firmware says", False),
    ("echo: cold extrusion prevented", False),
    (" T:20.00 /0.00 B:20.00 /0.00 @:0 B@:0", False),
])
def test_which_lines_say_the_printer_stopped(line, stopped):
    assert printer_stopped(line) is stopped


@pytest.mark.parametrize("line", ["Error:" + STOPPED, STOPPED,
                                  "Error:MAXTEMP triggered, system stopped! Heater_ID: 0"])
def test_a_stopped_printer_ends_the_session_and_its_oks_confirm_nothing(line):
    """Marlin's Stopped state acknowledges each move it refuses: the session ends halted with the
    firmware's words, and the oks after them confirm no line (a resume must send them again)."""
    p = ready(window=4)
    for i in range(6):
        p.send(f"G1 X{i}", i)
    sent_lines(p)
    p.receive("ok", 0.1)                       # G1 X0 ran
    assert [number(x) for x in sent_lines(p)] == [6]
    p.receive(line, 0.2)
    p.receive("ok", 0.2)                       # G1 X1, refused
    p.receive(STOPPED, 0.3)
    p.receive("ok", 0.3)
    ev = p.take_events()
    fatal = [e for e in ev if isinstance(e, Fatal)]
    assert [f.kind for f in fatal] == ["halted"] and fatal[0].message == f"printer halted: {line}"
    assert [e.tag for e in ev if isinstance(e, Confirmed)] == [0] and p.confirmed_tag == 0
    assert p.state == "halted" and sent_lines(p) == []


def test_line_errors_and_unknown_commands_do_not_end_the_session():
    p = ready()
    p.send("G1 X1", 0)
    sent_lines(p)
    p.receive('echo:Unknown command: "G999"', 0.05)
    p.receive("Error:Probing Failed", 0.05)
    p.receive("ok", 0.1)
    assert p.state == "ready" and p.idle and p.errors == 1
    assert [e.tag for e in p.take_events() if isinstance(e, Confirmed)] == [0]


def test_emergency_stop_goes_out_first_and_unnumbered():
    p = ready(window=4)
    for i in range(10):
        p.send(f"G1 X{i}", i)
    p.emergency_stop()
    out = p.take_output()
    assert out.startswith(b"M112\n")
    assert p.state == "halted" and p.pending == 0


# ------------------------------------------------------- property testing

class TinyMarlin:
    """Marlin's rules, no I/O: line check, bounded buffer, flush on error."""

    def __init__(self, bufsize: int, advanced: bool):
        self.last_n = 0
        self.bufsize = bufsize
        self.advanced = advanced
        self.rx: list[str] = []
        self.queue: list[tuple[int, str]] = []
        self.executed: list[tuple[int, str]] = []
        self.seen: dict[int, str] = {}

    def parse(self) -> list[str]:
        out = []
        while self.rx and len(self.queue) < self.bufsize:
            text = self.rx.pop(0).strip()
            m = re.match(r"N(\d+) (.*)\*(\d+)$", text)
            if not m or checksum(text[:text.rfind("*")]) != int(m.group(3)):
                out += self._error()
                continue
            n, cmd = int(m.group(1)), m.group(2)
            if n in self.seen:
                assert self.seen[n] == cmd, "one line number, two texts"
            self.seen[n] = cmd
            if "M110" in cmd:
                self.last_n = int(re.search(r"M110 N(\d+)", cmd).group(1))
            elif n != self.last_n + 1:
                out += self._error()
                continue
            else:
                self.last_n = n
            self.queue.append((n, cmd))
        return out

    def _error(self) -> list[str]:
        self.rx.clear()
        return [f"Error:bad line, Last Line: {self.last_n}", f"Resend: {self.last_n + 1}", "ok"]

    def execute(self) -> list[str]:
        if not self.queue:
            return []
        n, cmd = self.queue.pop(0)
        self.executed.append((n, cmd))
        out = []
        if cmd == "M115":
            out.append("FIRMWARE_NAME:Tiny MACHINE_TYPE:Model")
            if self.advanced:
                out.append("Cap:ADVANCED_OK:1")
        if self.advanced:
            out.append(f"ok N{n} P4 B{self.bufsize - len(self.queue) - 1}")
        else:
            out.append("ok")
        return out


ACTIONS = st.sampled_from(["deliver", "deliver", "deliver", "corrupt", "drop_line",
                           "parse", "execute", "execute", "respond", "respond",
                           "lose_response", "tick", "tick_long"])


@settings(max_examples=1500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
# The sync line repeated after a timeout, both copies run (Marlin runs an M110 at any number): the
# second ok came after M115 went out and was taken for M115's, then the first line's (never run).
@example(actions=["tick_long", "deliver", "tick_long", "deliver", "execute", "execute", "respond", "deliver",
                  "respond", "drop_line"], advanced=False, bufsize=1, n_lines=1, lose_oks=False)
@given(actions=st.lists(ACTIONS, min_size=0, max_size=400),
       advanced=st.booleans(), bufsize=st.integers(1, 6), n_lines=st.integers(1, 25),
       lose_oks=st.booleans())
def test_any_interleaving_executes_every_line_once_in_order(actions, advanced, bufsize,
                                                            n_lines, lose_oks):
    cfg = Config(connect_timeout=1.0, response_timeout=1.0, resend_timeout=1.0,
                 lost_after=10**6, autoreport_interval=0)
    p = MarlinProtocol(cfg)
    printer = TinyMarlin(bufsize, advanced)
    wire: list[str] = []             # host -> printer, in order
    back: list[str] = []             # printer -> host, in order
    now = 0.0
    p.open(now)
    job = [f"G1 X{i} E{i}" for i in range(n_lines)]
    for i, cmd in enumerate(job):
        p.send(cmd, i)
    confirmed: list[int] = []

    def pump():
        wire.extend(ln for ln in p.take_output().decode().splitlines() if ln)
        for ev in p.take_events():
            if isinstance(ev, Confirmed):
                confirmed.append(ev.tag)
            assert not isinstance(ev, Fatal), ev

    def act(a):
        nonlocal now
        if a == "deliver" and wire:
            printer.rx.append(wire.pop(0))
        elif a == "corrupt" and wire:
            line = wire.pop(0)
            printer.rx.append(line.replace("G1", "G7", 1) if "G1" in line else line[:-1] + "#")
        elif a == "drop_line" and wire:
            wire.pop(0)
        elif a == "parse":
            back.extend(printer.parse())
        elif a == "execute":
            back.extend(printer.parse())
            back.extend(printer.execute())
        elif a == "respond" and back:
            p.receive(back.pop(0), now)
        elif a == "lose_response" and back and (lose_oks or not back[0].startswith("ok")):
            back.pop(0)
        elif a == "tick":
            now += 0.05
            p.tick(now)
        elif a == "tick_long":
            now += 1.5
            p.tick(now)
        pump()

    for a in actions:
        act(a)
        done = [cmd for _, cmd in printer.executed if cmd.startswith("G1")]
        assert done == job[:len(done)], "executed out of order or twice"
    # then a fault-free link until the job is through
    for _ in range(5000):
        if (p.idle and not wire and not back and not printer.rx and not printer.queue
                and p.state == "ready"):
            break
        for a in ("deliver", "execute", "respond", "tick"):
            act(a)
    done = [cmd for _, cmd in printer.executed if cmd.startswith("G1")]
    assert done == job
    assert p.idle
    # each confirmation once, in order, and only for lines the printer ran
    assert confirmed == sorted(set(confirmed))
    assert confirmed[-1] == n_lines - 1


def test_a_line_refused_again_and_again_ends_the_job_but_not_the_session():
    p = ready(max_resends=5)
    p.send("G1 X1", "tag1")
    p.send("G1 X2", "tag2")
    t = 0.0
    fatal = []
    for _ in range(10):
        assert [number(x) for x in sent_lines(p)] == [2]
        t += 0.1
        p.receive("Error:checksum mismatch, Last Line: 1", t)
        p.receive("Resend: 2", t)
        p.receive("ok", t)
        fatal = [e for e in p.take_events() if isinstance(e, Fatal)]
        if fatal:
            break
        t += 1.1                        # the resent line is refused too: no answer for it
        p.tick(t)
    assert fatal and fatal[0].kind == "refused" and "'G1 X1'" in fatal[0].message
    assert fatal[0].tag == "tag1" and p.resends == 5
    # the session still sends (an end sequence), from the refused line's number on
    assert p.state == "ready" and p.hold
    p.discard_pending()
    p.hold = False
    p.send("M104 S0", "end")
    p.tick(t + 1.0)
    assert sent_lines(p) == [format_line(2, "M104 S0").decode().strip()]
    p.receive("ok", t + 1.1)
    assert [e.tag for e in p.take_events() if isinstance(e, Confirmed)] == ["end"] and p.idle


def test_marlin_1_oks_are_counted_not_read_by_number():
    p = MarlinProtocol(Config())
    p.open(0.0)
    p.receive("start", 0.0)
    sent_lines(p)
    p.receive("ok N0 P15 B3", 0.0)
    sent_lines(p)
    p.receive("FIRMWARE_NAME:Marlin 1.1.9 (Github) MACHINE_TYPE:Old", 0.0)
    p.receive("ok N1 P15 B3", 0.0)
    assert p.state == "ready" and p.window == 4
    for i in range(6):
        p.send(f"G1 X{i}", i)
    assert [number(x) for x in sent_lines(p)] == [2, 3, 4, 5]
    p.receive("ok N5 P12 B0", 0.1)          # 1.x: N is the last line read, not the one done
    assert [e.tag for e in p.take_events() if isinstance(e, Confirmed)] == [0]
    assert [number(x) for x in sent_lines(p)] == [6]


def test_the_newest_confirmed_tag_of_a_kind_survives_oks_of_other_tags_in_one_step():
    """A job tags its file's lines ``(ordinal, file line, streamed)`` and a cancel's end sequence
    otherwise; the oks of the last moves, M108 and the first end-sequence lines often come in one
    read.  :attr:`confirmed_tag` is then an end-sequence tag; :meth:`confirmed_tag_where` still
    names the last file line confirmed (a job that took only the newest tag logged an earlier last
    line than the printer ran, and its resume ran the lines between twice)."""
    p = ready(window=4)
    for i in range(8):
        p.send(f"G1 X{i}", (i + 1, 10 + i, i))
    assert [number(x) for x in sent_lines(p)] == [2, 3, 4, 5]
    p.receive("ok N2 P0 B0", 0.1)
    assert [number(x) for x in sent_lines(p)] == [6]
    p.discard_pending()                        # the cancel: M108 past the window, the end sequence
    p.send_now("M108")
    for i, cmd in enumerate(["M104 S0", "M140 S0", "M107"]):
        p.send(cmd, ("end", i))
    assert sent_lines(p) == [format_line(7, "M108").decode().strip()]
    p.receive("ok N3 P0 B0", 0.2)
    p.receive("ok N4 P0 B0", 0.3)
    assert [number(x) for x in sent_lines(p)] == [8]          # M104 S0, behind N5, N6 and M108
    def is_file(t):
        return isinstance(t, tuple) and t[0] != "end"
    assert p.confirmed_tag_where(is_file) == (3, 12, 2)
    for n in (5, 6, 7, 8):                     # one read: the last moves, M108, M104 S0
        p.receive(f"ok N{n} P0 B1", 0.4)
    assert p.confirmed_tag == ("end", 0)
    assert p.confirmed_tag_where(is_file) == (5, 14, 4)
    assert p.confirmed_tag_where(lambda t: t == "nothing") is None


def test_a_resend_takes_back_the_confirmed_tag_of_a_kind_too():
    """Counting oks, a resend of a line already counted as confirmed takes its ok back: the
    newest confirmed tag of a kind is then the one before it."""
    p = ready(window=4)
    for i in range(3):
        p.send(f"G1 X{i}", (i + 1, 10 + i, i))
    p.send("M104 S0", "end")
    sent_lines(p)
    for t in (0.1, 0.2, 0.3):
        p.receive("ok", t)
    assert p.confirmed_tag_where(lambda t: isinstance(t, tuple)) == (3, 12, 2)
    p.receive("Resend: 4", 0.4)                # it lacks N4 (G1 X2): that ok was not its
    assert p.confirmed_tag_where(lambda t: isinstance(t, tuple)) == (2, 11, 1)
    p.receive("ok", 0.5)                       # the error's ok
    p.tick(0.7)
    assert [number(x) for x in sent_lines(p)] == [4]
    p.receive("ok", 0.8)
    p.tick(0.9)
    assert p.confirmed_tag_where(lambda t: isinstance(t, tuple)) == (3, 12, 2)


# ------------------------------------------- a printer whose numbering changed

def test_only_a_line_that_is_start_says_the_printer_restarted():
    assert is_start("start") and is_start("\xfe\x00start") and is_start("  start ")
    assert not is_start("Starting layer 2") and not is_start("start of layer 3")
    p = ready()
    p.send("G1 X1", 0)
    sent_lines(p)
    p.receive("Starting layer 2", 0.1)            # an M118 echo
    assert p.state == "ready" and not [e for e in p.take_events() if isinstance(e, Fatal)]
    p.receive("\xfe\x00start", 0.2)               # a reboot, boot noise in front
    assert [e.kind for e in p.take_events() if isinstance(e, Fatal)] == ["reset"]


@pytest.mark.parametrize("advanced", [True, False])
def test_a_resend_of_a_line_taken_long_ago_is_a_reset_never_a_resend(advanced):
    p = ready(window=4)
    for i in range(200):
        p.send(f"G1 X{i}", i)
    for _ in range(150):                       # the printer takes 150 lines
        p.receive(f"ok N{p.acked_through + 1}" if advanced else "ok", 0.1)
    sent_lines(p)
    p.receive("Error:Line Number is not Last Line Number+1, Last Line: 0", 0.2)
    p.receive("Resend: 1", 0.2)                # the board rebooted, its 'start' lost
    p.receive("ok", 0.2)
    p.tick(0.5)
    assert sent_lines(p) == []                 # line 1 (M115) and on are not sent again
    assert p.state == "ready"                  # once could be a garbled number
    p.receive("Error:Line Number is not Last Line Number+1, Last Line: 0", 0.6)
    p.receive("Resend: 1", 0.6)
    fatal = [e for e in p.take_events() if isinstance(e, Fatal)]
    assert [f.kind for f in fatal] == ["reset"] and "line 1, which it took already" in fatal[0].message
    assert p.take_output() == b"M104 S0\nM140 S0\n"      # heaters off, unnumbered
    assert p.state == "halted"


def test_a_resend_outside_the_history_or_never_sent_ends_within_two_tries():
    for k in (5, 10_000):
        p = ready(window=2, history=50)
        for i in range(300):
            p.send(f"G1 X{i}", i)
            p.receive(f"ok N{p.acked_through + 1}", 0.1)
        sent_lines(p)
        for t in range(2):
            p.receive(f"Resend: {k}", 0.2 + t)
            p.tick(0.3 + t)
            assert not [x for x in sent_lines(p) if x.startswith("N")]   # nothing resent
        assert [e.kind for e in p.take_events() if isinstance(e, Fatal)] == ["reset"]


def test_renumbers_is_marlins_strstr():
    assert renumbers("M110 N5") and renumbers("M117 type M110 N1 to reset")
    assert not renumbers("M117 hello") and not renumbers("G1 X110")


def test_busy_says_why():
    p = ready()
    p.send("M0", 0)
    sent_lines(p)
    p.receive("echo:busy: paused for user", 0.1)
    assert p.busy and p.busy_why == "paused for user"
    p.receive("busy: processing", 0.2)
    assert p.busy_why == "processing"
