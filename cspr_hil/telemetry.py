"""Live telemetry of a run in rerun (rerun-sdk 0.41).

The control cycle writes row ``k`` of a :class:`~cspr_hil.runlog.RunLog` and calls
:meth:`Telemetry.publish` (one attribute store: no lock, no allocation, no I/O). A thread of
this module wakes every ``tick_s``, reads the new rows from the RunLog and sends them with
``rr.send_columns``: time series at control rate (one sample per cycle), 3D scene at
``rate_3d_hz``. If it falls more than ``max_lag_rows`` behind, the oldest rows are skipped and
counted as dropped; the cycle never waits for it.

Entity tree: ``world/`` (anchors, cables, load, reference path, trace, reference point,
workspace), ``tension/``, ``torque/``, ``position/``, ``reference/``, ``velocity/``,
``motor/``, ``error/``, ``mpc/``, ``events``; gateway only: ``timing/``, ``drives/{i}/state``.
Timelines: ``time`` (duration, from ``log.t_s``) and ``cycle`` (row index).
"""
from __future__ import annotations

import argparse
import atexit
import collections
import logging
import math
import os
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb

from drivers.cia402 import STATE_CODE, State

from .config import RigConfig
from .errors import CsprError
from .runlog import RunLog

__all__ = ["Telemetry", "TelemetryError", "add_arguments", "from_args", "view_recording",
           "contour_distance", "bench_publish_cost", "rerun_executable"]

_log = logging.getLogger(__name__)

DEFAULT_GRPC_PORT = 9876
DEFAULT_WEB_PORT = 9090
LOOPBACK = "127.0.0.1"

# Drive state lane: raw value = the State's text, in STATE_CODE order.
_STATES = sorted(STATE_CODE, key=STATE_CODE.get)
_STATE_COLORS = {
    State.NOT_READY_TO_SWITCH_ON: 0x9E9E9EFF,
    State.SWITCH_ON_DISABLED: 0x607D8BFF,
    State.READY_TO_SWITCH_ON: 0x42A5F5FF,
    State.SWITCHED_ON: 0x26C6DAFF,
    State.OPERATION_ENABLED: 0x4CAF50FF,
    State.QUICK_STOP_ACTIVE: 0xFFA726FF,
    State.FAULT_REACTION_ACTIVE: 0xEF5350FF,
    State.FAULT: 0xB71C1CFF,
    State.UNKNOWN: 0x424242FF,
}
_AXIS_COLORS = ((230, 80, 80), (80, 200, 80), (80, 140, 240))  # x/1 red, y/2 green, z/3 blue
_LEVELS = {"TRACE", "DEBUG", "INFO", "WARN", "ERROR", "CRITICAL"}

# Tension colormap: slack blue -> green -> yellow -> red at T_max.
_CMAP_STOPS = np.array([0.0, 0.35, 0.7, 1.0])
_CMAP_RGB = np.array([[40, 90, 230], [40, 200, 90], [240, 220, 40], [230, 40, 40]], dtype=float)


class _ArrowBatch:
    """A ready pyarrow array as a rerun ComponentBatchLike."""

    __slots__ = ("array",)

    def __init__(self, array):
        self.array = array

    def as_arrow_array(self):
        return self.array


_SCALARS = rr.Scalars.descriptor_scalars()


class TelemetryError(CsprError):
    """Telemetry could not be set up (bad flag combination, viewer or server not starting)."""


# ---------------------------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add rerun's usual flags (``rr.script_add_args``) plus ``--viewer`` and the serve address."""
    group = parser.add_argument_group(
        "live telemetry (rerun)",
        "No telemetry unless one of --viewer, --connect/--url, --save, --serve, --stdout is given "
        "(rerun's own examples spawn a viewer by default; a gateway often runs headless). "
        "Sinks may be combined, e.g. --viewer --save run.rrd (--stdout stands alone).")
    rr.script_add_args(group)
    group.add_argument("--viewer", action="store_true",
                       help=f"spawn a local rerun viewer (its server bound to {LOOPBACK}; reuses one "
                            f"already listening on port {DEFAULT_GRPC_PORT})")
    group.add_argument("--serve-bind", default=LOOPBACK, metavar="ADDR",
                       help=f"address the --serve gRPC and web servers listen on (default {LOOPBACK}; "
                            "0.0.0.0 exposes the run to the whole network)")
    group.add_argument("--serve-port", type=int, default=DEFAULT_GRPC_PORT, metavar="PORT",
                       help=f"gRPC port of --serve (default {DEFAULT_GRPC_PORT})")
    group.add_argument("--serve-web-port", type=int, default=DEFAULT_WEB_PORT, metavar="PORT",
                       help=f"web viewer port of --serve (default {DEFAULT_WEB_PORT}); with --headless "
                            "no browser is opened")


