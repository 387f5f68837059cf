"""Benchmarks for ``cspr-hil bench`` (figures from one run; never pass/fail thresholds)."""
from __future__ import annotations

import dataclasses
import time

import numpy as np

from .config import Config
from .mpc import MpcEi, prediction_matrices
from .offline import Trajectory, rig_kinematics, run_offline
from .qp import make_solver
from .references import build_reference


def _pct(a) -> dict:
    a = np.asarray(a, float)
    return {"median_us": float(np.median(a)), "p99_us": float(np.percentile(a, 99)), "max_us": float(a.max())}


class NaiveMpcEi(MpcEi):
    """A direct reading of Eq. 16-18: F and Phi(p) rebuilt every step from matrix powers of A
    and B(p), the full 3N_p x 3N_p weight R_Y, H and f formed from them. Same QP, same solver."""

    def step(self, k, p, v):
        t0 = time.perf_counter_ns()
        chi = self.measure(p, v)
        Gp = self.input_gain(p)
        B = self.B0 @ Gp                                   # B(p), Eq. 15
        F, Phi = prediction_matrices(self.A, B, self.C, self.Np, self.Nc)   # Eq. 17
        RY = self.cfg.weight_output * np.eye(3 * self.Np)
        Ydes = self.Fdes @ self._ref_pos[min(k, self._n - 1)]               # Eq. 19
        self.H[:, :] = Phi.T @ RY @ Phi + self.Rw
        self.c[:] = -(Phi.T @ RY @ (Ydes - F @ chi))
        self.x_l[:] = self.t_min - self.t_fb
        self.x_u[:] = self.t_max - self.t_fb
        self._kk = min(k, self._n - 1)
        return self._solve(t0)

    def prepare(self, ref_pos, ref_acc):
        super().prepare(ref_pos, ref_acc)
        self._ref_pos = np.asarray(ref_pos, float)


def bench_mpc(cfg: Config, scenario: str = "circle", controller: str = "mpc-ei", repeats: int = 3) -> dict:
    """Median/p99 of one MPC step along the poses of a closed-loop run: fast vs naive vs Hildreth."""
    cc = cfg.controller(controller)
    run = run_offline(cfg, cfg.scenario(scenario), cc)
    P, Vv = run.log.view("position_m"), run.log.view("velocity_m_s")
    kin = rig_kinematics(cfg)
    traj = Trajectory.sample(build_reference(cfg.scenario(scenario), cfg.rig.geometry.home_m), cc.period_s, kin, cc.prediction_horizon)
    out = {}
    for label, cls, solver in (("fast", MpcEi, "piqp"), ("naive", NaiveMpcEi, "piqp"), ("hildreth", MpcEi, "hildreth")):
        c2 = dataclasses.replace(cc, solver=solver)
        times = []
        for _ in range(repeats):
            ctrl = cls(c2, cfg.rig)
            ctrl.prepare(traj.pos, traj.acc)
            ctrl.reset(P[0], Vv[0], run.log.tension_cmd_N[0])
            for k in range(len(P)):
                t0 = time.perf_counter_ns()
                ctrl.step(k, P[k], Vv[k])
                times.append((time.perf_counter_ns() - t0) / 1e3)
        out[label] = _pct(times)
    f, nv, h = out["fast"], out["naive"], out["hildreth"]
    return {
        "mpc_step_median_us": f["median_us"],
        "mpc_step_p99_us": f["p99_us"],
        "mpc_step_fraction_of_Ts": f["median_us"] * 1e-6 / cc.period_s,
        "mpc_step_p99_fraction_of_Ts": f["p99_us"] * 1e-6 / cc.period_s,
        "mpc_step_naive_median_us": nv["median_us"],
        "mpc_step_naive_p99_us": nv["p99_us"],
        "speedup_vs_naive": nv["median_us"] / f["median_us"],
        "hildreth_step_median_us": h["median_us"],
        "hildreth_step_p99_us": h["p99_us"],
        "sim_realtime_factor": run.metrics["realtime_factor"],
        "prediction_horizon": cc.prediction_horizon,
    }


def compare_solvers(cfg: Config, scenario: str, controller: str = "mpc-ei") -> dict:
    """Solve the very QP of every step of a PIQP-driven run with Hildreth too; and run the whole
    scenario Hildreth-driven. Returns the largest tension difference and the RMS ratio."""
    cc = cfg.controller(controller)
    sc = cfg.scenario(scenario)
    kin = rig_kinematics(cfg)
    traj = Trajectory.sample(build_reference(sc, cfg.rig.geometry.home_m), cc.period_s, kin, cc.prediction_horizon)
    piqp_run = run_offline(cfg, sc, dataclasses.replace(cc, solver="piqp"))
    P, Vv = piqp_run.log.view("position_m"), piqp_run.log.view("velocity_m_s")
    ctrl = MpcEi(dataclasses.replace(cc, solver="piqp"), cfg.rig)
    hild = make_solver("hildreth", ctrl.n, ctrl.Gsum)
    ctrl.prepare(traj.pos, traj.acc)
    ctrl.reset(P[0], Vv[0], piqp_run.log.tension_cmd_N[0])
    max_diff, active = 0.0, 0
    for k in range(len(P)):
        res = ctrl.step(k, P[k], Vv[k])
        # the same QP (H, c, bounds are still in the controller's buffers)
        hild.solve(ctrl.H, ctrl.c, ctrl.x_l, ctrl.x_u, ctrl.h_l, ctrl.h_u)
        t_h = ctrl._tff[ctrl._kk] + (ctrl.t_fb - ctrl.d_t_fb_last) + hild.x[0:3]
        max_diff = max(max_diff, float(np.abs(t_h - res.tension_N).max()))
        active += int(hild.iterations > 0)
    hrun = run_offline(cfg, sc, dataclasses.replace(cc, solver="hildreth"))
    a, b = piqp_run.metrics["rms_contour_error_m"], hrun.metrics["rms_contour_error_m"]
    return {"scenario": scenario, "max_tension_diff_N": max_diff, "steps_with_active_bounds": active,
            "rms_contour_piqp_m": a, "rms_contour_hildreth_m": b, "rms_relative_diff": abs(b - a) / a}
