"""The live status line of ``cspr-hil run`` on a terminal.

One line on stderr, rewritten with ``\\r`` 4 times a second: the run's phase, its cycle, the
scenario's progress, the missed deadlines and the range of the commanded tensions so far; at the
end the command line prints it once more with the stop reason.

The control process does no work for it during the run: before the run its
:class:`~cspr_hil.runlog.RunLog` is put in shared memory (as the telemetry does) and a child
process (``python -m cspr_hil.tools.status``) reads the published rows from there, at nice 19
(SCHED_BATCH). No thread, no lock, no I/O and no GIL in the control process; the child ends when its stdin closes (the run is over, or
the control process died).
"""
from __future__ import annotations

import os
import select
import subprocess
import sys

TICK_S = 0.25                      # 4 Hz
READY_TIMEOUT_S = 20.0
PHASES = ("ENABLE", "APPROACH", "SCENARIO", "STOPPING", "DONE")    # cspr_hil.runlog.Phase, by value
ERASE = "\x1b[K"                   # erase to the end of the line


def status_text(name: str, phase: int, cycle: int, scenario_done: int, scenario_total: int, missed: int,
                tension_min_N: float | None, tension_max_N: float | None, t_s: float, end: str | None = None) -> str:
    """``SCENARIO  cycle 1234  scenario 600/2501  missed 0  tension 5.0-21.2 N  t 2.47 s`` (80 columns);
    with ``end`` (the stop reason): ``run circle: DONE  ...  t 5.62 s: scenario completed``."""
    ph = "DONE" if end else (PHASES[phase] if 0 <= phase < len(PHASES) else str(phase))
    parts = [ph, f"cycle {cycle}", f"scenario {scenario_done}/{scenario_total}", f"missed {missed}",
             "tension -" if tension_min_N is None else f"tension {tension_min_N:.1f}-{tension_max_N:.1f} N",
             f"t {t_s:.2f} s"]
    text = "  ".join(parts)
    return f"run {name}: {text}: {end}" if end else text


class RowSummary:
    """What the status shows, kept up to date from the published rows of a RunLog (each row read once)."""

    def __init__(self, log, scenario_total: int):
        self.log = log
        self.scenario_total = int(scenario_total)
        self.seen = 0
        self.start: int | None = None        # first SCENARIO row
        self.end: int | None = None          # first row after the scenario
        self.tmin: float | None = None
        self.tmax: float | None = None

    def update(self) -> int:
        import numpy as np  # noqa: PLC0415

        log = self.log
        n = int(log.count)
        if n > self.seen:
            new = slice(self.seen, n)
            t = log.tension_cmd_N[new]
            lo, hi = float(np.min(t)), float(np.max(t))
            self.tmin = lo if self.tmin is None else min(self.tmin, lo)
            self.tmax = hi if self.tmax is None else max(self.tmax, hi)
            ph = log.phase[new]
            if self.start is None:
                hit = np.flatnonzero(ph == 2)
                if hit.size:
                    self.start = self.seen + int(hit[0])
            if self.start is not None and self.end is None:
                after = np.flatnonzero(ph[max(0, self.start - self.seen):] > 2)
                if after.size:
                    self.end = max(self.start, self.seen) + int(after[0])
            self.seen = n
        return n

    def text(self, name: str, end: str | None = None) -> str:
        n = self.update()
        log = self.log
        if n == 0:
            return status_text(name, 0, 0, 0, self.scenario_total, 0, None, None, 0.0, end)
        last = n - 1
        done = 0 if self.start is None else (self.end if self.end is not None else n) - self.start
        return status_text(name, int(log.phase[last]), n, min(done, self.scenario_total), self.scenario_total,
                           int(log.missed_deadlines[last]), self.tmin, self.tmax, float(log.t_s[last]), end)