def wants_telemetry(args: argparse.Namespace) -> bool:
    """True if the parsed flags ask for any telemetry sink."""
    return bool(getattr(args, "viewer", False) or getattr(args, "connect", False) or getattr(args, "url", None)
                or getattr(args, "save", None) or getattr(args, "serve", False) or getattr(args, "stdout", False))


def from_args(args: argparse.Namespace, *, application_id: str = "cspr_hil", recording_name: str,
              rig: RigConfig, log: RunLog, reference_path_m: np.ndarray, tension_min_N: float,
              tension_max_N: float, period_s: float, gateway: bool,
              contour_error: Callable[[np.ndarray], np.ndarray] | None = None,
              max_lag_rows: int | None = None, tick_s: float = 0.05) -> Telemetry | None:
    """Build a :class:`Telemetry` with the sinks the flags name, or None if they name none.

    ``max_lag_rows`` defaults to 2 s of cycles for the gateway and to unbounded offline (a
    simulation may run faster than real time; nothing needs protecting there).
    Raises TelemetryError for contradictory flags or a server that does not come up.
    """
    if not wants_telemetry(args):
        return None
    _check_inputs(reference_path_m, tension_min_N, tension_max_N, period_s)
    if args.stdout and (args.viewer or args.connect or args.url or args.save or args.serve):
        raise TelemetryError("--stdout writes the recording to standard output and cannot be combined with "
                             "--viewer/--connect/--url/--save/--serve; drop one of them")
    if args.viewer and args.headless:
        raise TelemetryError("--viewer and --headless contradict each other; use --save FILE.rrd or --serve "
                             "--headless on a machine without a display")

    rec = rr.RecordingStream(application_id, recording_id=uuid.uuid4())
    processes: list[subprocess.Popen] = []
    try:
        if args.stdout:
            rec.stdout()
        else:
            sinks: list = []
            if args.viewer:
                _ensure_viewer(DEFAULT_GRPC_PORT)
                sinks.append(rr.GrpcSink(_proxy_url(LOOPBACK, DEFAULT_GRPC_PORT)))
            if args.connect or args.url:
                url = args.url or _proxy_url(LOOPBACK, DEFAULT_GRPC_PORT)
                if not args.viewer or url != _proxy_url(LOOPBACK, DEFAULT_GRPC_PORT):
                    sinks.append(rr.GrpcSink(url))
            if args.serve:
                processes.append(_start_server(args.serve_bind, args.serve_port, args.serve_web_port, not args.headless))
                host = LOOPBACK if args.serve_bind in ("0.0.0.0", "::", "") else args.serve_bind
                sinks.append(rr.GrpcSink(_proxy_url(host, args.serve_port)))
            if args.save:
                Path(args.save).expanduser().resolve().parent.mkdir(parents=True, exist_ok=True)
                sinks.append(rr.FileSink(str(Path(args.save).expanduser())))
            rec.set_sinks(*sinks)
        rec.send_recording_name(recording_name)
    except BaseException:
        for p in processes:
            _terminate(p)
        raise
    if max_lag_rows is None:
        max_lag_rows = max(64, int(math.ceil(2.0 / period_s))) if gateway else max(1, int(log.capacity))
    return Telemetry(rec, rig=rig, log=log, reference_path_m=reference_path_m, tension_min_N=tension_min_N,
                     tension_max_N=tension_max_N, period_s=period_s, gateway=gateway,
                     contour_error=contour_error, max_lag_rows=max_lag_rows, tick_s=tick_s, processes=processes)


def _check_inputs(reference_path_m, tension_min_N: float, tension_max_N: float, period_s: float) -> np.ndarray:
    if not tension_min_N < tension_max_N:
        raise TelemetryError(f"tension bounds must satisfy T_min < T_max, got {tension_min_N} and {tension_max_N}")
    if not (period_s > 0 and math.isfinite(period_s)):
        raise TelemetryError(f"period_s must be positive, got {period_s}")
    path = np.asarray(reference_path_m, dtype=float)
    if path.ndim != 2 or path.shape[1] != 3 or path.shape[0] < 1 or not np.all(np.isfinite(path)):
        raise TelemetryError(f"reference_path_m must be a finite (n, 3) polyline, got shape {path.shape}")
    return path


