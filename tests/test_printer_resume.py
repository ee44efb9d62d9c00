"""A reset, a disconnect or a host crash mid-job, then ``print --resume``."""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest
from marlin_emulator import Dialect, EmulatorProcess, Faults
from test_printer_stream import job_moves, silent_port, write_job

from printer.cli import main
from printer.job import END_SEQUENCE, Controls, PrintJob
from printer.joblog import JobLog
from printer.protocol import Config
from slicer.errors import UserError

CFG = dict(connect_timeout=0.5, response_timeout=0.5)


def start_job(db, gcode, port, baud, **kw):
    with JobLog(db) as log:
        result = PrintJob(str(gcode) if gcode else None, port, baud, log=log,
                          config=Config(**CFG), **kw).run()
        return result, log.get(result.job_id)


def test_reset_mid_job_stops_it_and_resume_completes_it_once(tmp_path):
    gcode = tmp_path / "job.gcode"
    moves = write_job(gcode, 6000, heat=True)
    db = tmp_path / "db.sqlite"
    with EmulatorProcess(baud=500_000, faults=Faults(reset_at=2500), heat_rate=5000.0) as emu:
        first, row1 = start_job(db, gcode, emu.port, 500_000)
        assert first.outcome == "reset" and row1["outcome"] == "reset"
        assert "restarted" in row1["message"]
        assert f"foamslicer print --resume {first.job_id}" in row1["message"]
        assert row1["ended_at"] is not None and 0 < row1["last_line"]
        second, row2 = start_job(db, None, emu.port, 500_000, resume_of=first.job_id)
        res = emu.stop()
    assert second.outcome == "done", second.message
    assert row2["resume_of"] == first.job_id and row2["start_line"] == row1["last_line"]
    assert row2["lines_confirmed"] == row2["lines_total"]
    assert row2["errors"] == 0                  # the reset printer's refusal of the probe was asked for
    assert job_moves(res["executed"], moves) == moves          # none twice, none lost
    after = res["executed"][res["executed"].index("M110 N0", 10):]
    assert "M109 T0 S200" in after and "M190 S60" in after and "G28 X Y" in after
    assert any(c.startswith("G92 E") for c in after) and any(c.startswith("G92 Z") for c in after)
    # the E restored is the file's E at the resume line
    e_set = [c for c in after if c.startswith("G92 E")][0]
    confirmed_moves = job_moves(res["executed"][:res["executed"].index("M110 N0", 10)], moves)
    assert e_set == "G92 E" + confirmed_moves[-1].split("E")[1].rstrip("0").rstrip(".")


def test_resuming_a_reset_printer_that_counts_oks_takes_each_ok_for_its_own_line(tmp_path):
    """A reset Marlin refuses the resume's ``N2000000000 M105`` with ``Error:``, ``Resend: 1``
    and an ``ok`` (flush_and_request_resend).  Without ADVANCED_OK the host counts oks: that ok
    was taken for ``N0 M110 N0``'s, and from then on every ok for the line before its own
    (OctoPrint's virtual printer): M115's came before its report, so the resumed job had no
    firmware, no capabilities and no ``M155``, and a heating wait was taken as done while it
    heated."""
    gcode = tmp_path / "job.gcode"
    moves = write_job(gcode, 600, heat=True)
    db = tmp_path / "db.sqlite"
    with EmulatorProcess(baud=500_000, dialect=Dialect(advanced_ok=False),
                         faults=Faults(reset_at=250), heat_rate=5000.0) as emu:
        first, row1 = start_job(db, gcode, emu.port, 500_000)
        assert first.outcome == "reset"
        second, row2 = start_job(db, None, emu.port, 500_000, resume_of=first.job_id)
        res = emu.stop()
    assert second.outcome == "done", second.message
    assert row2["firmware"] == row1["firmware"] == "Marlin 2.1.2.1 (emulator)"
    assert row2["printer"] == "Emulated Foam Printer" and '"AUTOREPORT_TEMP": true' in row2["capabilities"]
    after = res["executed"][res["executed"].index("M110 N0", 10):]
    assert after[:3] == ["M110 N0", "M115", "M155 S2"]
    assert job_moves(res["executed"], moves) == moves and res["executed"][-1] == "M400"
    # the refusal's ok came before the sync line went out (later, the wait for a late M115 report
    # would hide the miscount: the report's own ok then goes for nothing)
    wire = [ln.split(" ", 1)[1] for ln in Path(row2["transcript"]).read_text().splitlines()
            if ln.split(" ", 1)[1][:1] in "<>"]
    i = wire.index("< Resend: 1")
    assert wire[i + 1:i + 3] == ["< ok", "> N0 M110 N0*125"], wire[:i + 4]


