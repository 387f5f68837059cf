"""Issue 14: the telemetry process killed (SIGKILL) mid-run: the run's exit code and message,
the JSON's telemetry entry, and `rerun rrd verify` on the recording.

    python docs/evidence/telemetry_death.py [cspr-hil executable]
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

EXE = sys.argv[1] if len(sys.argv) > 1 else "cspr-hil"
RERUN = str(Path(EXE).with_name("rerun"))


def worker_of(pid: int) -> int | None:
    for p in Path("/proc").iterdir():
        if not p.name.isdigit():
            continue
        try:
            stat = (p / "stat").read_text().rsplit(")", 1)[1].split()
            cmd = (p / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if int(stat[1]) == pid and "telemetry" in cmd and "worker" in cmd:
            return int(p.name)
    return None


with tempfile.TemporaryDirectory() as d:
    rrd = Path(d) / "circle.rrd"
    p = subprocess.Popen([EXE, "run", "--scenario", "circle", "--paced", "--save", str(rrd), "--json"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    w = None
    deadline = time.monotonic() + 60
    while w is None and time.monotonic() < deadline:
        w = worker_of(p.pid)
        time.sleep(0.05)
    time.sleep(4.0)                                   # mid-run: the paced circle takes ~8 s
    os.kill(w, signal.SIGKILL)
    print(f"killed the telemetry worker pid {w} of run pid {p.pid}, 4 s after it started")
    out, err = p.communicate(timeout=180)
    s = json.loads(out.strip().splitlines()[-1])
    print("exit", p.returncode)
    print("stop_reason:", s.get("stop_reason"), "| cycles", s.get("cycles"))
    print("telemetry:", json.dumps(s.get("telemetry"))[:900])
    print("stderr (last lines):", *err.strip().splitlines()[-4:], sep="\n  ")
    v = subprocess.run([RERUN, "rrd", "verify", str(rrd)], capture_output=True, text=True)
    print(f"rerun rrd verify: exit {v.returncode} {v.stdout.strip()[-200:]} {v.stderr.strip()[-300:]}")
    print(f"file size {rrd.stat().st_size} bytes")