# ---------------------------------------------------------------------------------------------
# Geometry helper (off the hot path)
# ---------------------------------------------------------------------------------------------
class PolylineDistance:
    """Distance of points to a fixed polyline (m, 3), projecting onto its segments (exact).

    Segments are pruned with a lower bound (nearest-endpoint distance minus half the segment
    length) against the nearest-vertex distance, then projected exactly.
    """

    def __init__(self, path_m: np.ndarray):
        v = np.atleast_2d(np.asarray(path_m, dtype=float))
        if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] < 1:
            raise ValueError(f"path must be an (m, 3) polyline, got shape {v.shape}")
        self.v = v
        self.vv = np.einsum("ij,ij->i", v, v)
        self.a = v[:-1]
        self.d = v[1:] - v[:-1]
        dd = np.einsum("ij,ij->i", self.d, self.d)
        self.inv = np.divide(1.0, dd, out=np.zeros_like(dd), where=dd > 0.0)
        self.half = 0.5 * np.sqrt(dd)

    def __call__(self, points_m: np.ndarray, block: int = 256) -> np.ndarray:
        p = np.atleast_2d(np.asarray(points_m, dtype=float))
        if p.shape[0] <= block:
            return self._block(p)
        return np.concatenate([self._block(p[i:i + block]) for i in range(0, p.shape[0], block)])

    def _block(self, p: np.ndarray) -> np.ndarray:
        if p.shape[0] == 0:
            return np.zeros(0)
        d2 = np.einsum("ij,ij->i", p, p)[:, None] - 2.0 * (p @ self.v.T) + self.vv[None, :]
        dv = np.sqrt(np.maximum(d2, 0.0))
        if self.v.shape[0] == 1:
            return np.linalg.norm(p - self.v[0], axis=1)
        ub = dv.min(axis=1)
        lb = np.minimum(dv[:, :-1], dv[:, 1:]) - self.half[None, :]
        bi, sj = np.nonzero(lb <= ub[:, None] + 1e-6)
        q = p[bi] - self.a[sj]
        ds = self.d[sj]
        t = np.clip(np.einsum("ij,ij->i", q, ds) * self.inv[sj], 0.0, 1.0)
        r = q - t[:, None] * ds
        dist2 = np.einsum("ij,ij->i", r, r)
        starts = np.searchsorted(bi, np.arange(p.shape[0]))
        return np.sqrt(np.minimum.reduceat(dist2, starts))


def contour_distance(points_m: np.ndarray, path_m: np.ndarray) -> np.ndarray:
    """Distance of each point (n, 3) to the polyline ``path_m`` (m, 3), projecting onto segments."""
    return PolylineDistance(path_m)(points_m)


def _tension_colors(t_N: np.ndarray, t_min_N: float, t_max_N: float) -> np.ndarray:
    """uint8 RGB for tensions, linear between T_min and T_max (clipped)."""
    x = np.clip((np.asarray(t_N, dtype=float) - t_min_N) / (t_max_N - t_min_N), 0.0, 1.0).ravel()
    rgb = np.stack([np.interp(x, _CMAP_STOPS, _CMAP_RGB[:, c]) for c in range(3)], axis=1)
    return rgb.astype(np.uint8)


