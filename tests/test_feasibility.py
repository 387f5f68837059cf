"""The dynamic feasibility check before the start (control/trajectory.py check_reference):
Eq. 1 with the path's acceleration; a cable that would have to push is refused, naming the
time and the cable; tensions below T_min are warned about. ``sim`` refuses what ``run`` does."""
import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest

from cspr_hil.control.kinematics import tensions_for_acceleration, unit_vectors_batch
from cspr_hil.control.references import build_reference
from cspr_hil.control.trajectory import check_reference
from cspr_hil.errors import ReferenceWarning, TrajectoryError
from cspr_hil.executive.gateway import plan_run
from cspr_hil.executive.offline import run_offline

CLI = [sys.executable, "-m", "cspr_hil.cli"]
TS = 0.002


def _lemniscate(cfg, move_s):
    return dataclasses.replace(cfg.scenario("lemniscate"), move_s=move_s, name=f"lemniscate-{move_s:g}s")


def _tensions(cfg, sc):
    ref = build_reference(sc, cfg.rig.geometry.home_m)
    t = np.arange(int(round(ref.duration_s / TS)) + 1) * TS
    p, _, a = ref.sample(t)
    _, V = unit_vectors_batch(cfg.rig.anchors, p)
    return t, p, a, tensions_for_acceleration(V, cfg.rig.load.mass_kg, cfg.rig.gravity - a)


def test_a_3_s_lemniscate_is_refused_naming_time_and_cable(cfg):
    sc = _lemniscate(cfg, 3.0)
    t, p, a, T = _tensions(cfg, sc)
    first = np.flatnonzero(T.min(axis=1) < 0)[0]
    cable = int(np.argmin(T[first])) + 1
    assert T.min() == pytest.approx(-4.80, abs=0.01)          # the issue's -4.8 N
    with pytest.raises(TrajectoryError) as e:
        plan_run(cfg, sc, cfg.controller("mpc-ei"))
    msg = str(e.value)
    assert f"needs cable {cable} to push at t = {t[first]:.3f} s" in msg and "-4.80 N" in msg and "only pull" in msg
    with pytest.raises(TrajectoryError, match=f"needs cable {cable} to push"):
        run_offline(cfg, sc, cfg.controller("mpc-ei"))        # sim refuses what run refuses


def test_the_6_s_lemniscate_is_accepted_without_a_tension_warning(cfg):
    sc = cfg.scenario("lemniscate")
    _, _, _, T = _tensions(cfg, sc)
    assert T.min() > cfg.rig.cables.tension_min_N
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("error", ReferenceWarning)
        plan = plan_run(cfg, sc, cfg.controller("mpc-ei"))
    assert plan.reference_warnings == []


def test_tensions_below_t_min_are_warned_about_with_time_and_cable(cfg):
    """The circle: Eq. 1 with its acceleration needs 4.93 N < 5 N on cable 1 near its end."""
    sc = cfg.scenario("circle")
    t, p, a, T = _tensions(cfg, sc)
    low = np.flatnonzero(T.min(axis=1) < cfg.rig.cables.tension_min_N)
    worst = low[np.argmin(T[low].min(axis=1))]
    warns = check_reference(p, t, cfg.rig, acc=a)
    dyn = [w for w in warns if "below T_min" in w]
    assert len(dyn) == 1
    assert f"on {low.size} samples" in dyn[0] and f"{T[worst].min():.2f} N on cable {int(np.argmin(T[worst])) + 1}" in dyn[0]
    assert f"t = {t[worst]:.3f} s" in dyn[0] and "accepted" in dyn[0]
    with pytest.warns(ReferenceWarning, match="below T_min"):
        plan_run(cfg, sc, cfg.controller("mpc-ei"))


def test_a_cable_that_must_push_only_for_an_instant_is_refused(cfg):
    """A vertical drop faster than free fall needs every cable to push: refused at its first sample."""
    home = np.array(cfg.rig.geometry.home_m)
    t = np.arange(0, 0.2, TS)
    p = np.repeat(home[None], t.size, axis=0)
    a = np.zeros_like(p)
    a[40] = [0.0, 0.0, -12.0]                                  # 1.2 g down at t = 0.08 s
    with pytest.raises(TrajectoryError, match=r"needs cable \d to push at t = 0\.080 s"):
        check_reference(p, t, cfg.rig, acc=a)
    assert check_reference(p, t, cfg.rig) == []                # without the acceleration: static only


def test_tensions_above_t_max_are_warned_about(cfg):
    home = np.array(cfg.rig.geometry.home_m)
    t = np.arange(0, 0.1, TS)
    p = np.repeat(home[None], t.size, axis=0)
    a = np.zeros_like(p)
    a[10] = [0.0, 0.0, 90.0]                                   # 9 g up
    warns = check_reference(p, t, cfg.rig, acc=a)
    assert any("above T_max" in w and "t = 0.020 s" in w for w in warns)


def test_sim_cli_refuses_a_path_outside_the_box_like_run(tmp_path):
    sc = tmp_path / "far.toml"
    sc.write_text('kind = "line"\noffset_m = [0.0, 0.0, 0.8]\nmove_s = 2.0\n')   # up into z > -0.3
    for cmd in ("sim", "run"):
        r = subprocess.run(CLI + [cmd, "--scenario", str(sc), "--json", "--out", str(tmp_path / "out")] if cmd == "sim"
                           else CLI + [cmd, "--scenario", str(sc), "--lockstep", "--json"],
                           capture_output=True, text=True, timeout=120)
        # the line's end is outside the box: refused as a configuration error naming the file and the key
        assert r.returncode == 2, (cmd, r.stderr[-500:])
        assert "far.toml: offset_m" in r.stderr and "outside the workspace box" in r.stderr, cmd


def test_sim_cli_reports_the_warnings(tmp_path):
    r = subprocess.run(CLI + ["sim", "--scenario", "circle", "--json", "--out", str(tmp_path)], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-1000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    assert any("below T_min" in w for w in out["reference_warnings"])
