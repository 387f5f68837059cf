"""The cross-process CAN bridge (cspr_hil.tools.bridge) listens on loopback only by default;
another address needs --expose and says what it exposes (issue 14: python-can-remote's own
entry point listens on 0.0.0.0, and a third local process injected a forged EMCY through it)."""
from __future__ import annotations

import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from cspr_hil.errors import ConfigError
from processes import stop_child
from cspr_hil.tools.bridge import DEFAULT_HOST, check_host, is_loopback

pytest.importorskip("can_remote")
ROOT = Path(__file__).resolve().parent.parent
BRIDGE = [sys.executable, "-m", "cspr_hil.tools.bridge"]


def listening(port: int) -> list[str]:
    """The local addresses of every TCP socket in LISTEN on ``port`` (from /proc/net/tcp, tcp6)."""
    out = []
    for name, width in (("tcp", 8), ("tcp6", 32)):
        try:
            lines = Path(f"/proc/net/{name}").read_text().splitlines()[1:]
        except OSError:
            continue
        for ln in lines:
            f = ln.split()
            addr, p = f[1].split(":")
            if int(p, 16) == port and f[3] == "0A":
                if width == 8:
                    out.append(socket.inet_ntop(socket.AF_INET, bytes.fromhex(addr)[::-1]))
                else:
                    raw = b"".join(bytes.fromhex(addr[i:i + 8])[::-1] for i in range(0, 32, 8))
                    out.append(socket.inet_ntop(socket.AF_INET6, raw))
    return out


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def stop(p: subprocess.Popen) -> None:
    stop_child(p, signal.SIGTERM, 10.0)


def test_the_bridge_listens_on_loopback_only_and_carries_frames():
    p = subprocess.Popen(BRIDGE + ["-c", f"bridge-test-{time.monotonic_ns()}", "-p", "0"], cwd=ROOT,
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        line = p.stderr.readline()
        m = re.search(r"ws://([\d.]+):(\d+)/", line)
        assert m, line
        host, port = m.group(1), int(m.group(2))
        assert host == DEFAULT_HOST
        addrs = listening(port)
        assert addrs == ["127.0.0.1"], addrs          # not 0.0.0.0, not an address of eth0
        # and it is a working bridge: a frame from one client reaches the other
        url = f"ws://127.0.0.1:{port}/"
        a = can.Bus(interface="remote", channel=url)
        b = can.Bus(interface="remote", channel=url)
        try:
            time.sleep(0.2)
            a.send(can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False))
            got = b.recv(5.0)
            assert got is not None and got.arbitration_id == 0x123 and bytes(got.data) == b"\x01\x02"
        finally:
            a.shutdown()
            b.shutdown()
    finally:
        stop(p)
        p.stderr.close()
    assert p.returncode == 0


def test_another_address_needs_expose_and_nothing_listens_without_it():
    port = free_port()
    r = subprocess.run(BRIDGE + ["--host", "0.0.0.0", "-p", str(port)], cwd=ROOT, capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2, r.stderr
    assert "--host" in r.stderr and "--expose" in r.stderr and "forged EMCY" in r.stderr
    assert "Traceback" not in r.stderr
    assert listening(port) == []


def test_host_rules():
    for h in ("127.0.0.1", "127.0.0.2", "::1", "localhost"):
        assert is_loopback(h) and check_host(h, False) is None
    for h in ("0.0.0.0", "::", "192.0.2.2", "10.1.2.3"):
        assert not is_loopback(h)
        with pytest.raises(ConfigError, match="--expose"):
            check_host(h, False)
        w = check_host(h, True)
        assert w.startswith("WARNING") and "forged" in w and "no authentication" in w
    assert "every interface" in check_host("0.0.0.0", True)