# ---------------------------------------------------------------------------------------------
# The telemetry object
# ---------------------------------------------------------------------------------------------
class Telemetry:
    """Streams a RunLog to rerun from its own thread. Build it with :func:`from_args`.

    Life cycle: ``start()`` (static data, blueprint, thread), ``publish(k)`` once per cycle,
    ``event(...)`` on faults / stop, ``close()`` (drain, flush, finalise the file). Usable as a
    context manager; close() is also registered with atexit until it has run.
    """

    def __init__(self, recording: rr.RecordingStream, *, rig: RigConfig, log: RunLog,
                 reference_path_m: np.ndarray, tension_min_N: float, tension_max_N: float,
                 period_s: float, gateway: bool,
                 contour_error: Callable[[np.ndarray], np.ndarray] | None = None,
                 max_lag_rows: int | None = None, tick_s: float = 0.05, rate_3d_hz: float = 30.0,
                 processes: list[subprocess.Popen] | tuple = ()):
        path = _check_inputs(reference_path_m, tension_min_N, tension_max_N, period_s)
        self.rec = recording
        self.rig = rig
        self.log = log
        self.reference_path_m = path
        self.tension_min_N = float(tension_min_N)
        self.tension_max_N = float(tension_max_N)
        self.period_s = float(period_s)
        self.gateway = bool(gateway)
        self._contour = contour_error if contour_error is not None else PolylineDistance(path)
        self.max_lag_rows = int(max_lag_rows) if max_lag_rows is not None else max(64, int(math.ceil(2.0 / period_s)))
        self.tick_s = float(tick_s)
        self.dt_3d_s = 1.0 / float(rate_3d_hz)
        self.max_batch_rows = 4096
        self._processes = list(processes)
        self._anchors = rig.anchors.astype(np.float32)

        self._head = -1                 # last row published by the cycle (hot path writes it)
        self._next = 0                  # first row not yet sent or dropped (worker only)
        self._last_3d_row = -1
        self._last_3d_bin: int | None = None
        self._first_bounds = True
        self._last_state: list[int | None] = [None, None, None]
        self._events: collections.deque = collections.deque(maxlen=10_000)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._started = False
        self._closed = False
        self.samples_written = 0
        self.samples_dropped = 0
        self.events_written = 0
        self.batches = 0
        self.send_time_s = 0.0
        self.error: str | None = None

    # -- life cycle ------------------------------------------------------------------------
    def start(self) -> None:
        """Send the static data and the blueprint once, then start the sending thread."""
        with self._lock:
            if self._started or self._closed:
                return
            self._started = True
            try:
                self._send_static()
            except Exception as e:  # a broken sink must not stop the run
                self._fail(e)
            self._thread = threading.Thread(target=self._run, name="cspr-telemetry", daemon=True)
            self._thread.start()
            atexit.register(self.close)

    def publish(self, k: int) -> None:
        """Hot path: row ``k`` of the RunLog is final. O(1), no lock, no allocation, never raises."""
        self._head = k

    def event(self, t_s: float, text: str, level: str = "INFO") -> None:
        """Queue a text event (fault, stop reason) at run time ``t_s``; sent by the thread. Never raises."""
        try:
            lvl = str(level).upper()
            self._events.append((float(t_s), str(text), lvl if lvl in _LEVELS else "INFO"))
        except Exception:  # noqa: BLE001 - an event must never break the caller
            pass

    def close(self) -> dict:
        """Drain the rows and events still pending, flush and close the sinks; idempotent, never raises.

        Returns ``{"samples_written", "samples_dropped", "cycles", "events_written", "batches",
        "send_time_s", "error"}``; samples_written + samples_dropped == cycles.
        """
        with self._lock:
            if self._closed:
                return self.stats()
            self._closed = True
        try:
            atexit.unregister(self.close)
        except Exception:  # noqa: BLE001
            pass
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=60.0)
            if self._thread.is_alive():
                self._fail(TimeoutError("telemetry thread did not finish within 60 s"))
        else:                   # never started: nothing was sent, the rows count as dropped
            self.samples_dropped += self._available() - self._next
            self._next = self._available()
        try:
            self.rec.flush(timeout_sec=30.0)
        except Exception as e:  # noqa: BLE001
            self._fail(e)
        try:
            self.rec.disconnect()
        except Exception as e:  # noqa: BLE001
            self._fail(e)
        for p in self._processes:
            _terminate(p)
        return self.stats()

    def stats(self) -> dict:
        """Counters so far; after close() samples_written + samples_dropped == cycles."""
        return {"samples_written": self.samples_written, "samples_dropped": self.samples_dropped,
                "cycles": self._available(), "events_written": self.events_written,
                "batches": self.batches, "send_time_s": self.send_time_s, "error": self.error}

    def __enter__(self) -> Telemetry:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- worker ------------------------------------------------------------------------------
    def _available(self) -> int:
        n = max(self._head + 1, self.log.count)
        return min(n, int(self.log.capacity))

    def _run(self) -> None:
        while not self._stop.wait(self.tick_s):
            self._drain(final=False)
        self._drain(final=True)

    def _drain(self, final: bool) -> None:
        end = self._available()
        lag = end - self._next
        if lag > self.max_lag_rows:           # too far behind: skip the oldest rows
            skip = lag - self.max_lag_rows
            self.samples_dropped += skip
            self._next += skip
        if self.error is not None:            # sink broken: count everything as dropped
            self.samples_dropped += end - self._next
            self._next = end
            return
        t0 = time.perf_counter()
        try:
            while self._next < end:
                stop = min(end, self._next + self.max_batch_rows)
                self._send_rows(self._next, stop)
                self.samples_written += stop - self._next
                self._next = stop
                self.batches += 1
                if not final:
                    break
            self._send_events()
        except Exception as e:  # noqa: BLE001 - reported in close(); the run goes on
            self._fail(e)
            self.samples_dropped += end - self._next
            self._next = end
        self.send_time_s += time.perf_counter() - t0

    def _fail(self, e: BaseException) -> None:
        if self.error is None:
            self.error = f"{type(e).__name__}: {e}"
            _log.warning("telemetry stopped sending (%s); the run continues, remaining samples are "
                         "counted as dropped", self.error)

    # -- what is sent ------------------------------------------------------------------------
    def _send_static(self) -> None:
        rec = self.rec
        a = self._anchors
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.log("world/anchors", rr.Points3D(a, radii=0.025, colors=(220, 220, 220),
                                             labels=[f"A{i + 1}" for i in range(3)]), static=True)
        rec.log("world/reference_path", rr.LineStrips3D([self.reference_path_m.astype(np.float32)], radii=0.002,
                                                        colors=(150, 150, 150)), static=True)
        ws = self.rig.workspace
        lo, hi = np.asarray(ws.min_m), np.asarray(ws.max_m)
        rec.log("world/workspace", rr.Boxes3D(centers=[(lo + hi) / 2], half_sizes=[(hi - lo) / 2],
                                              colors=(110, 110, 130, 160), radii=0.0015, fill_mode="MajorWireframe",
                                              labels=["workspace"], show_labels=False), static=True)
        rec.log("world/load", rr.Points3D.from_fields(radii=0.035, colors=(255, 170, 40)), static=True)
        rec.log("world/reference_point", rr.Points3D.from_fields(radii=0.012, colors=(255, 255, 255)), static=True)
        rec.log("world/trace", rr.LineStrips3D.from_fields(radii=0.003, colors=(255, 170, 40)), static=True)
        rec.log("world/cables", rr.LineStrips3D.from_fields(radii=0.004), static=True)
        for i in range(3):
            c = _AXIS_COLORS[i]
            rec.log(f"tension/{i + 1}", rr.SeriesLines(names=f"T{i + 1} cmd", colors=c, widths=1.5), static=True)
            rec.log(f"torque/{i + 1}", rr.SeriesLines(names=f"C{i + 1} cmd", colors=c), static=True)
        # three series per entity (one instance per cable / axis): fewer sends per batch
        for path, names, width in (("tension/actual", ["T1 actual", "T2 actual", "T3 actual"], 0.7),
                                   ("motor/angle_rad", ["theta1", "theta2", "theta3"], 1.0),
                                   ("motor/speed_rad_s", ["omega1", "omega2", "omega3"], 1.0),
                                   ("velocity", ["vx", "vy", "vz"], 1.0)):
            rec.log(path, rr.SeriesLines(names=names, colors=list(_AXIS_COLORS), widths=[width] * 3), static=True)
        rec.log("tension/bounds", rr.SeriesLines(names=["T_min", "T_max"], colors=[(255, 255, 255), (255, 255, 255)],
                                                 widths=[1.0, 1.0]), static=True)
        for i, ax in enumerate("xyz"):
            c = _AXIS_COLORS[i]
            rec.log(f"position/{ax}", rr.SeriesLines(names=f"{ax}", colors=c, widths=1.5), static=True)
            rec.log(f"reference/{ax}", rr.SeriesLines(names=f"{ax} ref", colors=(200, 200, 200), widths=0.8), static=True)
        rec.log("error/contour", rr.SeriesLines(names="contour", colors=(255, 170, 40)), static=True)
        rec.log("error/tracking", rr.SeriesLines(names="tracking", colors=(120, 180, 255)), static=True)
        rec.log("mpc/step_us", rr.SeriesLines(names="MPC step [us]"), static=True)
        rec.log("mpc/qp_status", rr.SeriesPoints(names="QP status", marker_sizes=1.0), static=True)
        if self.gateway:
            for name in ("lateness_us", "compute_us", "slack_us", "missed_deadlines", "feedback_timeouts"):
                rec.log(f"timing/{name}", rr.SeriesLines(names=name), static=True)
            cfg = rr.StateConfiguration(values=[s.value for s in _STATES], labels=[s.value for s in _STATES],
                                        colors=[_STATE_COLORS[s] for s in _STATES])
            for i in range(3):
                rec.log(f"drives/{i + 1}/state", cfg, static=True)
        rec.send_blueprint(self.blueprint(), make_active=True, make_default=True)

    def blueprint(self) -> rrb.Blueprint:
        """Viewer layout: 3D scene | tensions, errors, timing (gateway) or torques."""
        a = self.rig.anchors
        home = np.asarray(self.rig.geometry.home_m, dtype=float)
        span = float(np.max(np.linalg.norm(a - a.mean(axis=0), axis=1)))
        target = (a.mean(axis=0) + home) / 2.0
        target[2] = home[2] * 0.65
        eye_dir = np.array([0.55, -1.0, 0.55])
        eye = target + eye_dir / np.linalg.norm(eye_dir) * 3.3 * max(span, 0.1)
        trace_ranges = [rrb.VisibleTimeRange(tl, start=rrb.TimeRangeBoundary.infinite(),
                                             end=rrb.TimeRangeBoundary.cursor_relative())
                        for tl in ("time", "cycle")]
        scene = rrb.Spatial3DView(
            origin="world", name="rig (world, z up)",
            eye_controls=rrb.EyeControls3D(position=eye, look_target=target, eye_up=(0.0, 0.0, 1.0)),
            overrides={"/world/trace": [rrb.VisibleTimeRanges(trace_ranges)]},
        )
        tensions = rrb.TimeSeriesView(contents=["tension/1", "tension/2", "tension/3", "tension/bounds"],
                                      name="cable tensions (commanded) [N]", plot_legend=rrb.PlotLegend("LeftTop"))
        actual = rrb.TimeSeriesView(contents=["tension/actual", "tension/bounds"], name="tensions actual [N]")
        motors = rrb.TimeSeriesView(contents=["motor/**"], name="motor angle [rad] / speed [rad/s]")
        errors = rrb.TimeSeriesView(origin="error", name="contour / tracking error [m]")
        torques = rrb.TimeSeriesView(origin="torque", name="torque commands [N m]")
        position = rrb.TimeSeriesView(contents=["position/**", "reference/**"], name="position / reference [m]")
        mpc = rrb.TimeSeriesView(origin="mpc", name="MPC")
        events = rrb.TextLogView(origin="events", name="events")
        if self.gateway:
            lower = rrb.Tabs(
                rrb.TimeSeriesView(contents=["timing/lateness_us", "timing/compute_us", "timing/slack_us"],
                                   name="cycle timing [us]"),
                rrb.StateTimelineView(origin="drives", name="drive states"),
                rrb.TimeSeriesView(contents=["timing/missed_deadlines", "timing/feedback_timeouts"],
                                   name="missed deadlines / feedback timeouts"),
                torques, actual, position, motors, mpc, events,
            )
        else:
            lower = rrb.Tabs(torques, actual, position, motors, mpc, events)
        return rrb.Blueprint(
            rrb.Horizontal(scene, rrb.Vertical(tensions, errors, lower, row_shares=[1.3, 1.0, 1.2]),
                           column_shares=[1.15, 1.0]),
            rrb.TimePanel(state="collapsed", timeline="time", play_state="following"),
            collapse_panels=True,
        )

    def _send_rows(self, s: int, e: int) -> None:
        """Send rows [s, e) of the RunLog (called on the worker thread only)."""
        log, rec = self.log, self.rec
        t = log.t_s[s:e]
        idx = [rr.TimeColumn("time", duration=t), rr.TimeColumn("cycle", sequence=np.arange(s, e))]

        def scalars(path: str, values: np.ndarray) -> None:
            # = rr.Scalars.columns(scalars=values), built directly (about 40 % cheaper per send)
            v = np.ascontiguousarray(values, dtype=np.float64)
            k = 1 if v.ndim == 1 else v.shape[1]
            col = rr.ComponentColumn(_SCALARS, _ArrowBatch(pa.array(v.reshape(-1))),
                                     offsets=np.arange(0, v.size + 1, k, dtype=np.int32))
            rec.send_columns(path, indexes=idx, columns=[col], strict=True)

        pos = log.position_m[s:e]
        ref = log.reference_m[s:e]
        for i in range(3):
            scalars(f"tension/{i + 1}", log.tension_cmd_N[s:e, i])
            scalars(f"torque/{i + 1}", log.torque_cmd_Nm[s:e, i])
        for i, ax in enumerate("xyz"):
            scalars(f"position/{ax}", pos[:, i])
            scalars(f"reference/{ax}", ref[:, i])
        scalars("tension/actual", log.tension_actual_N[s:e])
        scalars("motor/angle_rad", log.motor_angle_rad[s:e])
        scalars("motor/speed_rad_s", log.motor_speed_rad_s[s:e])
        scalars("velocity", log.velocity_m_s[s:e])
        scalars("error/contour", np.asarray(self._contour(pos), dtype=float).reshape(-1))
        scalars("error/tracking", np.linalg.norm(pos - ref, axis=1))
        scalars("mpc/step_us", log.mpc_step_us[s:e])
        scalars("mpc/qp_status", log.qp_status[s:e].astype(np.float64))
        # bounds: rerun 0.41 draws no static scalars in a time series view, so one row per batch
        # (and one at the first row ever, so the lines start with the run)
        rows = [s, e - 1] if self._first_bounds else [e - 1]
        self._first_bounds = False
        rec.send_columns("tension/bounds",
                         indexes=[rr.TimeColumn("time", duration=log.t_s[rows]), rr.TimeColumn("cycle", sequence=rows)],
                         columns=rr.Scalars.columns(scalars=[[self.tension_min_N, self.tension_max_N]] * len(rows)),
                         strict=True)
        if self.gateway:
            scalars("timing/lateness_us", log.lateness_us[s:e])
            scalars("timing/compute_us", log.compute_us[s:e])
            scalars("timing/slack_us", log.slack_us[s:e])
            scalars("timing/missed_deadlines", log.missed_deadlines[s:e].astype(np.float64))
            scalars("timing/feedback_timeouts", log.feedback_timeouts[s:e].astype(np.float64))
            self._send_states(s, e)
        self._send_3d(s, e)

    def _send_states(self, s: int, e: int) -> None:
        codes = self.log.drive_state[s:e]
        for i in range(3):
            c = codes[:, i].astype(np.int64)
            prev = self._last_state[i]
            change = np.flatnonzero(np.r_[c[0] != prev if prev is not None else True, c[1:] != c[:-1]])
            if change.size == 0:
                continue
            rows = s + change
            names = [_STATES[v].value if 0 <= v < len(_STATES) else State.UNKNOWN.value for v in c[change]]
            self.rec.send_columns(f"drives/{i + 1}/state",
                                  indexes=[rr.TimeColumn("time", duration=self.log.t_s[rows]),
                                           rr.TimeColumn("cycle", sequence=rows)],
                                  columns=rr.StateChange.columns(state=names), strict=True)
            self._last_state[i] = int(c[-1])

    def _send_3d(self, s: int, e: int) -> None:
        log = self.log
        bins = np.floor(log.t_s[s:e] / self.dt_3d_s).astype(np.int64)
        prev = np.r_[bins[0] - 1 if self._last_3d_bin is None else self._last_3d_bin, bins[:-1]]
        rows = s + np.flatnonzero(bins != prev)
        if rows.size == 0:
            return
        self._last_3d_bin = int(bins[-1])
        n = rows.size
        p = log.position_m[rows].astype(np.float32)
        idx = [rr.TimeColumn("time", duration=log.t_s[rows]), rr.TimeColumn("cycle", sequence=rows)]
        strips = np.empty((n, 3, 2, 3), dtype=np.float32)
        strips[:, :, 0, :] = self._anchors[None]
        strips[:, :, 1, :] = p[:, None, :]
        colors = _tension_colors(log.tension_actual_N[rows], self.tension_min_N, self.tension_max_N)
        self.rec.send_columns("world/cables", indexes=idx,
                              columns=rr.LineStrips3D.columns(strips=strips.reshape(n * 3, 2, 3),
                                                              colors=colors).partition([3] * n), strict=True)
        self.rec.send_columns("world/load", indexes=idx, columns=rr.Points3D.columns(positions=p), strict=True)
        self.rec.send_columns("world/reference_point", indexes=idx,
                              columns=rr.Points3D.columns(positions=log.reference_m[rows].astype(np.float32)), strict=True)
        # trace: one strip per 3D sample covering every cycle since the previous one
        first = self._last_3d_row if self._last_3d_row >= 0 else rows[0]
        bounds = np.r_[first, rows]
        segs = [log.position_m[bounds[j]:bounds[j + 1] + 1].astype(np.float32) for j in range(n)]
        segs = [sg if sg.shape[0] >= 2 else np.repeat(sg, 2, axis=0) for sg in segs]
        self.rec.send_columns("world/trace", indexes=idx, columns=rr.LineStrips3D.columns(strips=segs), strict=True)
        self._last_3d_row = int(rows[-1])

    def _send_events(self) -> None:
        if not self._events:
            return
        items = []
        while self._events:
            items.append(self._events.popleft())
        n = self._available()
        t_log = self.log.t_s[:n]
        times = np.array([it[0] for it in items])
        cycles = np.clip(np.searchsorted(t_log, times, side="right") - 1, 0, None) if n else np.zeros(len(items), int)
        self.rec.send_columns("events", indexes=[rr.TimeColumn("time", duration=times),
                                                 rr.TimeColumn("cycle", sequence=cycles)],
                              columns=rr.TextLog.columns(text=[it[1] for it in items], level=[it[2] for it in items]),
                              strict=True)
        self.events_written += len(items)


