"""The ``print`` and ``printer`` commands, through ``printer.cli.main`` and
through ``add_commands`` on a parent parser as ``slicer.cli`` uses it."""

from __future__ import annotations

import argparse
import json
import os
import sqlite3
import threading
import time

import pytest
from gcode_samples import BGCODE
from marlin_emulator import Dialect, EmulatorProcess, Faults
from test_printer_stream import job_moves, run_job, write_job

from printer import cli
from printer.joblog import JobLog
from slicer.durations import format_duration


@pytest.mark.parametrize("name, message", [("pipe", "is not a regular file (a pipe or a device)"),
                                           ("folder", "is a folder, not a G-code file"),
                                           ("missing.gcode", "G-code file not found")])
def test_a_file_to_print_that_is_no_file_says_what_it_is(tmp_path, capsys, name, message):
    """A named pipe (or /dev/stdin), a folder or a missing path as the file to print: one line that says
    which (a pipe was 'not found'), exit 2, before the port is opened."""
    path = tmp_path / name
    if name == "pipe":
        os.mkfifo(path)
    elif name == "folder":
        path.mkdir()
    assert cli.main(["print", str(path), "--port", str(tmp_path / "no-port"), "--db", str(tmp_path / "j.sqlite")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0] and not (tmp_path / "j.sqlite").exists()


def test_reading_a_job_log_that_is_not_there_creates_nothing(tmp_path, capsys):
    """printer jobs and printer job only read the log: where there is none, they say so (no job: exit 2,
    one line) and leave no database or folder behind (they once made both)."""
    db = tmp_path / "not" / "yet" / "jobs.sqlite"
    assert cli.main(["printer", "jobs", "--db", str(db)]) == 0
    assert f"no print jobs yet (no job log at {db})" in capsys.readouterr().out
    assert cli.main(["printer", "jobs", "--db", str(db), "--json"]) == 0 and capsys.readouterr().out == ""
    assert cli.main(["printer", "job", "3", "--db", str(db)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no print job 3: no print jobs yet" in err[0]
    assert list(tmp_path.iterdir()) == []


def test_print_streams_a_job_and_logs_it(tmp_path, capsys):
    gcode = tmp_path / "job.gcode"
    moves = write_job(gcode, 500, heat=False)
    db = tmp_path / "db.sqlite"
    with EmulatorProcess(baud=250_000) as emu:
        rc = cli.main(["print", str(gcode), "--port", emu.port, "--baud", "250000",
                       "--db", str(db), "--no-progress", "--connect-timeout", "1"])
        res = emu.stop()
    assert rc == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["outcome"] == "done" and out["confirmed"] == 500 + 5 + 1 + 2
    assert job_moves(res["executed"], moves) == moves
    assert cli.main(["printer", "jobs", "--db", str(db)]) == 0
    listing = capsys.readouterr().out
    assert "done" in listing and "job.gcode" in listing and "508/508" in listing
    assert cli.main(["printer", "job", str(out["job"]), "--db", str(db)]) == 0
    shown = capsys.readouterr().out
    assert "outcome: done" in shown
    assert cli.main(["printer", "job", str(out["job"]), "--db", str(db), "--json"]) == 0
    row = json.loads(capsys.readouterr().out)
    assert row["outcome"] == "done" and row["ended_at"] >= row["started_at"]
    when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(row["started_at"]))
    assert f"\nstarted_at: {when}\n" in shown           # local time, not epoch seconds
    assert f"\nduration: {format_duration(row['ended_at'] - row['started_at'])}\n" in shown


def test_print_warns_of_a_part_sliced_without_the_support_it_needs(tmp_path, capsys):
    """A file whose foamslicer header says its part needs support it was not given: the print
    command says so before it streams, then prints it all the same."""
    gcode = tmp_path / "tee.gcode"
    write_job(gcode, 20, heat=False)
    gcode.write_text("; foamslicer: needs_support = 1 layer from z 10.20 mm, 196 mm2\n" + gcode.read_text())
    with EmulatorProcess(baud=250_000) as emu:
        rc = cli.main(["print", str(gcode), "--port", emu.port, "--baud", "250000",
                       "--db", str(tmp_path / "db.sqlite"), "--no-progress", "--connect-timeout", "1"])
        emu.stop()
    err = capsys.readouterr().err
    assert rc == 0
    assert (f"warning: {gcode}: its part needs support in 1 layer from z 10.20 mm, 196 mm2, and foamslicer "
            "printed none there") in err


def test_send_prints_the_answer(capsys):
    with EmulatorProcess(baud=250_000) as emu:
        rc = cli.main(["printer", "send", "M105", "M115", "--port", emu.port, "--baud", "250000",
                       "--connect-timeout", "1"])
    out = capsys.readouterr().out
    assert rc == 0
    assert "ok T:20.00 /0.00 B:20.00 /0.00" in out and "FIRMWARE_NAME:Marlin" in out
    # The answer to the first command comes first: not the ok of the host's own M155 (once the first line).
    assert out.splitlines()[0].startswith("ok T:"), out


def test_ports_lists_without_failing(capsys):
    assert cli.main(["printer", "ports"]) == 0
    assert capsys.readouterr().out.strip() != ""


@pytest.mark.parametrize("argv, message", [
    (["print", "{tmp}/missing.gcode", "--port", "/dev/null"], "G-code file not found"),
    (["print", "{gcode}", "--port", "{tmp}/no-such-tty"], "cannot open port"),
    (["print", "{bgcode}", "--port", "{tmp}/no-such-tty"], "binary G-code (.bgcode)"),   # before the port
    (["print", "{tmp}/random.gcode", "--port", "{tmp}/no-such-tty"], "binary data"),
    (["print", "{tmp}/comments.gcode", "--port", "{tmp}/no-such-tty"], "no G-code commands in it"),
    (["print", "{gcode}"], "no printer port given"),
    (["print", "--resume", "7", "--port", "/dev/null"], "no print job 7"),
    (["printer", "job", "3"], "no print job 3"),
    (["print", "--port", "/dev/null"], "no G-code file given"),
])
def test_user_mistakes_exit_2_with_one_line(tmp_path, capsys, argv, message):
    gcode = tmp_path / "ok.gcode"
    gcode.write_text("G28\n")
    bgcode = tmp_path / "part.bgcode"
    bgcode.write_bytes(BGCODE)
    (tmp_path / "random.gcode").write_bytes(bytes(range(256)) * 40)
    (tmp_path / "comments.gcode").write_text("; sliced by hand\n\n;LAYER:0\n")
    argv = [a.format(tmp=tmp_path, gcode=gcode, bgcode=bgcode) for a in argv] + ["--db", str(tmp_path / "d.sqlite")]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0] and "Traceback" not in err[0]
    if "missing" in argv[1]:
        assert not (tmp_path / "d.sqlite").exists()     # nothing written for a bad file


def test_a_port_in_use_is_refused_and_the_running_print_is_untouched(tmp_path, capsys):
    """A second ``print`` (or ``printer send``) on the port of a running job: one
    line naming the port, exit 2, no job row, and the running job's lines each
    run once."""
    gcode = tmp_path / "job.gcode"
    moves = write_job(gcode, 300, heat=False)
    other = tmp_path / "other.gcode"
    other.write_text("G28\nG1 X7 Y7 E1\n")
    db = tmp_path / "db.sqlite"
    with EmulatorProcess(baud=250_000, move_time_scale=0.02) as emu:
        first = []
        t = threading.Thread(target=lambda: first.append(run_job(tmp_path, emu, gcode)), daemon=True)
        t.start()
        for _ in range(200):                     # until the first job streams
            time.sleep(0.02)
            try:                                 # (the file may be there before its tables)
                if db.exists() and sqlite3.connect(db).execute(
                        "SELECT max(lines_confirmed) FROM print_jobs").fetchone()[0]:
                    break
            except sqlite3.OperationalError:
                continue
        rc = cli.main(["print", str(other), "--port", emu.port, "--baud", "250000", "--db", str(db),
                       "--no-progress", "--connect-timeout", "0.5"])
        err = capsys.readouterr().err.strip().splitlines()
        rc_send = cli.main(["printer", "send", "M105", "--port", emu.port, "--connect-timeout", "0.5"])
        err_send = capsys.readouterr().err.strip().splitlines()
        t.join(60)
        res = emu.stop()
    assert rc == 2 and len(err) == 1 and f"port {emu.port} is in use by another program" in err[0]
    assert rc_send == 2 and len(err_send) == 1 and "in use by another program" in err_send[0]
    result, _ = first[0]
    assert result.outcome == "done"
    assert job_moves(res["executed"], moves) == moves and "G1 X7 Y7 E1" not in res["executed"]
    assert sqlite3.connect(db).execute("SELECT count(*) FROM print_jobs").fetchone()[0] == 1


@pytest.mark.parametrize("option", [["--timeout", "nan"], ["--timeout", "inf"],
                                    ["--connect-timeout", "nan"], ["--connect-timeout", "inf"]])
@pytest.mark.parametrize("command", [["print", "a.gcode"], ["printer", "send", "M105"]])
def test_nan_and_inf_timeouts_are_refused(capsys, command, option):
    with pytest.raises(SystemExit) as e:
        cli.main(command + ["--port", "/dev/null"] + option)
    assert e.value.code == 2 and "is not a finite number" in capsys.readouterr().err


@pytest.mark.parametrize("command", [["print", "{gcode}", "--db", "{tmp}/d.sqlite"],
                                     ["printer", "send", "M105"]])
def test_a_baud_rate_the_port_cannot_take_is_one_line(tmp_path, capsys, command):
    gcode = tmp_path / "ok.gcode"
    gcode.write_text("G28\n")
    with EmulatorProcess(baud=250_000) as emu:
        argv = [a.format(tmp=tmp_path, gcode=gcode) for a in command]
        rc = cli.main(argv + ["--port", emu.port, "--baud", "3000000000"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "bad baud rate 3000000000" in err[0]


def test_a_command_too_long_for_marlin_is_refused_before_streaming(tmp_path, capsys):
    """Marlin keeps MAX_CMD_SIZE - 1 = 95 characters of a line, number and checksum
    included: a longer command is named by its file line before the port opens."""
    gcode = tmp_path / "job.gcode"
    gcode.write_text("G28\nG1 X1\nM117 " + "A" * 85 + " ; a long message\nG1 X2\n")
    db = tmp_path / "db.sqlite"
    with EmulatorProcess(baud=250_000) as emu:
        rc = cli.main(["print", str(gcode), "--port", emu.port, "--baud", "250000", "--db", str(db),
                       "--no-progress", "--connect-timeout", "0.5"])
        err = capsys.readouterr().err.strip().splitlines()
        rc_send = cli.main(["printer", "send", "M117 " + "A" * 90, "--port", emu.port])
        err_send = capsys.readouterr().err.strip().splitlines()
        res = emu.stop()
    assert rc == 2 and len(err) == 1
    assert f"{gcode} line 3:" in err[0] and "90 characters" in err[0] and "MAX_CMD_SIZE 96" in err[0]
    assert rc_send == 2 and len(err_send) == 1 and "command 1:" in err_send[0]
    assert res["executed"] == [] and res["stats"]["bytes_in"] == 0
    assert sqlite3.connect(db).execute("SELECT count(*) FROM print_jobs").fetchone()[0] == 0


def test_bad_option_values_are_refused_by_the_parser(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["print", "a.gcode", "--port", "/dev/null", "--baud", "fast"])
    assert e.value.code == 2
    with pytest.raises(SystemExit):
        cli.main(["print", "a.gcode", "--resume-home", "z"])


def test_add_commands_on_a_parent_parser(tmp_path):
    parser = argparse.ArgumentParser(prog="foamslicer")
    sub = parser.add_subparsers(dest="command")
    sub.add_parser("slice")
    cli.add_commands(sub)
    a = parser.parse_args(["print", "x.gcode", "--port", "/dev/ttyACM0", "--baud", "250000"])
    assert a.func is cli.cmd_print and a.baud == 250000 and a.file == "x.gcode"
    for leaf, func in (("ports", cli.cmd_ports), ("jobs", cli.cmd_jobs)):
        assert parser.parse_args(["printer", leaf]).func is func
    assert parser.parse_args(["printer", "send", "M105", "--port", "p"]).func is cli.cmd_send
    a = parser.parse_args(["printer", "job", "4"])
    assert a.func is cli.cmd_job and a.id == 4


def test_resume_from_the_cli_after_a_reset(tmp_path, capsys):
    gcode = tmp_path / "job.gcode"
    moves = write_job(gcode, 1500, heat=False)
    db = str(tmp_path / "db.sqlite")
    with EmulatorProcess(baud=500_000, faults=Faults(reset_at=700)) as emu:
        rc = cli.main(["print", str(gcode), "--port", emu.port, "--baud", "500000", "--db", db,
                       "--no-progress", "--connect-timeout", "0.5"])
        first = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert rc == 1 and first["outcome"] == "reset"
        rc = cli.main(["print", "--resume", str(first["job"]), "--db", db, "--no-progress",
                       "--connect-timeout", "0.5", "--resume-home", "none"])
        res = emu.stop()
    assert rc == 0
    assert job_moves(res["executed"], moves) == moves


def test_progress_line_shows_percent_layer_eta_and_temperatures():
    import io

    from printer.job import Progress
    p = Progress(job_id=1, state="printing", confirmed=250, total=1000, file_line=300,
                 layer=3, layers=12, elapsed_s=60, eta_s=3725, resends=2,
                 temperatures={"T": (199.6, 200.0), "B": (60.2, 60.0)})
    out = io.StringIO()
    cli._render(p, out)
    text = out.getvalue()
    assert text.startswith("\r[######..................]  25.0% 250/1000 layer 3/12 ETA 1h02m")
    assert "B:60/60" in text and "T:200/200" in text and text.rstrip().endswith("printing")


def test_socket_url_port(tmp_path, capsys):
    """``socket://host:port`` (a serial-to-network bridge) works like a tty."""
    import os
    import select
    import socket
    import threading
    import tty
    with EmulatorProcess(baud=250_000) as emu:
        server = socket.socket()
        server.bind(("127.0.0.1", 0))
        server.listen(1)
        tty_fd = os.open(emu.port, os.O_RDWR | os.O_NOCTTY)
        tty.setraw(tty_fd)
        stop = threading.Event()

        def bridge():
            conn, _ = server.accept()
            with conn:
                while not stop.is_set():
                    r, _, _ = select.select([conn, tty_fd], [], [], 0.05)
                    if conn in r:
                        data = conn.recv(4096)
                        if not data:
                            return
                        os.write(tty_fd, data)
                    if tty_fd in r:
                        conn.sendall(os.read(tty_fd, 4096))

        t = threading.Thread(target=bridge, daemon=True)
        t.start()
        try:
            rc = cli.main(["printer", "send", "M105", "--port",
                           f"socket://127.0.0.1:{server.getsockname()[1]}",
                           "--connect-timeout", "0.5"])
        finally:
            stop.set()
            t.join(2)
            os.close(tty_fd)
            server.close()
    assert rc == 0 and "ok T:20.00" in capsys.readouterr().out


def _print(gcode, emu, db, *more):
    rc = cli.main(["print", str(gcode), "--port", emu.port, "--baud", str(emu.emu.baud), "--db", str(db),
                   "--no-progress", "--connect-timeout", "0.5", *more])
    return rc


def test_prusa_style_bed_heating_is_the_printer_at_work(tmp_path, capsys):
    """Prusa's firmware heats the bed (M190) reporting ``T:.. E:0 B:..``, no ``W:``, and no ok until
    it is warm: neither ``print`` nor ``printer send "M190 S60"`` gives up on it (both failed
    after 4 x --timeout, blaming the line's length: an MK3 failed every cold start)."""
    gcode = tmp_path / "heat.gcode"
    moves = [f"G1 X{i}.5 Y{i % 7}.5 E{i * 0.01:.2f}" for i in range(20)]
    gcode.write_text("M140 S60\nM104 S60\nM190 S60\nM109 S60\nG28\nG92 E0\n" + "\n".join(moves) + "\n")
    db = tmp_path / "db.sqlite"
    # 40 degrees at 15 a second: 2.7 s of heating, against --timeout 0.3 (lost after about 1.2 s)
    with EmulatorProcess(baud=250_000, heat_report="prusa", heat_rate=15.0, report_interval=0.1) as emu:
        rc = _print(gcode, emu, db, "--timeout", "0.3")
        out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        rc_send = cli.main(["printer", "send", "M140 S80", "M190 S80", "--port", emu.port, "--baud", "250000",
                            "--connect-timeout", "0.5", "--timeout", "0.3", "--no-reset"])
        sent = capsys.readouterr()
        res = emu.stop()
    assert rc == 0 and out["outcome"] == "done", out
    assert job_moves(res["executed"], moves) == moves
    assert rc_send == 0, sent.err
    assert "E:0 B:" in sent.out and sent.out.strip().splitlines()[-1].startswith("ok")
    assert res["executed"][-1] == "M190 S80"


def test_a_printer_in_its_stopped_state_ends_the_job_halted(tmp_path, capsys):
    """Marlin's Stopped state (``Error:Printer stopped due to errors...``) acknowledges every move
    and runs none: the job ends halted with the firmware's words, exit 1, and the log's lines are
    the ones the printer ran (the job once ended ``done``, 78 moves of 100 refused)."""
    gcode = tmp_path / "job.gcode"
    moves = write_job(gcode, 100, heat=False)
    db = tmp_path / "db.sqlite"
    with EmulatorProcess(baud=250_000, faults=Faults(stop_at=30)) as emu:
        rc = _print(gcode, emu, db)
        out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        res = emu.stop()
    assert rc == 1 and out["outcome"] == "halted"
    assert out["message"].startswith("printer halted: Error:Printer stopped due to errors. Fix the error "
                                     "and use M999 to restart.")
    ran = job_moves(res["executed"], moves)
    assert ran == moves[:len(ran)] and len(ran) < len(moves)
    row = JobLog(db).get(out["job"])
    assert row["outcome"] == "halted" and row["lines_confirmed"] == out["confirmed"] < row["lines_total"]
    # the log confirmed what ran, no more: the moves refused (and acknowledged) are not
    from printer.gcodeinfo import iter_commands
    assert res["executed"][:3] == ["M110 N0", "M115", "M155 S2"] and res["refused"]
    assert res["executed"][3:] == [c for _, c in iter_commands(str(gcode))][:out["confirmed"]]


def test_a_firmware_that_answers_after_its_ok_is_read_by_print_and_send(tmp_path, capsys):
    """M115's report after its ok (OctoPrint's okBeforeCommandOutput): ``print`` connected to an
    "unknown machine" without capabilities (no ``M155``), and ``printer send M105 M115`` printed the
    handshake's report as M105's answer and never showed its own M115's."""
    gcode = tmp_path / "job.gcode"
    moves = write_job(gcode, 50, heat=False)
    db = tmp_path / "db.sqlite"
    with EmulatorProcess(baud=250_000, dialect=Dialect(ok_before_output=True)) as emu:
        rc = _print(gcode, emu, db)
        printed = capsys.readouterr()
        rc_send = cli.main(["printer", "send", "M105", "M115", "--port", emu.port, "--baud", "250000",
                            "--connect-timeout", "0.5", "--no-reset"])
        sent = capsys.readouterr()
        res = emu.stop()
    assert rc == 0 and "connected to Marlin 2.1.2.1 (emulator) (Emulated Foam Printer)" in printed.err
    row = JobLog(db).get(json.loads(printed.out.strip().splitlines()[-1])["job"])
    assert row["firmware"] == "Marlin 2.1.2.1 (emulator)" and '"AUTOREPORT_TEMP": true' in row["capabilities"]
    assert res["executed"][:3] == ["M110 N0", "M115", "M155 S2"]
    assert job_moves(res["executed"], moves) == moves
    assert rc_send == 0, sent.err
    lines = sent.out.splitlines()
    assert lines[0].startswith("ok T:"), lines           # not the handshake's report
    assert sum("FIRMWARE_NAME:Marlin" in ln for ln in lines) == 1 and lines[-1] == "Cap:PROMPT_SUPPORT:0"


def test_a_locked_printer_fails_the_job_and_send_can_unlock_it(tmp_path, capsys):
    """Marlin's PASSWORD_FEATURE answers every command but M511 ``echo:Printer locked! (Unlock
    with M511 or LCD)`` and an ok: the job ran none of the file, yet ended ``done``, exit 0.  It
    ends halted, naming M511 and the LCD; ``printer send "M511 P<password>"`` unlocks it."""
    gcode = tmp_path / "job.gcode"
    write_job(gcode, 50, heat=False)
    db = tmp_path / "db.sqlite"
    with EmulatorProcess(baud=250_000, password=1234) as emu:
        rc = _print(gcode, emu, db)
        out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        send = ["--port", emu.port, "--baud", "250000", "--connect-timeout", "0.5", "--no-reset"]
        rc_locked = cli.main(["printer", "send", "M105", *send])
        locked = capsys.readouterr()
        rc_unlock = cli.main(["printer", "send", "M511 P1234", "M105", *send])
        unlocked = capsys.readouterr()
        res = emu.stop()
    assert rc == 1 and out["outcome"] == "halted" and out["confirmed"] == 0, out
    assert "the printer is locked" in out["message"] and "M511" in out["message"] and "LCD" in out["message"]
    assert rc_locked == 1 and "M511" in locked.err
    assert rc_unlock == 0, unlocked.err
    assert "ok T:20.00" in unlocked.out and res["executed"] == ["M511 P1234", "M105"]


def test_send_cleans_its_commands_as_print_does(capsys):
    """``printer send "M105 ; read temps"``: Marlin reads a comment to the end of the line, the
    checksum with it, and refused the line 25 times (blaming the cable): the comment never goes out."""
    with EmulatorProcess(baud=250_000, strip_comments=True) as emu:
        rc = cli.main(["printer", "send", "M105 ; read temps", "  N7 M115*99 ", "--port", emu.port,
                       "--baud", "250000", "--connect-timeout", "0.5", "--timeout", "0.5"])
        captured = capsys.readouterr()
        res = emu.stop()
    assert rc == 0, captured.err
    assert "ok T:20.00" in captured.out and "FIRMWARE_NAME" in captured.out
    assert res["executed"][-2:] == ["M105", "M115"] and res["stats"]["line_errors"] == 0


@pytest.mark.parametrize("commands, message", [
    ([""], "nothing to send: '' is blank or only a comment"),
    (["   "], "nothing to send"),
    (["; only a comment"], "nothing to send"),
    (["M105", ""], "nothing to send: command 2 ('') is blank or only a comment"),
])
def test_send_with_nothing_to_send_is_one_line(capsys, commands, message):
    with EmulatorProcess(baud=250_000) as emu:
        rc = cli.main(["printer", "send", *commands, "--port", emu.port, "--connect-timeout", "0.5"])
        res = emu.stop()
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and message in err[0], err
    assert res["stats"]["bytes_in"] == 0                    # the port was never written


@pytest.mark.parametrize("command", ["M110 N5", "m110", "M0110 N9 ; renumber", "M117 type M110 N1"])
def test_send_refuses_a_renumbering_M110(capsys, command):
    """``printer send "M110 N5"``: the printer would expect N6 next while the host sends its own
    numbers, and refuse every later line; refused before the port is written."""
    with EmulatorProcess(baud=250_000) as emu:
        rc = cli.main(["printer", "send", "M105", command, "--port", emu.port,
                       "--connect-timeout", "0.5"])
        res = emu.stop()
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "command 2" in err[0] and "M110" in err[0], err
    assert res["stats"]["bytes_in"] == 0


def test_send_counts_a_commands_bytes_against_the_buffer(capsys):
    """``M117`` with 45 ``ü``: 50 characters, 95 bytes on the wire, more than the 88 a command of
    ``printer send`` can hold: one line before the port opens, not a failure on the printer."""
    with EmulatorProcess(baud=250_000) as emu:
        rc = cli.main(["printer", "send", "M117 " + "ü" * 45, "--port", emu.port, "--connect-timeout", "0.5"])
        err = capsys.readouterr().err.strip().splitlines()
        ok = cli.main(["printer", "send", "M117 " + "ü" * 41, "--port", emu.port, "--baud", "250000",
                       "--connect-timeout", "0.5"])
        res = emu.stop()
    assert rc == 2 and len(err) == 1 and "command 1:" in err[0] and "95 bytes" in err[0], err
    assert "MAX_CMD_SIZE 96" in err[0]
    # 87 bytes fit, and go out as UTF-8 (the emulator reads bytes as Latin-1)
    assert ok == 0 and res["executed"][-1] == ("M117 " + "ü" * 41).encode().decode("latin-1")


def test_a_byte_order_mark_never_reaches_the_printer(tmp_path, capsys):
    """A file saved by Notepad starts with a UTF-8 BOM: the header behind it is read, the first
    command goes out without it, and the hash is the file's."""
    import hashlib

    gcode = tmp_path / "bom.gcode"
    data = b"\xef\xbb\xbf; foamslicer: foam = cone\nG28\nG1 X1 Y1\n"
    gcode.write_bytes(data)
    bare = tmp_path / "bare.gcode"
    bare.write_bytes(b"\xef\xbb\xbfG28\nG1 X2 Y2\n")
    db = tmp_path / "db.sqlite"
    with EmulatorProcess(baud=250_000) as emu:
        rcs = [_print(gcode, emu, db), _print(bare, emu, db)]
        res = emu.stop()
    jobs = [json.loads(line)["job"] for line in capsys.readouterr().out.strip().splitlines()]
    assert rcs == [0, 0]
    assert [c for c in res["executed"] if c.startswith("G")] == ["G28", "G1 X1 Y1", "G28", "G1 X2 Y2"]
    with JobLog(db) as log:
        row = log.get(jobs[0])
    assert json.loads(row["foam"]) == {"foam": "cone"}
    assert row["file_sha256"] == hashlib.sha256(data).hexdigest()


def test_a_crlf_file_logs_its_own_hash_and_resumes(tmp_path, capsys):
    """The log holds the file's SHA-256 (``sha256sum``'s), CRLF line endings included, and the
    resume's check that the file is the same agrees with it."""
    import hashlib

    gcode = tmp_path / "crlf.gcode"
    moves = write_job(gcode, 300, heat=False)
    data = gcode.read_bytes().replace(b"\n", b"\r\n")
    gcode.write_bytes(data)
    db = str(tmp_path / "db.sqlite")
    with EmulatorProcess(baud=500_000, faults=Faults(reset_at=150)) as emu:
        rc = _print(gcode, emu, db)
        first = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert rc == 1 and first["outcome"] == "reset"
        rc = cli.main(["print", "--resume", str(first["job"]), "--db", db, "--no-progress",
                       "--connect-timeout", "0.5", "--resume-home", "none"])
        second = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        res = emu.stop()
    assert rc == 0 and second["outcome"] == "done"
    assert job_moves(res["executed"], moves) == moves
    with JobLog(db) as log:
        assert {log.get(j)["file_sha256"] for j in (first["job"], second["job"])} == {
            hashlib.sha256(data).hexdigest()}


def test_a_file_with_a_number_no_printer_takes_is_refused_before_the_port(tmp_path, capsys):
    """``foamslicer print`` of a damaged file (``X1e30``): one line naming the file and its line
    there (the time estimate's reader once named a line of its own count, without the file), exit 2,
    before any port is opened."""
    gcode = tmp_path / "damaged.gcode"
    gcode.write_text("G28\nG1 X10 Y10 F3000\nG1 X1e30 Y100\nG1 X20 E1\n")
    rc = cli.main(["print", str(gcode), "--port", str(tmp_path / "no-such-port"), "--db", str(tmp_path / "d.sqlite")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1, err
    assert f"{gcode}, line 3: 'G1 X1e30 Y100': X 1e+30 mm is beyond any printer" in err[0]


def _refused(capsys, *argv):
    """Run through the foamslicer CLI (slicer.cli.main, as the console script does): rc, stdout, stderr."""
    from slicer.cli import main

    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def test_print_and_printer_refuse_bad_arguments_in_one_line_and_create_no_database(tmp_path, capsys):
    """An id above 2^63-1 (an OverflowError of SQLite), an empty --db, /dev/null as --db, a --db name over
    NAME_MAX, a network URL without host:port (pyserial's TypeError) and a print without a port are each
    one line, exit 2, and none of them leaves a job-log database behind."""
    gcode = tmp_path / "a.gcode"
    gcode.write_text("G28\nG1 X1 F600\n")
    db = tmp_path / "new.sqlite"
    big = str(2**63)
    cases = [(["printer", "job", big, "--db", str(db)], "an id is a whole number from 1 to"),
             (["print", "--resume", big, "--port", "/dev/null", "--db", str(db)], "an id is a whole number from 1"),
             (["print", "--resume", "3", "--port", "/dev/null", "--db", str(db)], "no print job 3"),
             (["print", str(gcode), "--db", str(db)], "no printer port given"),
             (["print", str(gcode), "--port", "socket://", "--db", str(db)], "needs host:port"),
             (["printer", "send", "M105", "--port", "rfc2217://x"], "needs host:port"),
             (["printer", "jobs", "--db", ""], "'' is empty"),
             (["printer", "job", "1", "--db", ""], "'' is empty"),
             (["printer", "job", "1", "--db", "/dev/null"], "/dev/null is not a foamslicer database"),
             (["printer", "jobs", "--db", str(tmp_path / ("x" * 300))], "(NAME_MAX)"),
             (["print", str(gcode), "--port", "/dev/null", "--db", str(tmp_path / ("x" * 300))], "(NAME_MAX)")]
    for argv, message in cases:
        rc, out, err = _refused(capsys, *argv)
        assert rc == 2 and out == "" and err.count("\n") == 1 and message in err, (argv, err)
        assert not db.exists(), argv
