"""Issue 12: SIGINT / SIGTERM sent to `cspr-hil run` (paced real time, recording with --save and
--can-log) at increasing delays after it announced itself, so that they land before bring-up,
during bring-up, in the enable, in the approach, in the scenario, in the stop and in teardown.
For each: exit code, where it landed (the CAN log's sidecar), the log's last gateway frames, the
recording verified by `rerun rrd verify`, /dev/shm and the process list clean afterwards.

    python docs/evidence/signals.py [cspr-hil executable]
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

import can

EXE = sys.argv[1] if len(sys.argv) > 1 else "cspr-hil"
RERUN = str(Path(EXE).with_name("rerun"))
DELAYS_S = [0.0, 0.4, 1.0, 1.3, 1.6, 1.9, 2.2, 2.6, 3.5, 6.0, 7.0, 7.4, 7.8, 9.5]


def shm():
    return {p.name for p in Path("/dev/shm").iterdir()}


def children_of(pid):
    out = subprocess.run(["ps", "-eo", "pid,ppid,comm"], capture_output=True, text=True).stdout.split("\n")[1:]
    return [ln for ln in out if ln.split() and ln.split()[1] == str(pid)]


with tempfile.TemporaryDirectory() as d:
    for sig in (signal.SIGINT, signal.SIGTERM):
        for delay in DELAYS_S:
            log, rrd = Path(d) / f"{sig.name}-{delay}.log", Path(d) / f"{sig.name}-{delay}.rrd"
            shm0 = shm()
            p = subprocess.Popen([EXE, "run", "--scenario", "line", "--paced", "--can-log", str(log), "--save", str(rrd)],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            first = p.stderr.readline()            # "cspr-hil run: line with ..." : the guard is installed
            time.sleep(delay)
            kids = children_of(p.pid)
            os.kill(p.pid, sig)
            out, err = p.communicate(timeout=120)
            meta = json.loads(Path(str(log) + ".json").read_text()) if Path(str(log) + ".json").exists() else {}
            fr = list(can.LogReader(str(log))) if log.exists() else []
            gw = [m for m in fr if not m.is_rx]
            last = " ".join(f"{m.arbitration_id:03X}#{bytes(m.data).hex()}" for m in gw[-3:])
            ver = subprocess.run([RERUN, "rrd", "verify", str(rrd)], capture_output=True, text=True) if rrd.exists() else None
            t_end = time.monotonic()
            while True:                              # the telemetry child ends after its parent
                left = [k for k in kids if subprocess.run(["kill", "-0", k.split()[0]], capture_output=True).returncode == 0]
                if not left or time.monotonic() - t_end > 10:
                    break
                time.sleep(0.05)
            gone_s = time.monotonic() - t_end
            print(f"{sig.name} +{delay:4.2f} s: exit {p.returncode}; {meta.get('stop_reason', err.strip().splitlines()[-1:])!s:.110}; "
                  f"cycles {meta.get('cycles')}, log complete {meta.get('complete')}; {len(gw)} gateway frames, last {last or '-'}; "
                  f"rrd verify {'ok' if ver and ver.returncode == 0 else (ver.stderr.strip()[-80:] if ver else 'no file')}; "
                  f"/dev/shm new {sorted(shm() - shm0)}; {len(kids)} child(ren), left after {gone_s:.2f} s: {left}")