# ---------------------------------------------------------------------------------------------
# Viewer / server processes
# ---------------------------------------------------------------------------------------------
def rerun_executable() -> str:
    """Path of the rerun viewer binary shipped in the rerun-sdk wheel (RERUN_CLI_PATH overrides)."""
    if os.environ.get("RERUN_CLI_PATH"):
        return os.environ["RERUN_CLI_PATH"]
    import rerun_cli  # noqa: PLC0415

    exe = Path(rerun_cli.__file__).with_name("rerun" + (".exe" if sys.platform.startswith("win") else ""))
    if exe.exists():
        return str(exe)
    return "rerun"


def view_recording(path: str | Path) -> int:
    """Open a .rrd recording in the rerun viewer (its server bound to 127.0.0.1); returns its exit code."""
    p = Path(path).expanduser()
    if not p.is_file():
        print(f"cspr-hil view: {p} does not exist or is not a file; record one with --save FILE.rrd", file=sys.stderr)
        return 2
    try:
        return subprocess.call([rerun_executable(), "--bind", LOOPBACK, "--port", "auto", str(p)])
    except KeyboardInterrupt:
        return 130
    except OSError as e:
        print(f"cspr-hil view: cannot start the rerun viewer ({e}); is rerun-sdk installed?", file=sys.stderr)
        return 1


