"""Bad configuration is refused with the file and key named; nothing else happens."""
import os
import re
import subprocess
import sys

import pytest

from cspr_hil.config import load_config
from cspr_hil.errors import ConfigError

# (file, regex to replace, replacement, expected key in the message)
BAD = [
    ("rig.toml", r"mass_kg = 2.94", "mass_kg = 2.94\ncolour = 'red'", "load.colour"),           # unknown key
    ("rig.toml", r"mass_kg = 2.94", "", "load.mass_kg"),                                          # missing key
    ("rig.toml", r"mass_kg = 2.94", "mass_kg = 'heavy'", "load.mass_kg"),                          # wrong type
    ("rig.toml", r"mass_kg = 2.94", "mass_kg = -2.94", "load.mass_kg"),                            # impossible value
    ("rig.toml", r"tension_min_N = 5.0", "tension_min_N = 150.0", "cables.tension_min_N"),       # T_min >= T_max
    ("rig.toml", r"anchors_m = .*", "anchors_m = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]]", "geometry.anchors_m"),  # collinear
    ("rig.toml", r"anchors_m = .*", "anchors_m = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]", "geometry.anchors_m"),  # wrong shape
    ("rig.toml", r"home_m = .*", "home_m = [0.0, 0.311, -3.0]", "geometry.home_m"),               # home outside the box
    ("rig.toml", r"drum_radius_m = .*", "drum_radius_m = [0.036, 0.0, 0.036]", "motors.drum_radius_m"),
    ("controllers/mpc-ei.toml", r"control_horizon = 1", "control_horizon = 61", "control_horizon"),  # N_c > N_p
    ("controllers/mpc-ei.toml", r"solver = \"piqp\"", "solver = \"cvxpy\"", "solver"),
    ("drives.toml", r"node_ids = .*", "node_ids = [1, 2, 2]", "node_ids"),                         # duplicate ids
    ("drives.toml", r"heartbeat_consumer_ms = \d+", "heartbeat_consumer_ms = 10", "heartbeat_consumer_ms"),
    ("bus.toml", r"interface = \"virtual\"", "interface = \"carrier-pigeon\"", "interface"),        # unknown interface
    ("bus.toml", r"bitrate = 1000000", "bitrate = 5000000", "bitrate"),
    ("rig.toml", r"\[load\]", "[load", ""),                                                        # unreadable TOML
    ("scenarios/line.toml", r"move_s = 3.0", "move_s = 0.0", "move_s"),
]


@pytest.mark.parametrize("file,pattern,repl,key", BAD, ids=[f"{b[0]}:{b[3] or 'syntax'}" for b in BAD])
def test_bad_config_refused_naming_file_and_key(config_copy, file, pattern, repl, key):
    path = config_copy / file
    text = path.read_text()
    new = re.sub(pattern, repl, text, count=1)
    assert new != text
    path.write_text(new)
    with pytest.raises(ConfigError) as ei:
        load_config(config_copy)
    e = ei.value
    assert e.file.endswith(file)
    assert e.key == key
    assert file.split("/")[-1] in str(e) and key in str(e)


def test_missing_file_named(config_copy):
    (config_copy / "drives.toml").unlink()
    with pytest.raises(ConfigError, match="drives.toml.*not found"):
        load_config(config_copy)


def test_unreadable_file_named(config_copy):
    if os.geteuid() == 0:
        (config_copy / "bus.toml").unlink()
        (config_copy / "bus.toml").mkdir()  # root reads any file: make it a directory instead
    else:
        (config_copy / "bus.toml").chmod(0)
    with pytest.raises(ConfigError, match="bus.toml"):
        load_config(config_copy)


def test_shipped_config_is_the_paper(cfg):
    assert cfg.rig.load.mass_kg == 2.94
    assert cfg.rig.motors.inertia_kgm2 == (2.6e-5,) * 3
    cc = cfg.controller("mpc-ei")
    assert (cc.period_s, cc.prediction_horizon, cc.control_horizon, cc.weight_output, cc.weight_increment) == (0.002, 60, 1, 1.0, 1e-3)
    assert cfg.controller("classical").weight_increment == 1e-5
    assert set(cfg.scenarios) >= {"step", "line", "circle"}


def test_config_is_immutable(cfg):
    with pytest.raises(Exception):
        cfg.rig.load.mass_kg = 3.0


def test_cli_exits_nonzero_naming_file_and_key(config_copy):
    p = config_copy / "rig.toml"
    p.write_text(p.read_text().replace("mass_kg = 2.94", "mass_kg = -1"))
    r = subprocess.run([sys.executable, "-m", "cspr_hil.cli", "sim", "--scenario", "line", "--config", str(config_copy), "--out", str(config_copy / "out")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "rig.toml" in r.stderr and "load.mass_kg" in r.stderr
    assert not (config_copy / "out").exists()