class LiveStatus:
    """The control process's side: :meth:`attach` shares the log and starts the child before the
    run, :meth:`line` prints a line of the command's own without garbling the status,
    :meth:`close` ends the child (idempotent), :meth:`final` prints the end line."""

    def __init__(self, name: str, scenario_total: int, stream=None):
        self.name = name
        self.scenario_total = int(scenario_total)
        self.stream = stream if stream is not None else sys.stderr
        self._proc: subprocess.Popen | None = None
        self._log = None
        self.error: str | None = None

    @property
    def running(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    def attach(self, log) -> bool:
        """Put ``log`` in shared memory and start the child on it; True once it reads it. The caller
        removes the segment's name (``log.unlink()``) once every reader has attached."""
        name = log.share()
        self._log = log
        try:
            self.stream.flush()
        except (OSError, ValueError):
            pass
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-m", "cspr_hil.tools.status", name, str(log.capacity), str(self.scenario_total),
                 self.name], stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=None, close_fds=True,
                start_new_session=True)          # a Ctrl-C is the control process's to handle, not the child's
        except OSError as e:
            self.error = f"cannot start the status process ({e})"
            return False
        ready, _, _ = select.select([self._proc.stdout], [], [], READY_TIMEOUT_S)
        line = self._proc.stdout.readline() if ready else b""
        if line.strip() != b"ready":
            self.error = f"the status process did not start ({line.decode(errors='replace').strip() or 'no answer'})"
            self.close()
            return False
        return True

    def line(self, text: str) -> None:
        """A line of the command's own (an event, a report) on the status's stream: the status line
        is erased first and redrawn below it at the next tick."""
        prefix = "\r" + ERASE if self.running and self._log is not None and self._log.count > 0 else ""
        print(prefix + text, file=self.stream, flush=True)

    def close(self) -> None:
        p, self._proc = self._proc, None
        if p is None:
            return
        try:
            p.stdin.close()              # end of file: the child erases its line and exits
        except OSError:
            pass
        try:
            p.wait(5.0)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5.0)
        p.stdout.close()

    def final(self, log, stop_reason: str) -> None:
        """The status once more, with the stop reason, as a line of its own (after :meth:`close`)."""
        self.close()
        if log is None:
            return
        print("\r" + RowSummary(log, self.scenario_total).text(self.name, stop_reason) + ERASE, file=self.stream,
              flush=True)


# ---------------------------------------------------------------------------------------------
# the child process
# ---------------------------------------------------------------------------------------------
def _lower_priority() -> None:
    """nice 19 under SCHED_BATCH, as the telemetry process (nice 10): a loop at SCHED_FIFO always
    preempts it; next to a loop at SCHED_OTHER it gets about 1.5 % of a CPU when both want one
    (it needs about 0.1 %: a few reads of shared memory and one short write, 4 times a second)."""
    try:
        os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))
    except (AttributeError, OSError):
        pass
    try:
        os.nice(19 - os.nice(0))
    except OSError:
        pass


def _width() -> int:
    try:
        cols = os.get_terminal_size(2).columns
    except OSError:
        cols = 0
    if cols < 20:                                  # a terminal that does not say (e.g. script(1) without one)
        try:
            cols = int(os.environ.get("COLUMNS", "")) or 120
        except ValueError:
            cols = 120
    return cols - 1


def main(argv: list[str] | None = None) -> int:
    """``python -m cspr_hil.tools.status SEGMENT CAPACITY SCENARIO_CYCLES NAME`` (started by LiveStatus)."""
    _lower_priority()
    segment, capacity, total, name = (argv if argv is not None else sys.argv[1:])[:4]
    from cspr_hil.runlog import RunLog  # noqa: PLC0415

    log = RunLog.attach(segment, int(capacity))
    os.write(1, b"ready\n")
    rows = RowSummary(log, int(total))
    shown = False
    stdin = sys.stdin.fileno()
    try:
        while True:
            r, _, _ = select.select([stdin], [], [], TICK_S)
            if r and not os.read(stdin, 4096):
                break                              # stdin closed: the run is over
            if log.count == 0:
                continue                           # bring-up: its reports have the terminal
            text = rows.text(name)[:_width()]
            os.write(2, ("\r" + text + ERASE).encode())
            shown = True
    except (KeyboardInterrupt, BrokenPipeError):
        pass                                       # Ctrl-C reaches the whole process group
    finally:
        if shown:
            try:
                os.write(2, ("\r" + ERASE).encode())
            except OSError:
                pass
    return 0


if __name__ == "__main__":
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the control process decides what a Ctrl-C does
    sys.exit(main())
