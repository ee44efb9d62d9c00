"""The ``print`` and ``printer`` commands, through ``printer.cli.main`` and
through ``add_commands`` on a parent parser as ``slicer.cli`` uses it."""

from __future__ import annotations

import argparse
import json
import time

import pytest
from gcode_samples import BGCODE
from marlin_emulator import EmulatorProcess, Faults
from test_printer_stream import job_moves, write_job

from printer import cli
from slicer.durations import format_duration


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