def _proxy_url(host: str, port: int) -> str:
    return f"rerun+http://{f'[{host}]' if ':' in host else host}:{port}/proxy"


def _port_open(host: str, port: int, timeout_s: float = 0.2) -> bool:
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return True
    except OSError:
        return False


def _wait_port(proc: subprocess.Popen, host: str, port: int, what: str, timeout_s: float = 15.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if _port_open(host, port):
            return
        if proc.poll() is not None:
            raise TelemetryError(f"{what} exited with code {proc.returncode} before listening on {host}:{port}; "
                                 f"is the port taken? run `{rerun_executable()} --help` to check the binary")
        time.sleep(0.05)
    _terminate(proc)
    raise TelemetryError(f"{what} did not listen on {host}:{port} within {timeout_s:.0f} s")


def _ensure_viewer(port: int) -> None:
    """Spawn a native viewer with its server on 127.0.0.1:port unless one already listens there.

    The viewer belongs to the user: it stays open after the run.
    """
    if _port_open(LOOPBACK, port):
        return
    try:
        proc = subprocess.Popen([rerun_executable(), "--bind", LOOPBACK, "--port", str(port), "--expect-data-soon"],
                                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                start_new_session=True)
    except OSError as e:
        raise TelemetryError(f"cannot start the rerun viewer ({e}); use --save FILE.rrd instead") from e
    _wait_port(proc, LOOPBACK, port, "the rerun viewer")


def _start_server(bind: str, grpc_port: int, web_port: int, open_browser: bool) -> subprocess.Popen:
    """`rerun --serve-web` bound to ``bind`` (the SDK's serve functions listen on all interfaces)."""
    if bind in ("0.0.0.0", "::", ""):
        print(f"WARNING: telemetry server listens on ALL interfaces ({bind or '0.0.0.0'}): anyone on the network "
              "can watch this run; use --serve-bind 127.0.0.1 and an SSH tunnel instead", file=sys.stderr)
    cmd = [rerun_executable(), "--bind", bind or "0.0.0.0", "--port", str(grpc_port),
           "--web-viewer-port", str(web_port), "--web-viewer" if open_browser else "--serve-web"]
    try:
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                start_new_session=True)
    except OSError as e:
        raise TelemetryError(f"cannot start the rerun server ({e})") from e
    host = LOOPBACK if bind in ("0.0.0.0", "::", "") else bind
    _wait_port(proc, host, grpc_port, "the rerun server")
    print(f"telemetry: web viewer on http://{host}:{web_port} (gRPC {_proxy_url(host, grpc_port)}); "
          "the server stops when the run ends", file=sys.stderr)
    return proc