@pytest.mark.parametrize("says, why", [("\xfe\x00start", "restarted ('start' received)"),
                                       ("\xfe\x00st\xffrt", "line numbers changed")])
def test_a_reset_whose_start_is_noisy_or_lost_is_a_reset_never_a_resend_from_line_1(tmp_path, says,
                                                                                     why):
    gcode = tmp_path / "job.gcode"
    moves = write_job(gcode, 3000, heat=False)
    db = tmp_path / "db.sqlite"
    with EmulatorProcess(baud=500_000, faults=Faults(reset_at=1200, reset_says=says)) as emu:
        first, row1 = start_job(db, gcode, emu.port, 500_000)
        res = emu.stop()
    assert first.outcome == "reset" and why in row1["message"], row1["message"]
    assert f"foamslicer print --resume {first.job_id}" in row1["message"]
    executed = res["executed"]
    assert executed.count("G28") == 1 and executed.count("M115") == 1     # nothing ran twice
    done = job_moves(executed, moves)
    assert done == moves[:len(done)] and len(done) < 1200


def test_disconnect_mid_job_stops_it_and_resume_completes_it_once(tmp_path):
    """The cable comes out; the board runs on through its buffer; plugged in
    again (a new device node), the resume asks it where it stands."""
    gcode = tmp_path / "job.gcode"
    moves = write_job(gcode, 2000, heat=False)
    db = tmp_path / "db.sqlite"
    # moves take time, so the planner and the command buffer are full
    with EmulatorProcess(baud=500_000, bufsize=8, move_time_scale=0.0005,
                         faults=Faults(disconnect_at=1200, replug_after=0.3,
                                       disconnect_buffered=3)) as emu:
        first, row1 = start_job(db, gcode, emu.port, 500_000)
        assert first.outcome == "lost" and row1["outcome"] == "lost"
        assert "connection lost" in row1["message"] and "--resume" in row1["message"]
        port2 = emu.next_port()
        second, row2 = start_job(db, None, port2, 500_000, resume_of=first.job_id)
        res = emu.stop()
    assert second.outcome == "done", second.message
    assert job_moves(res["executed"], moves) == moves      # none twice, none lost
    # it went on where the printer was, past what the host had seen confirmed
    assert row2["start_line"] > row1["last_line"]
    assert not any(c.startswith(("G92", "G28 X Y", "M110")) for c in
                   res["executed"][res["executed"].index("M115", 10):])
    # the printer's refusal of the probe (N2000000000 M105) was asked for: no error of the job's
    assert row2["errors"] == 0
    transcript = Path(row2["transcript"]).read_text()
    assert "< Error:Line Number is not Last Line Number+1" in transcript
    assert "the printer refused the probe, as asked" in transcript and "# error:" not in transcript


