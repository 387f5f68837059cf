"""Issue 12: `cspr-hil run --scenario circle --duration 60` in strict real time (built-in emulator
in-process), 500 Hz and 1 kHz (velocity by position difference: the PDO velocity does not fit
the bus at 1 kHz), idle and with one busy process, for each executable given (before / after),
interleaved so that both see the same machine.

    python docs/evidence/realtime.py BEFORE_EXE AFTER_EXE [--duration 60]
"""
from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ap = argparse.ArgumentParser()
ap.add_argument("exes", nargs="+")
ap.add_argument("--duration", type=float, default=60.0)
ap.add_argument("--rates", default="500,1000")
ap.add_argument("--loads", default="0,1")
a = ap.parse_args()
KEYS = ("cycles", "missed_deadlines", "feedback_timeouts", "lateness_p99_us", "compute_median_us", "compute_p99_us",
        "mpc_step_median_us", "stop_reason")


def config_dir(exe: str, tmp: Path, rate: int) -> Path | None:
    if rate == 500:
        return None
    py = Path(exe).with_name("python")
    src = subprocess.run([str(py), "-c", "from cspr_hil.config import DEFAULT_CONFIG_DIR as d; print(d)"],
                         capture_output=True, text=True, cwd="/").stdout.strip() or \
        subprocess.run([str(py), "-c", "from cspr_hil.config import CONFIG_DIR as d; print(d)"], capture_output=True, text=True, cwd="/").stdout.strip()
    d = tmp / f"cfg-{abs(hash(exe))}"
    if not d.exists():
        shutil.copytree(src, d, ignore=shutil.ignore_patterns("examples"))
        p = d / "drives.toml"
        p.write_text(p.read_text().replace('velocity_source = "pdo"', 'velocity_source = "position-difference"'))
    return d


with tempfile.TemporaryDirectory() as tmp:
    for rate in map(int, a.rates.split(",")):
        for load in map(int, a.loads.split(",")):
            for exe in a.exes:
                cfg = config_dir(exe, Path(tmp), rate)
                cmd = [exe, "run", "--scenario", "circle", "--realtime", "--duration", str(a.duration), "--rate", str(rate), "--json"]
                cmd += ["--config", str(cfg)] if cfg else []
                hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(load)]
                try:
                    r = subprocess.run(cmd, capture_output=True, text=True, timeout=a.duration * 4 + 120, cwd="/")
                finally:
                    for h in hogs:
                        h.kill()
                        h.wait()
                try:
                    s = json.loads(r.stdout.strip().splitlines()[-1])
                except Exception:  # noqa: BLE001
                    print(f"{rate} Hz load {load} {exe}: exit {r.returncode}: {r.stderr.strip()[-300:]}")
                    continue
                row = {k: (round(s[k], 1) if isinstance(s.get(k), float) else s.get(k)) for k in KEYS}
                miss = 100.0 * (s.get("missed_deadlines") or 0) / max(s.get("cycles") or 1, 1)
                print(f"{rate} Hz, {load} busy, {exe}: exit {r.returncode}, missed {miss:.3f} %, {row}, "
                      f"realtime {s.get('realtime')}", flush=True)