def _terminate(proc: subprocess.Popen) -> None:
    try:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5.0)
    except Exception:  # noqa: BLE001 - stop() never raises
        pass


# ---------------------------------------------------------------------------------------------
# Benchmark (not a test)
# ---------------------------------------------------------------------------------------------
def bench_publish_cost(n: int = 3000, period_s: float = 0.001, paced: bool = True) -> dict:
    """Cost of publish() in us (median, p99, max) with the thread sending to a temporary .rrd.

    The producer writes rows of a synthetic circle run and, if ``paced``, keeps the real cycle
    period, so the thread competes with it as in a run.
    """
    import tempfile  # noqa: PLC0415

    from .config import load_config  # noqa: PLC0415
    from .telemetry_synth import synthetic_circle_log  # noqa: PLC0415

    rig = load_config().rig
    src, path_m = synthetic_circle_log(rig, period_s=period_s, duration_s=n * period_s, gateway=True)
    log = RunLog(capacity=src.count)
    cost_ns = np.empty(src.count, dtype=np.int64)
    with tempfile.TemporaryDirectory() as d:
        args = argparse.Namespace(headless=False, connect=False, serve=False, url=None, save=str(Path(d) / "bench.rrd"),
                                  stdout=False, viewer=False, serve_bind=LOOPBACK, serve_port=DEFAULT_GRPC_PORT,
                                  serve_web_port=DEFAULT_WEB_PORT)
        tel = from_args(args, recording_name="bench", rig=rig, log=log, reference_path_m=path_m,
                        tension_min_N=rig.cables.tension_min_N, tension_max_N=rig.cables.tension_max_N,
                        period_s=period_s, gateway=True)
        tel.start()
        clock = time.perf_counter_ns
        next_t = time.perf_counter()
        try:
            for k in range(src.count):
                for name in RunLog.ARRAYS:
                    getattr(log, name)[k] = getattr(src, name)[k]
                t0 = clock()
                tel.publish(k)
                cost_ns[k] = clock() - t0
                log.count = k + 1
                if paced:
                    next_t += period_s
                    dt = next_t - time.perf_counter()
                    if dt > 0:
                        time.sleep(dt)
        finally:
            stats = tel.close()
    us = cost_ns / 1e3
    return {"median_us": float(np.median(us)), "p99_us": float(np.percentile(us, 99)), "max_us": float(us.max()),
            "n": int(us.size), **stats}