def test_disconnect_then_a_reset_board_resumes_from_the_log(tmp_path):
    gcode = tmp_path / "job.gcode"
    moves = write_job(gcode, 3000, heat=False)
    db = tmp_path / "db.sqlite"
    with EmulatorProcess(baud=500_000, faults=Faults(disconnect_at=1500)) as emu:
        first, row1 = start_job(db, gcode, emu.port, 500_000)
        res1 = emu.stop()
    assert first.outcome == "lost"
    with EmulatorProcess(baud=500_000) as emu2:            # a fresh board
        second, row2 = start_job(db, None, emu2.port, 500_000, resume_of=first.job_id,
                                 resume_home="none")
        res2 = emu2.stop()
    assert second.outcome == "done", second.message
    assert row2["start_line"] == row1["last_line"]
    before, after = job_moves(res1["executed"], moves), job_moves(res2["executed"], moves)
    # the host resumes after the last line it saw confirmed: nothing is lost
    # (what the board ran after the cable came out, unseen, runs again)
    assert after == moves[len(moves) - len(after):]
    assert before[:len(moves) - len(after)] == moves[:len(moves) - len(after)]
    assert "G28 X Y" not in res2["executed"] and "M110 N0" in res2["executed"]


def _host_under_way(gcode, port, db, lines: int, stdout, resume: int | None = None):
    """``foamslicer print`` of ``gcode`` (or ``--resume`` of job ``resume``) in a process of its own
    (its job log ``db``), once the log says a job after ``resume`` has more than ``lines`` lines
    confirmed (or 30 s have gone)."""
    env = dict(os.environ, FOAMSLICER_DB=str(db))
    what = [str(gcode)] if resume is None else ["--resume", str(resume)]
    host = subprocess.Popen([sys.executable, "-m", "printer.cli", "print", *what, "--port", port,
                             "--baud", "500000", "--no-progress", "--connect-timeout", "0.5"],
                            env=env, stdout=stdout, stderr=subprocess.PIPE)
    for _ in range(600):
        time.sleep(0.05)
        try:
            con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
            n = con.execute("SELECT max(lines_confirmed) FROM print_jobs WHERE id > ?",
                            (resume or 0,)).fetchone()[0]
            con.close()
        except sqlite3.Error:
            n = None
        if n and n > lines:
            break
    return host


def test_host_crash_then_resume_loses_no_line(tmp_path):
    gcode = tmp_path / "job.gcode"
    moves = write_job(gcode, 8000, heat=False)
    db = tmp_path / "db.sqlite"
    with EmulatorProcess(baud=500_000) as emu:
        host = _host_under_way(gcode, emu.port, db, 2500, stdout=subprocess.DEVNULL)
        try:
            host.send_signal(signal.SIGKILL)
        finally:
            host.wait(10)
        log = JobLog(db)
        row1 = log.recent(1)[0]
        log.close()
        assert row1["outcome"] == "running"      # nobody could write the end
        assert main(["print", "--resume", str(row1["id"]), "--db", str(db), "--no-progress",
                     "--connect-timeout", "0.5"]) == 0
        res = emu.stop()
    # the board was not reset by the reopening: the resume asked it for its
    # last line and went on from there
    assert job_moves(res["executed"], moves) == moves


