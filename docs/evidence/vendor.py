"""Issue 10: the EPOS4 example and an asymmetric rig against the default drive (lockstep), and a
run over a bus chosen only in bus.toml (udp_multicast, `cspr-hil emulate` as its own process).

    python docs/evidence/vendor.py [cspr-hil executable]
"""
from __future__ import annotations

import json
import random
import shutil
import signal
import subprocess
import sys
import tempfile
from pathlib import Path

from cspr_hil.config import DEFAULT_CONFIG_DIR

EXE = sys.argv[1] if len(sys.argv) > 1 else "cspr-hil"
EPOS4 = DEFAULT_CONFIG_DIR / "examples" / "epos4"


def run(scenario, config=None):
    cmd = [EXE, "run", "--scenario", scenario, "--lockstep", "--json"] + (["--config", str(config)] if config else [])
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    return json.loads(r.stdout.strip().splitlines()[-1])


def asymmetric(d: Path) -> Path:
    shutil.copytree(DEFAULT_CONFIG_DIR, d, ignore=shutil.ignore_patterns("examples"))
    p = d / "drives.toml"
    p.write_text(p.read_text().replace("[nodes.drive2]\nnode_id = 2", "[nodes.drive2]\nnode_id = 2\npolarity = \"inverted\"")
                 .replace("[nodes.drive3]\nnode_id = 3", "[nodes.drive3]\nnode_id = 3\ngear_ratio = 3.5"))
    (d / "emulator.toml").write_text((d / "emulator.toml").read_text() + '\n[drives.drive2]\nmounting = "inverted"\n'
                                     '[drives.drive3]\nparameters = { "6091:01" = 7, "6091:02" = 2 }\n')
    return d


def udp(d: Path, scenario):
    shutil.copytree(DEFAULT_CONFIG_DIR, d, ignore=shutil.ignore_patterns("examples"))
    group, port = f"239.74.{random.randint(0, 255)}.{random.randint(1, 254)}", random.randint(40000, 60000)
    p = d / "bus.toml"
    p.write_text(p.read_text().replace('interface = "virtual"', 'interface = "udp_multicast"')
                 .replace('channel = "cspr-hil"', f'channel = "{group}"').replace("emulate = true", "emulate = false")
                 .replace("[options]", f"[options]\nport = {port}"))
    emu = subprocess.Popen([EXE, "emulate", "--config", str(d), "--timing", "lockstep"], stdout=subprocess.DEVNULL,
                           stderr=subprocess.PIPE, text=True)
    try:
        print("  emulator process:", emu.stderr.readline().strip())
        return run(scenario, d)
    finally:
        emu.send_signal(signal.SIGINT)
        emu.wait(30)


def row(name, out, ref):
    lo, hi = out["tension_min_N"], out["tension_max_N"]
    print(f"  {name:28s} RMS {out['rms_contour_error_m']:.4e} m ({out['rms_contour_error_m'] / ref:.3f}x), "
          f"tensions {lo:.2f}..{hi:.2f} N, bounds held {out['tension_bounds_held']}, "
          f"profiles {[d['profile'] for d in out.get('drives', [])]}, stop {out['stop_reason']!r}")


with tempfile.TemporaryDirectory() as tmp:
    for sc in ("line", "circle"):
        print(sc)
        base = run(sc)
        ref = base["rms_contour_error_m"]
        row("default emulated drive", base, ref)
        row("EPOS4 (DCF) x3", run(sc, EPOS4), ref)
        row("drive2 inverted, drive3 3.5:1", run(sc, asymmetric(Path(tmp) / f"asym-{sc}")), ref)
        if sc == "line":
            out = udp(Path(tmp) / "udp", sc)
            row(f"udp_multicast {out['channel']}", out, ref)
            print(f"  interface {out['interface']}, emulated in-process {out['emulated']}")
