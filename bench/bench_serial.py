"""Streaming speed over a pty to the emulated Marlin, against the wire limit.

For each baud rate and flow control, streams a foam-like job (many short
``G1`` segments) with ``printer.job.PrintJob`` (the code ``foamslicer print``
runs: transcript and job log included) to ``tests/marlin_emulator.py``,
which paces its bytes at the baud rate (10 bits a byte), and prints one JSON
line:

- ``lines_per_s``: job lines confirmed per second, first job line to last;
- ``wire_limit_lines_per_s``: baud / 10 / bytes per line (what the host sent
  divided by the lines executed), the most any host could reach;
- ``ratio``: the first over the second.

``one-at-a-time`` forces one line in flight; ``windowed`` uses the window the
printer's ``ok N P B`` reports give (BUFSIZE 4 is Marlin's default, 16 is
common on 32-bit boards).

Run: ``python bench/bench_serial.py [--seconds 6]``
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.join(ROOT, "tests"))

from marlin_emulator import EmulatorProcess  # noqa: E402

from printer.job import PrintJob  # noqa: E402
from printer.joblog import JobLog  # noqa: E402
from printer.protocol import Config  # noqa: E402


def foam_job(path: str, n: int) -> None:
    """Dense foam G-code: short extrusion segments, coordinates to 3 places."""
    with open(path, "w") as f:
        f.write("; foamslicer: foam = gyroid\n; foamslicer: mu = 0.6\n;LAYER:0\nG92 E0\n")
        x, y, e = 100.0, 100.0, 0.0
        for i in range(n):
            x += 0.173 if (i // 50) % 2 == 0 else -0.173
            y += 0.061
            e += 0.00712
            f.write(f"G1 X{x:.3f} Y{y:.3f} E{e:.5f}\n")


def run(baud: int, mode: str, bufsize: int, seconds: float) -> dict:
    guess_bytes = 36
    n = max(500, int(baud / 10 / guess_bytes * seconds))
    with tempfile.TemporaryDirectory() as tmp:
        gcode = os.path.join(tmp, "foam.gcode")
        foam_job(gcode, n)
        log = JobLog(os.path.join(tmp, "bench.sqlite"))
        t_connected, window = [], []

        def message(m):
            if m.startswith("connected"):
                t_connected.append(time.monotonic())
                window.append(int(re.search(r"(\d+) line\(s\) in flight", m).group(1)))

        with EmulatorProcess(baud=baud, bufsize=bufsize, boot_delay=0.2) as emu:
            cfg = Config(connect_timeout=2.0, response_timeout=2.0,
                         window=1 if mode == "one-at-a-time" else None)
            job = PrintJob(gcode, emu.port, baud, log=log, config=cfg, on_message=message)
            result = job.run()
            t_end = time.monotonic()
            res = emu.stop()
        log.close()
    assert result.outcome == "done", result.message
    lines = len(res["executed"])
    bytes_per_line = res["stats"]["bytes_in"] / lines
    elapsed = t_end - t_connected[0]
    lps = n / elapsed
    limit = baud / 10.0 / bytes_per_line
    return {"baud": baud, "flow": mode, "bufsize": bufsize, "window": window[0],
            "lines": n, "bytes_per_line": round(bytes_per_line, 2),
            "lines_per_s": round(lps, 1), "wire_limit_lines_per_s": round(limit, 1),
            "ratio": round(lps / limit, 3), "resends": res["stats"]["resend_requests"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=6.0, help="about how long each run streams")
    a = ap.parse_args(argv)
    for baud in (115200, 250000):
        for mode, bufsize in (("one-at-a-time", 4), ("windowed", 4), ("windowed", 16)):
            print(json.dumps(run(baud, mode, bufsize, a.seconds)), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
