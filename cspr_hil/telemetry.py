"""Live telemetry of a run in rerun (rerun-sdk 0.41).

The control cycle writes row ``k`` of a :class:`~cspr_hil.runlog.RunLog` and calls
:meth:`Telemetry.publish` (one int64 store in shared memory: no lock, no allocation, no I/O).
Everything else runs in a child process (:mod:`cspr_hil.telemetry_worker`), which reads the
rows from the RunLog in shared memory every ``tick_s`` and sends them with
``rr.send_columns``: time series at control rate (one sample per cycle), 3D scene at
``rate_3d_hz``. If it falls more than ``max_lag_rows`` behind, the oldest rows are skipped and
counted as dropped; the cycle never waits for it, and holds no GIL for it.

Entity tree: ``world/`` (anchors, cables, load, reference path, trace, reference point,
workspace), ``tension/``, ``torque/``, ``position/``, ``reference/``, ``velocity/``,
``motor/``, ``error/``, ``mpc/``, ``events``; gateway only: ``timing/``, ``drives/{i}/state``.
Timelines: ``time`` (duration, from ``log.t_s``) and ``cycle`` (row index).
"""
from __future__ import annotations

import argparse
import atexit
import logging
import math
import os
import pickle
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path

import numpy as np
import rerun as rr

from drivers.cia402 import STATE_CODE, State

from .config import RigConfig
from .errors import CsprError
from .runlog import RunLog, SharedSegment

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
    The log is moved into shared memory (:meth:`RunLog.share`, once, before the run) and a
    telemetry process is started; this returns once it has opened the sinks.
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

    sinks = {k: getattr(args, k, None) for k in ("stdout", "viewer", "connect", "url", "serve", "save", "headless",
                                                 "serve_bind", "serve_port", "serve_web_port")}
    if max_lag_rows is None:
        max_lag_rows = max(64, int(math.ceil(2.0 / period_s))) if gateway else max(1, int(log.capacity))
    return Telemetry(sinks, application_id=application_id, recording_name=recording_name, rig=rig, log=log,
                     reference_path_m=reference_path_m, tension_min_N=tension_min_N, tension_max_N=tension_max_N,
                     period_s=period_s, gateway=gateway, contour_error=contour_error, max_lag_rows=max_lag_rows,
                     tick_s=tick_s)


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
# The telemetry object (control process side)
# ---------------------------------------------------------------------------------------------
_EVENT_TEXT_MAX = 900     # characters: one event is one atomic pipe write (<= PIPE_BUF)


