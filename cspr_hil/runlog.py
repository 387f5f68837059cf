"""Preallocated per-cycle record of a run (offline or gateway).

The control cycle writes row ``k`` of these arrays and then publishes ``k`` (``count``); it
never resizes anything. Readers (metrics at the end, telemetry live, CSV/NPZ export) only read
rows below ``count``. Rows once published are never modified.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


@dataclass
class RunLog:
    capacity: int
    t_s: np.ndarray = field(init=False)
    position_m: np.ndarray = field(init=False)
    velocity_m_s: np.ndarray = field(init=False)
    reference_m: np.ndarray = field(init=False)
    tension_cmd_N: np.ndarray = field(init=False)
    tension_actual_N: np.ndarray = field(init=False)
    torque_cmd_Nm: np.ndarray = field(init=False)
    motor_angle_rad: np.ndarray = field(init=False)
    motor_speed_rad_s: np.ndarray = field(init=False)
    mpc_step_us: np.ndarray = field(init=False)
    qp_status: np.ndarray = field(init=False)
    # gateway-only (zeros offline)
    lateness_us: np.ndarray = field(init=False)
    compute_us: np.ndarray = field(init=False)
    feedback_us: np.ndarray = field(init=False)        # SYNC sent -> last feedback sample in
    slack_us: np.ndarray = field(init=False)
    missed_deadlines: np.ndarray = field(init=False)   # running count
    feedback_timeouts: np.ndarray = field(init=False)  # running count
    drive_state: np.ndarray = field(init=False)        # drivers.cia402.STATE_CODE per drive
    count: int = 0

    def __post_init__(self):
        n = int(self.capacity)
        z3 = lambda: np.zeros((n, 3))  # noqa: E731
        self.t_s = np.zeros(n)
        self.position_m = z3()
        self.velocity_m_s = z3()
        self.reference_m = z3()
        self.tension_cmd_N = z3()
        self.tension_actual_N = z3()
        self.torque_cmd_Nm = z3()
        self.motor_angle_rad = z3()
        self.motor_speed_rad_s = z3()
        self.mpc_step_us = np.zeros(n)
        self.qp_status = np.zeros(n, dtype=np.int32)
        self.lateness_us = np.zeros(n)
        self.compute_us = np.zeros(n)
        self.feedback_us = np.zeros(n)
        self.slack_us = np.zeros(n)
        self.missed_deadlines = np.zeros(n, dtype=np.int64)
        self.feedback_timeouts = np.zeros(n, dtype=np.int64)
        self.drive_state = np.zeros((n, 3), dtype=np.int16)

    ARRAYS = ("t_s", "position_m", "velocity_m_s", "reference_m", "tension_cmd_N", "tension_actual_N",
              "torque_cmd_Nm", "motor_angle_rad", "motor_speed_rad_s", "mpc_step_us", "qp_status",
              "lateness_us", "compute_us", "feedback_us", "slack_us", "missed_deadlines", "feedback_timeouts", "drive_state")

    def view(self, name: str) -> np.ndarray:
        """The published rows of one array (no copy)."""
        return getattr(self, name)[: self.count]

    def save_npz(self, path: str | Path, **extra) -> Path:
        path = Path(path)
        np.savez_compressed(path, **{k: self.view(k) for k in self.ARRAYS}, **extra)
        return path

    def save_csv(self, path: str | Path) -> Path:
        path = Path(path)
        cols, names = [], []
        for k in self.ARRAYS:
            a = self.view(k)
            if a.ndim == 1:
                cols.append(a[:, None].astype(float)); names.append(k)
            else:
                cols.append(a.astype(float))
                names += [f"{k}[{i}]" for i in range(a.shape[1])]
        np.savetxt(path, np.hstack(cols), delimiter=",", header=",".join(names), comments="", fmt="%.9g")
        return path