def test_a_chain_of_crashed_jobs_ends_lost_once_a_resume_takes_over(tmp_path, capsys):
    """Job 1 killed (-9), its resume (job 2) killed too, then job 3 resumes 2 and finishes: neither
    1 nor 2 says ``running`` any more; each ends ``lost``, naming the job that resumed it."""
    gcode = tmp_path / "job.gcode"
    moves = write_job(gcode, 12_000, heat=False)
    db = tmp_path / "db.sqlite"
    with EmulatorProcess(baud=500_000) as emu:
        ids = []
        for resume in (None, 1):
            host = _host_under_way(gcode, emu.port, db, 2500 if resume is None else 6000,
                                   stdout=subprocess.DEVNULL, resume=resume)
            try:
                host.send_signal(signal.SIGKILL)
            finally:
                host.wait(10)
            with JobLog(db) as log:
                row = log.recent(1)[0]
            assert row["outcome"] == "running" and row["resume_of"] == resume, row
            ids.append(row["id"])
        assert ids == [1, 2]
        assert main(["print", "--resume", "2", "--db", str(db), "--no-progress",
                     "--connect-timeout", "0.5"]) == 0
        res = emu.stop()
    assert job_moves(res["executed"], moves) == moves
    with JobLog(db) as log:
        rows = {r["id"]: r for r in log.recent()}
    assert [rows[j]["outcome"] for j in (1, 2, 3)] == ["lost", "lost", "done"]
    for job, by in ((1, 2), (2, 3)):
        # the line the log and transcript had; the printer may have taken a few more (the resume
        # then starts after those, and the old row's last line goes up to them)
        said = int(rows[job]["message"].split(f"resumed by job {by}, after file line ")[1].split()[0])
        assert 0 < said <= rows[by]["start_line"] == rows[job]["last_line"]
        assert rows[job]["started_at"] <= rows[job]["ended_at"] <= rows[by]["started_at"]
    capsys.readouterr()
    assert main(["printer", "jobs", "--db", str(db)]) == 0
    assert "running" not in capsys.readouterr().out


def test_resume_refuses_a_changed_file_and_an_unknown_job(tmp_path):
    gcode = tmp_path / "job.gcode"
    write_job(gcode, 300, heat=False)
    db = tmp_path / "db.sqlite"
    with EmulatorProcess(baud=500_000, faults=Faults(reset_at=100)) as emu:
        first, _ = start_job(db, gcode, emu.port, 500_000)
    assert first.outcome == "reset"
    with open(gcode, "a") as f:
        f.write("G1 X1 E99\n")
    with JobLog(db) as log:
        with pytest.raises(UserError, match="changed since job"):
            PrintJob(None, "/dev/null", 115200, log=log, resume_of=first.job_id)
        with pytest.raises(UserError, match="no print job 99"):
            PrintJob(None, "/dev/null", 115200, log=log, resume_of=99)


def test_resume_after_another_job_ran_does_not_trust_the_printers_numbers(tmp_path):
    gcode = tmp_path / "a.gcode"
    moves = write_job(gcode, 2000, heat=False)
    other = tmp_path / "b.gcode"
    other.write_text("".join(f"G1 X5 Y5 E{i}.25\n" for i in range(300)))
    db = tmp_path / "db.sqlite"
    with EmulatorProcess(baud=500_000, faults=Faults(reset_at=900)) as emu:
        first, row1 = start_job(db, gcode, emu.port, 500_000)
        assert first.outcome == "reset"
        between, _ = start_job(db, other, emu.port, 500_000)
        assert between.outcome == "done"
        emu.emu.faults.reset_at = None
        second, row2 = start_job(db, None, emu.port, 500_000, resume_of=first.job_id)
        res = emu.stop()
    assert second.outcome == "done", second.message
    assert row2["start_line"] == row1["last_line"]           # from the log, not the printer
    text = open(row2["transcript"]).read()
    assert "another job ran after the old one" in text
    a_moves = [c for c in res["executed"] if c in set(moves)]
    assert a_moves == moves


