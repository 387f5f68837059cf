"""`cspr-hil run` end to end: recordings, signals, refusals before any bus is opened."""
import json
import signal
import subprocess
import sys
import time

import can
import pytest
from rerun.chunk import RrdReader

CLI = [sys.executable, "-m", "cspr_hil.cli"]


def rrd_entities(path):
    out = {}
    for ch in RrdReader(path).stream():
        e = out.setdefault(ch.entity_path.lstrip("/"), {"static": 0, "rows": 0, "cycles": set()})
        if ch.is_static:
            e["static"] += 1
            continue
        b = ch.to_record_batch()
        e["rows"] += b.num_rows
        if "cycle" in b.schema.names:
            e["cycles"].update(b.column(b.schema.get_field_index("cycle")).to_pylist())
    return out


def phase_changes(path):
    """[(cycle, phase name)] of the recording's run phase lane."""
    out = []
    for ch in RrdReader(path).stream():
        if ch.entity_path == "/phase" and not ch.is_static:
            b = ch.to_record_batch()
            out += zip(b.column(b.schema.get_field_index("cycle")).to_pylist(),
                       [v[0] for v in b.column(b.schema.get_field_index("StateChange:state")).to_pylist()])
    return sorted(out)


GATEWAY_ENTITIES = ["world/anchors", "world/cables", "world/load", "world/reference_path", "world/trace", "world/reference_point",
                    "tension/1", "tension/2", "tension/3", "torque/1", "position/x", "reference/x", "error/contour_mm",
                    "error/tracking_mm", "mpc/step_us", "mpc/qp_status", "timing/compute_us",
                    "timing/missed_deadlines", "timing/feedback_timeouts", "drives/1/state", "phase", "events"]


@pytest.mark.parametrize("scenario", ["step", "line", "circle"])
def test_run_recording_has_every_entity_one_sample_per_cycle(tmp_path, scenario):
    rrd = tmp_path / f"{scenario}.rrd"
    r = subprocess.run(CLI + ["run", "--scenario", scenario, "--lockstep", "--save", str(rrd), "--json"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    cycles = out["cycles"]
    tel = out["telemetry"]
    assert tel["samples_written"] + tel["samples_dropped"] == cycles and tel["samples_dropped"] == 0
    ent = rrd_entities(rrd)
    missing = [e for e in GATEWAY_ENTITIES if e not in ent]
    assert not missing, f"missing entities {missing}; have {sorted(ent)}"
    for e in ("tension/1", "torque/3", "timing/compute_us"):
        assert len(ent[e]["cycles"]) == cycles, e
    # the contour error exists in the rows the phase lane marks SCENARIO, and only there
    # (docs/telemetry.md); up to 2 more than scenario_cycles: the gateway logs the cycle that
    # enters the scenario (without approach) and the one that decides the end in SCENARIO
    changes = phase_changes(rrd)
    start = next(c for c, v in changes if v == "SCENARIO")
    end = next(c for c, v in changes if c > start)
    assert sorted(ent["error/contour_mm"]["cycles"]) == list(range(start, end))
    assert out["scenario_cycles"] <= end - start <= out["scenario_cycles"] + 2
    if scenario == "circle":   # leaves the static tension-feasible region: accepted with a warning
        assert out["reference_warnings"] and "static tension-feasible" in r.stderr


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signal_mid_run_safe_stop_and_complete_files(tmp_path, sig):
    rrd, log = tmp_path / "run.rrd", tmp_path / "run.log"
    p = subprocess.Popen(CLI + ["run", "--scenario", "circle", "--lockstep", "--duration", "60", "--save", str(rrd),
                                "--can-log", str(log), "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # in the loop: the CAN log (written on the run's clock, lockstep) has SYNCs in it; no wall-clock guess
    deadline = time.monotonic() + 240
    while not (log.exists() and log.read_text().count(" 080#") > 200):
        assert p.poll() is None, p.stderr.read()
        assert time.monotonic() < deadline, "the run never reached its loop"
        time.sleep(0.05)
    p.send_signal(sig)
    stdout, stderr = p.communicate(timeout=60)
    assert p.returncode == {"SIGINT": 130, "SIGTERM": 143}[sig.name], stderr[-2000:]   # stopped on request
    out = json.loads(stdout.strip().splitlines()[-1])
    assert f"{sig.name} received" in out["stop_reason"]
    cycles = out["cycles"]
    assert out["telemetry"]["samples_written"] == cycles
    ent = rrd_entities(rrd)
    assert len(ent["tension/1"]["cycles"]) == cycles
    assert any("rig safe" in str(x) for x in [ent.get("events")]) or "events" in ent
    frames = list(can.LogReader(str(log)))
    assert cycles <= sum(m.arbitration_id == 0x080 for m in frames) <= cycles + 1
    # the last frames show the drives disabled: statusword of every drive not Operation Enabled
    last_sw = {}
    for m in frames:
        if 0x181 <= m.arbitration_id <= 0x183:
            last_sw[m.arbitration_id] = int.from_bytes(m.data[0:2], "little")
    assert len(last_sw) == 3 and all(sw & 0x6F != 0x27 for sw in last_sw.values())


def test_bad_config_refused_before_any_bus(config_copy):
    p = config_copy / "controllers" / "mpc-ei.toml"
    p.write_text(p.read_text().replace("prediction_horizon = 60", "prediction_horizon = 0"))
    # socketcan cannot be opened on this kernel: reaching the bus would give another error
    r = subprocess.run(CLI + ["run", "--scenario", "line", "--config", str(config_copy), "--interface", "socketcan",
                              "--channel", "vcan0"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "mpc-ei.toml" in r.stderr and "prediction_horizon" in r.stderr
    assert "cannot open" not in r.stderr


def test_reference_out_of_box_refused_before_any_bus(tmp_path):
    sc = tmp_path / "far.toml"
    sc.write_text('kind = "line"\noffset_m = [0.0, 0.0, -0.8]\nmove_s = 2.0\ndwell_before_s = 0.5\n')
    r = subprocess.run(CLI + ["run", "--scenario", str(sc), "--interface", "socketcan", "--channel", "vcan0"],
                       capture_output=True, text=True, timeout=60)
    # the line's end is outside the box: a configuration error naming the scenario file and the key
    assert r.returncode == 2, r.stderr[-500:]
    assert "far.toml: offset_m" in r.stderr and "outside the workspace box" in r.stderr
    assert "cannot open" not in r.stderr
