"""Issue 12: lockstep runs of step, line and circle, undisturbed, with both cores loaded by two
busy processes, and paused 1 s with SIGSTOP mid-run; frames (ids, data, run-clock timestamps)
and metrics (all but CPU times) compared with the undisturbed run.

    python docs/evidence/determinism.py [cspr-hil executable]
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


def run(tmp: Path, scenario: str, mode: str):
    log = tmp / f"{scenario}-{mode}.log"
    hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)] if mode == "loaded" else []
    try:
        p = subprocess.Popen([EXE, "run", "--scenario", scenario, "--lockstep", "--json", "--can-log", str(log)],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        if mode == "paused":
            while p.poll() is None and not (log.exists() and log.stat().st_size > 0):
                time.sleep(0.01)
            os.kill(p.pid, signal.SIGSTOP)
            time.sleep(1.0)
            os.kill(p.pid, signal.SIGCONT)
        out, err = p.communicate(timeout=900)
    finally:
        for h in hogs:
            h.kill()
            h.wait()
    assert p.returncode == 0, err[-2000:]
    s = json.loads(out.strip().splitlines()[-1])
    metrics = {k: v for k, v in s.items() if not k.endswith("_us") and k not in ("realtime", "can_log")}
    frames = [(m.arbitration_id, bytes(m.data), round(m.timestamp, 9), m.is_rx) for m in can.LogReader(str(log))]
    return s, metrics, frames


with tempfile.TemporaryDirectory() as d:
    for scenario in ("step", "line", "circle"):
        s0, m0, f0 = run(Path(d), scenario, "plain")
        print(f"{scenario}: {len(f0)} frames, {s0['cycles']} cycles, RMS contour {s0['rms_contour_error_m']!r} m, "
              f"stop {s0['stop_reason']!r}")
        for mode in ("plain-again", "loaded", "paused"):
            s, m, f = run(Path(d), scenario, mode)
            print(f"  {mode:12s} frames identical: {f == f0} ({len(f)}), metrics identical: {m == m0}")
