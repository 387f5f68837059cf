"""Run metrics: contour error (distance to the reference *path*), tracking error, tensions.

RMS is taken over the whole run, rests included, one sample per control cycle (facts.md).
"""
from __future__ import annotations

import numpy as np

from .references import Path

TENSION_TOLERANCE_N = 1e-3  # solver tolerance; well below the drive's torque resolution


def rms(x: np.ndarray) -> float:
    x = np.asarray(x, float)
    return float(np.sqrt(np.mean(x * x))) if x.size else float("nan")


def summarize(path: Path, position_m: np.ndarray, reference_m: np.ndarray, tension_cmd_N: np.ndarray,
              tension_actual_N: np.ndarray, t_min_N: float, t_max_N: float) -> dict:
    """The figures every run reports (all SI)."""
    contour = path.distance(position_m)
    tracking = np.linalg.norm(position_m - reference_m, axis=1)
    held = bool(np.all(tension_cmd_N >= t_min_N - TENSION_TOLERANCE_N) and np.all(tension_cmd_N <= t_max_N + TENSION_TOLERANCE_N))
    at_min = np.isclose(tension_cmd_N, t_min_N, atol=TENSION_TOLERANCE_N).any(axis=1)
    return {
        "steps": int(len(position_m)),
        "rms_contour_error_m": rms(contour),
        "max_contour_error_m": float(contour.max()),
        "rms_tracking_error_m": rms(tracking),
        "max_tracking_error_m": float(tracking.max()),
        "final_error_m": float(tracking[-1]),
        "tension_min_N": float(tension_cmd_N.min()),
        "tension_max_N": float(tension_cmd_N.max()),
        "tension_bounds_held": held,
        "cycles_at_lower_bound": int(at_min.sum()),
        "actual_tension_min_N": float(tension_actual_N.min()),
        "actual_tension_max_N": float(tension_actual_N.max()),
    }


def contour_errors(path: Path, position_m: np.ndarray) -> np.ndarray:
    return path.distance(position_m)
