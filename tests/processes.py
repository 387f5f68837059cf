"""Child processes of the tests (an emulator, a bridge): ended the same way everywhere."""
from __future__ import annotations

import signal
import subprocess


def stop_child(proc: subprocess.Popen, sig: int = signal.SIGINT, wait_s: float = 15.0) -> None:
    """Send ``sig`` if ``proc`` still runs, wait ``wait_s``, then kill it; it is reaped either way."""
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        proc.wait(wait_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(5)