class Telemetry:
    """Streams a RunLog to rerun from a child process. Build it with :func:`from_args`.

    The child (``python -m cspr_hil.telemetry_worker``) opens the sinks, sends the static data,
    the blueprint and the rows, reading them from the RunLog in shared memory; this object
    only stores the published row index and forwards events, so the control process holds no
    GIL for telemetry. Life cycle: ``start()``, ``publish(k)`` once per cycle, ``event(...)``
    on faults / stop, ``close()`` (the child sends the rest, finalises the file and exits).
    Usable as a context manager; close() is registered with atexit until it has run.
    """

    def __init__(self, sinks: dict, *, application_id: str = "cspr_hil", recording_name: str, rig: RigConfig,
                 log: RunLog, reference_path_m: np.ndarray, tension_min_N: float, tension_max_N: float,
                 period_s: float, gateway: bool, contour_error: Callable[[np.ndarray], np.ndarray] | None = None,
                 max_lag_rows: int | None = None, tick_s: float = 0.05, rate_3d_hz: float = 30.0,
                 start_timeout_s: float = 60.0, close_timeout_s: float = 60.0):
        from . import telemetry_worker as tw  # noqa: PLC0415

        path = _check_inputs(reference_path_m, tension_min_N, tension_max_N, period_s)
        self.log = log
        self.max_lag_rows = int(max_lag_rows) if max_lag_rows is not None else max(64, int(math.ceil(2.0 / period_s)))
        self.tick_s = float(tick_s)
        self.close_timeout_s = float(close_timeout_s)
        self.server_pids: list[int] = []
        self.worker_priority = ""
        self._tw = tw
        self._lock = threading.Lock()
        self._started = self._closed = False
        self._final: dict | None = None
        self._events_lost = 0
        self._proc: subprocess.Popen | None = None
        self._cmd_w = self._res_r = -1
        contour_blob = None
        if contour_error is not None:
            try:
                contour_blob = pickle.dumps(contour_error, protocol=pickle.HIGHEST_PROTOCOL)
            except Exception as e:  # noqa: BLE001 - lambdas and closures do not pickle
                _log.warning("telemetry: contour_error %r cannot be sent to the telemetry process (%s: %s); "
                             "error/contour is the distance to reference_path_m (pass a module-level function "
                             "or a functools.partial instead)", contour_error, type(e).__name__, e)
        log.share()
        try:
            self._control_seg = SharedSegment(name=f"cspr-telemetry-{os.getpid()}-{uuid.uuid4().hex[:12]}",
                                              create=True, size=8 * tw.CONTROL_SLOTS)
        except BaseException:
            log.unlink()
            raise
        control = np.frombuffer(self._control_seg.buf, dtype=np.int64, count=tw.CONTROL_SLOTS)
        control[:] = 0
        control[tw.SLOT_HEAD] = -1
        self._control = control
        self._head = memoryview(control).cast("B").cast("q")
        cfg = {"sys_path": list(sys.path), "log_segment": log.segment_name,
               "capacity": int(log.capacity), "control_segment": self._control_seg.name, "sinks": sinks,
               "application_id": application_id, "recording_name": recording_name, "rig": rig,
               "reference_path_m": path, "tension_min_N": float(tension_min_N), "tension_max_N": float(tension_max_N),
               "gateway": bool(gateway), "contour": contour_blob, "max_lag_rows": self.max_lag_rows,
               "tick_s": self.tick_s, "rate_3d_hz": float(rate_3d_hz)}
        try:
            self._spawn(cfg, start_timeout_s)
        except BaseException:
            self._abort()
            raise
        # both processes map the segments now: remove their names, nothing can leak from here on
        self._control_seg.unlink()
        log.unlink()
        atexit.register(self.close)

    def _spawn(self, cfg: dict, timeout_s: float) -> None:
        tw = self._tw
        cmd_r, self._cmd_w = os.pipe()
        self._res_r, res_w = os.pipe()
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parent.parent)
        env["PYTHONPATH"] = os.pathsep.join([root] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
        try:
            self._proc = subprocess.Popen([sys.executable, "-m", "cspr_hil.telemetry_worker", str(cmd_r), str(res_w)],
                                          pass_fds=(cmd_r, res_w), stdin=subprocess.DEVNULL, env=env, close_fds=True,
                                          stdout=None if cfg["sinks"]["stdout"] else subprocess.DEVNULL)
        except OSError as e:
            raise TelemetryError(f"cannot start the telemetry process ({e})") from e
        finally:
            os.close(cmd_r)
            os.close(res_w)
        try:
            tw.write_all(self._cmd_w, tw.frame(("config", cfg)))
        except OSError as e:
            raise TelemetryError(f"the telemetry process (pid {self._proc.pid}) exited at start-up ({e})") from e
        msg = tw.FrameReader(self._res_r).next(timeout_s)
        if msg is None:
            code = self._proc.poll()
            raise TelemetryError(f"the telemetry process (pid {self._proc.pid}) "
                                 + (f"exited with code {code}" if code is not None else f"did not start within {timeout_s:.0f} s")
                                 + " before opening the sinks; see its messages above")
        if msg[0] == "error":
            raise TelemetryError(msg[1])
        info = msg[1]
        self.server_pids = list(info.get("server_pids", []))
        self.worker_priority = info.get("priority", "")
        if info.get("warning"):
            _log.warning("telemetry: %s", info["warning"])
        os.set_blocking(self._cmd_w, False)     # event() must never wait for the child

    def _abort(self) -> None:
        """from_args failed: stop the child, unlink the segments, close the pipes."""
        if self._cmd_w >= 0:
            fd, self._cmd_w = self._cmd_w, -1
            os.close(fd)
        if self._proc is not None:
            _stop_process(self._proc, 10.0)
        if self._res_r >= 0:
            os.close(self._res_r)
            self._res_r = -1
        self._control_seg.unlink()
        self.log.unlink()
        self._closed = True
        self._final = self._live_stats()

    # -- life cycle ------------------------------------------------------------------------
    def start(self) -> None:
        """The child sends the static data and the blueprint, then the rows every ``tick_s``."""
        with self._lock:
            if self._started or self._closed:
                return
            self._started = True
            self._send(("start",))

    def publish(self, k: int) -> None:
        """Hot path: row ``k`` of the RunLog is final. One int64 store in shared memory, never raises."""
        try:
            self._head[0] = k
        except Exception:  # noqa: BLE001
            pass

    def event(self, t_s: float, text: str, level: str = "INFO") -> None:
        """Forward a text event (fault, stop reason) at run time ``t_s``; never blocks, never raises."""
        try:
            lvl = str(level).upper()
            self._send(("event", float(t_s), str(text)[:_EVENT_TEXT_MAX], lvl if lvl in _LEVELS else "INFO"))
        except Exception:  # noqa: BLE001 - an event must never break the caller
            pass

    def _send(self, msg: tuple) -> None:
        fd = self._cmd_w
        if self._closed or fd < 0:
            return
        try:
            os.write(fd, self._tw.frame(msg))            # <= PIPE_BUF: all or nothing
        except OSError:                                  # pipe full (child stalled) or child gone
            self._events_lost += 1

    def close(self) -> dict:
        """Tell the child to send everything up to ``count``, finalise and exit; idempotent, never raises.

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
        final = None
        try:
            fd, self._cmd_w = self._cmd_w, -1
            os.close(fd)                        # end of file: the child drains, flushes and exits
            msg = self._tw.FrameReader(self._res_r).next(self.close_timeout_s)
            if msg is not None and msg[0] == "stats":
                final = msg[1]
        except Exception as e:  # noqa: BLE001
            _log.warning("telemetry: no statistics from the telemetry process (%s)", e)
        try:
            _stop_process(self._proc, 10.0)
            os.close(self._res_r)
            self._res_r = -1
        except Exception:  # noqa: BLE001
            pass
        try:
            self._control_seg.unlink()
            self.log.unlink()
        except Exception:  # noqa: BLE001
            pass
        if final is None:
            final = self._live_stats()
            final["samples_dropped"] = final["cycles"] - final["samples_written"]
            final["error"] = (f"the telemetry process (pid {self._proc.pid if self._proc else '?'}) did not finish "
                              f"within {self.close_timeout_s:.0f} s; the recording may be incomplete")
        if self._events_lost:
            _log.warning("telemetry: %d events not forwarded (telemetry process not reading)", self._events_lost)
        self._final = final
        return self.stats()

    def stats(self) -> dict:
        """Counters so far (live from the child); after close() samples_written + samples_dropped == cycles."""
        return dict(self._final) if self._final is not None else self._live_stats()

    def _live_stats(self) -> dict:
        c, tw = self._control, self._tw
        cycles = min(max(int(c[tw.SLOT_HEAD]) + 1, self.log.count), int(self.log.capacity))
        return {"samples_written": int(c[tw.SLOT_WRITTEN]), "samples_dropped": int(c[tw.SLOT_DROPPED]),
                "cycles": cycles, "events_written": int(c[tw.SLOT_EVENTS]), "batches": int(c[tw.SLOT_BATCHES]),
                "send_time_s": int(c[tw.SLOT_SEND_NS]) / 1e9, "error": None}

    @property
    def pid(self) -> int | None:
        """Process id of the telemetry process."""
        return self._proc.pid if self._proc is not None else None

    def __enter__(self) -> Telemetry:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _stop_process(proc: subprocess.Popen, timeout_s: float) -> None:
    """Wait for ``proc``; after ``timeout_s`` terminate it, then kill it. Never raises."""
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        _terminate(proc)
    except Exception:  # noqa: BLE001
        pass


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
    """Cost of ``log.count = k + 1; publish(k)`` in us (median, p99, max) with the telemetry process sending to a temporary .rrd.

    The producer writes rows of a synthetic circle run and, if ``paced``, keeps the real cycle
    period, so the telemetry process competes with it for the CPU as in a run.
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
                log.count = k + 1          # the cycle's whole hand-off: count slot, then publish
                tel.publish(k)
                cost_ns[k] = clock() - t0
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