def test_a_job_resumed_already_is_not_resumed_again(tmp_path, capsys):
    """Job 1 reset; job 2 resumed it and was lost before the printer answered;
    resuming 1 again points at 2, whose resume finishes it; then neither 1 nor
    2 can be resumed (their lines would run twice)."""
    gcode = tmp_path / "job.gcode"
    moves = write_job(gcode, 1000, heat=False)
    db = tmp_path / "db.sqlite"
    with EmulatorProcess(baud=500_000, faults=Faults(reset_at=400)) as emu:
        first, _ = start_job(db, gcode, emu.port, 500_000)
        assert first.outcome == "reset"
        with silent_port() as nowhere:
            second, row2 = start_job(db, None, nowhere, 500_000, resume_of=first.job_id)
        assert second.outcome == "lost"
        assert f"continue with: foamslicer print --resume {second.job_id}" in row2["message"]
        assert main(["print", "--resume", str(first.job_id), "--db", str(db), "--port", emu.port]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"resumed already by job {second.job_id}, lost" in err[0]
        assert f"foamslicer print --resume {second.job_id}" in err[0]
        third, _ = start_job(db, None, emu.port, 500_000, resume_of=second.job_id, resume_home="none")
        res = emu.stop()
    assert third.outcome == "done"
    assert job_moves(res["executed"], moves) == moves
    for job in (first.job_id, second.job_id):
        assert main(["print", "--resume", str(job), "--db", str(db), "--port", "/dev/null"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"job {third.job_id}" in err[0] and "which finished it" in err[0]


def test_sigterm_cancels_the_job_and_logs_it(tmp_path):
    """``kill``, ``systemctl stop``: the end sequence runs and the row says
    cancelled by SIGTERM, not ``running`` for ever."""
    gcode = tmp_path / "job.gcode"
    moves = write_job(gcode, 20_000, heat=False)
    db = tmp_path / "db.sqlite"
    with EmulatorProcess(baud=500_000) as emu:
        host = _host_under_way(gcode, emu.port, db, 1000, stdout=subprocess.PIPE)
        try:
            host.send_signal(signal.SIGTERM)
            _, err = host.communicate(timeout=20)
        finally:
            if host.poll() is None:
                host.kill()
        res = emu.stop()
    assert host.returncode == 1 and b"Traceback" not in err
    with JobLog(db) as log:
        row = log.recent(1)[0]
    assert row["outcome"] == "cancelled" and "cancelled by SIGTERM after file line" in row["message"]
    done = job_moves(res["executed"], moves)
    assert done == moves[:len(done)] and len(done) < len(moves)
    assert res["executed"][-9:][0] == "M108" and res["executed"][-1] == "M84"


def test_transcript_tells_what_was_sent_as_a_line_number(tmp_path):
    from printer.joblog import Transcript
    t = Transcript(tmp_path / "t.log")
    t.sent(b"N7 G1 X1*12\nN8 G1 X2*13\n")
    t.sent(b"N7 G1 X1*12\n")
    t.close()
    assert Transcript.sent_command(tmp_path / "t.log", 8) == "G1 X2"
    assert Transcript.sent_command(tmp_path / "t.log", 9) is None


def _disconnect_then_resume(tmp_path, gcode, moves, *, between=None):
    """Job A on an emulator whose cable comes out at line 1200 (the board runs on, then comes back
    as a new device); ``between(db)`` runs meanwhile; then ``--resume`` on the new port.  The resumed
    row, its transcript, and the moves of the file the board ran."""
    db = tmp_path / "db.sqlite"
    with EmulatorProcess(baud=500_000, bufsize=8, move_time_scale=0.0005,
                         faults=Faults(disconnect_at=1200, replug_after=0.3,
                                       disconnect_buffered=3)) as emu:
        first, row1 = start_job(db, gcode, emu.port, 500_000)
        assert first.outcome == "lost", first.message
        if between is not None:
            between(db)
        second, row2 = start_job(db, None, emu.next_port(), 500_000, resume_of=first.job_id)
        res = emu.stop()
    assert second.outcome == "done", second.message
    return row1, row2, Path(row2["transcript"]).read_text(), job_moves(res["executed"], moves)


def test_a_job_on_another_printer_meanwhile_does_not_stop_the_reattach(tmp_path):
    """Two printers on one host, one job log: printer B's job ran while A was unplugged.  It ran on
    another port, so A's line numbers are still A's job's: the resume goes on where A was, and no
    line runs twice (from the log it would have re-run the lines A ran unseen)."""
    gcode = tmp_path / "a.gcode"
    moves = write_job(gcode, 2000, heat=False)
    other = tmp_path / "b.gcode"
    other.write_text("".join(f"G1 X5 Y5 E{i}.25\n" for i in range(300)))

    def printer_b(db):
        with EmulatorProcess(baud=500_000, dialect=Dialect(machine="Printer B")) as b:
            job_b, _ = start_job(db, other, b.port, 500_000)
            assert job_b.outcome == "done"
    row1, row2, text, done = _disconnect_then_resume(tmp_path, gcode, moves, between=printer_b)
    assert "reattached: the printer took line" in text and "another job ran" not in text
    assert row2["start_line"] > row1["last_line"]
    assert done == moves                                    # none twice, none lost


def test_a_file_that_starts_with_m110_reattaches_on_the_right_line(tmp_path):
    """``M110`` (skipped: it would renumber mid-job) as the file's first command: the old job's
    first line number is its first streamed line's, so the reattach lands on the line after the
    last one the printer took."""
    gcode = tmp_path / "job.gcode"
    moves = write_job(gcode, 2000, heat=False)
    gcode.write_text("M110 N0\n" + gcode.read_text())
    row1, row2, text, done = _disconnect_then_resume(tmp_path, gcode, moves)
    assert row1["first_n"] == 3                             # N0 M110, N1 M115, N2 M155, then the file
    assert "reattached" in text and "skipped line 1" in Path(row1["transcript"]).read_text()
    assert done == moves                                    # none twice, none lost
    assert row2["lines_confirmed"] == row2["lines_total"]


def test_resuming_a_cancelled_job_declares_the_height_its_end_sequence_lifted_to(tmp_path):
    """A cancel's end sequence lifts Z 5 mm (and turns the motors off): the resume declares that
    height (``G92 Z`` 5 mm above the file's), so it goes down to the print, not 5 mm above it;
    ``--resume-home none``, which trusts a position kept by motors left on, is refused."""
    gcode = tmp_path / "job.gcode"
    moves = write_job(gcode, 1500, heat=False)
    db = tmp_path / "db.sqlite"
    controls = Controls()

    def progress(p):
        if p.confirmed > 300:
            controls.cancel()
    with EmulatorProcess(baud=500_000, move_time_scale=0.001) as emu:
        with JobLog(db) as log:
            first = PrintJob(str(gcode), emu.port, 500_000, log=log, config=Config(**CFG),
                             controls=controls, on_progress=progress, progress_interval=0.02).run()
            with pytest.raises(UserError, match=r"turned the motors off \(M84\).*--resume-home xy"):
                PrintJob(None, emu.port, 500_000, log=log, resume_of=first.job_id,
                         resume_home="none")
        assert first.outcome == "cancelled"
        second, _ = start_job(db, None, emu.port, 500_000, resume_of=first.job_id)
        res = emu.stop()
    assert second.outcome == "done", second.message
    ex = res["executed"]
    cancel = ex.index("M108")
    assert ex[cancel + 1:cancel + 9] == END_SEQUENCE
    after = ex[ex.index("M115", cancel):]
    # write_job's first layer is at Z 0.2: the nozzle stood at 5.2 after the cancel
    assert "G92 Z5.2" in after and "G92 Z0.2" not in after
    assert after.index("G92 Z5.2") < after.index("G28 X Y") < after.index("G1 Z0.2 F600")
    assert "G1 Z2.2 F600" not in after                      # no move down before homing X Y
    assert job_moves(ex, moves) == moves                    # none twice, none lost
    assert "end sequence confirmed: G1 Z5 F600" in log.transcript_path(first.job_id).read_text()


def test_a_cancel_logs_the_last_file_line_whose_ok_came_with_the_end_sequences(tmp_path, monkeypatch):
    """After a cancel the printer acknowledges the last move in flight (once the planner takes it),
    then at once M108 and the end sequence's first lines, which went out as the earlier moves' oks
    freed the window: a host that reads them all in one step (a loaded machine; here it waits
    0.1 s after the first bytes of each read) must still count that last move as confirmed.  It
    used to take the newest tag only, an end-sequence line's, and leave the log's last line one
    move short: the resume ran that move twice."""
    from printer.joblog import Transcript
    from printer.transport import Transport
    gcode = tmp_path / "job.gcode"
    # ~141 mm at 50 mm/s, times 0.07: 0.2 s a move, so with the planner full the moves' oks
    # come one by one, further apart than the host's late reads
    moves = [f"G1 X100.{i % 10} Y100.{i // 10} E{0.01 * (i + 1):.2f}" for i in range(24)]
    gcode.write_text("G21\nG90\nM82\nG28\nG92 E0\nG1 Z0.2 F600\n" + "".join(m + "\n" for m in moves))
    db = tmp_path / "db.sqlite"
    controls = Controls()
    late = []
    read_lines = Transport.read_lines

    def late_read(self, timeout):
        lines = read_lines(self, timeout)
        if lines and late:
            time.sleep(0.1)                   # descheduled: what came meanwhile joins this step
            lines += read_lines(self, 0)
        return lines
    monkeypatch.setattr(Transport, "read_lines", late_read)

    def progress(p):
        if p.confirmed > 12 and not late:
            late.append(True)
            controls.cancel()
    with EmulatorProcess(baud=500_000, move_time_scale=0.07, planner_size=4) as emu:
        with JobLog(db) as log:
            first = PrintJob(str(gcode), emu.port, 500_000, log=log, config=Config(**CFG),
                             controls=controls, on_progress=progress, progress_interval=0.02).run()
            row1 = log.get(first.job_id)
            transcript1 = log.transcript_path(first.job_id)
        late.clear()
        assert first.outcome == "cancelled", first.message
        second, _ = start_job(db, None, emu.port, 500_000, resume_of=first.job_id)
        res = emu.stop()
    ex = res["executed"]
    ran = job_moves(ex[:ex.index("M108")], moves)
    assert ran and ran == moves[:len(ran)] and len(ran) < len(moves)
    last_ran = 6 + len(ran)                   # its file line: 6 setup lines, then one move a line
    assert first.last_line == row1["last_line"] == last_ran
    notes = [ln.split(" # ", 1)[1] for ln in transcript1.read_text().splitlines() if " # " in ln]
    # the last move's ok came in the step of the end sequence's first ok (its note comes first)
    assert notes.index(f"confirmed {last_ran}") > notes.index("end sequence confirmed: M104 S0")
    assert row1["lines_confirmed"] == last_ran            # one command a line
    assert Transcript.last_confirmed(transcript1) == last_ran
    assert second.outcome == "done", second.message
    assert job_moves(ex, moves) == moves                  # none twice, none lost


@pytest.mark.parametrize("levelling, warned", [("G80", True), ("G29", False), ("", False)])
def test_a_resume_says_prusas_g80_mesh_is_not_brought_back(tmp_path, levelling, warned):
    """Prusa's mesh bed levelling (G80) keeps its mesh only until a reset, and cannot probe again
    over the part: the resume cannot restore it (a G29 mesh is turned back on with M420 S1), so it
    says so before it streams on; a file that levels otherwise, or not at all, is not warned of."""
    gcode = tmp_path / "job.gcode"
    moves = write_job(gcode, 3000, heat=False)
    text = gcode.read_text()
    gcode.write_text(text.replace("G28\n", f"G28\n{levelling}\n", 1) if levelling else text)
    db = tmp_path / "db.sqlite"
    told: list[str] = []
    with EmulatorProcess(baud=500_000, faults=Faults(reset_at=1500)) as emu:
        first, _ = start_job(db, gcode, emu.port, 500_000)
        assert first.outcome == "reset"
        second, _ = start_job(db, None, emu.port, 500_000, resume_of=first.job_id, on_message=told.append)
        res = emu.stop()
    assert second.outcome == "done", second.message
    assert job_moves(res["executed"], moves) == moves
    notes = [t for t in told if t.startswith("warning: the file levelled the bed with G80")]
    assert len(notes) == (1 if warned else 0), told
