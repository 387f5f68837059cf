"""The cross-process CAN bridge: python-can-remote's websocket server on one python-can bus,
listening on the loopback interface unless told otherwise.

The gateway and an emulator in two processes (``cspr-hil emulate -i remote -c ws://...``) meet
on this bridge. Whoever reaches its port can send any frame on the bus (a forged EMCY, forged
RPDOs to the drives) and read every frame: python-can-remote has no authentication. Its own
entry point (``python -m can_remote``) listens on 0.0.0.0, every interface of the machine; this
one binds 127.0.0.1 (only processes of this machine reach it) and binds another address only
with ``--expose``, with a warning (docs/security.md)::

    python -m cspr_hil.tools.bridge [-i virtual] [-c CHANNEL] [-p PORT]      # ws://127.0.0.1:PORT/
    python -m cspr_hil.tools.bridge --host 192.0.2.2 --expose                 # reachable from the LAN
"""
from __future__ import annotations

import argparse
import ipaddress
import signal
import sys
import threading

from cspr_hil.errors import ConfigError, CsprError

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 54701            # python-can-remote's own default


def is_loopback(host: str) -> bool:
    """Whether ``host`` is an address of the loopback interface (127.0.0.0/8, ::1, localhost)."""
    if host.strip().lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip().strip("[]")).is_loopback
    except ValueError:
        return False


def check_host(host: str, expose: bool) -> str | None:
    """Refuse (ConfigError naming --host) a non-loopback address without ``expose``; with it,
    the warning to print (None for loopback)."""
    if is_loopback(host):
        return None
    reach = "every interface of this machine" if host.strip() in ("0.0.0.0", "::", "") else f"the address {host}"
    what = (f"listening on {reach} lets every machine that reaches it send any frame on the bus (a forged EMCY, "
            f"forged torque RPDOs to the drives) and read every frame: the bridge has no authentication")
    if not expose:
        raise ConfigError("--host", "host", f"{host!r} is not a loopback address: {what}. Keep the default "
                          f"{DEFAULT_HOST}, or pass --expose to mean it (on a network only the rig reaches)")
    return f"WARNING: CAN bridge exposed: {what}"


def bridge_server(interface: str = "virtual", channel: str = "cspr-hil", *, host: str = DEFAULT_HOST,
                  port: int = DEFAULT_PORT, expose: bool = False, bitrate: int | None = None, warn=None):
    """A python-can-remote ``RemoteServer`` serving python-can bus ``interface``:``channel`` on
    ``host``:``port`` (port 0: any free one; the bound port is ``server.server_port``), not yet
    serving (call ``serve_forever``). A non-loopback ``host`` needs ``expose`` (``warn(text)`` is
    then told)."""
    if not 0 <= int(port) <= 65535:
        raise ConfigError("--port", "port", f"must be 0..65535, got {port}")
    warning = check_host(host, expose)
    if warning is not None:
        (warn or (lambda text: print(text, file=sys.stderr, flush=True)))(warning)
    try:
        from can_remote.server import RemoteServer  # noqa: PLC0415 - an optional dependency
    except ImportError:
        raise CsprError("the CAN bridge needs python-can-remote: pip install python-can-remote") from None
    config = {"bustype": interface, "channel": channel}
    if bitrate is not None:
        config["bitrate"] = int(bitrate)
    try:
        return RemoteServer(host, int(port), **config)
    except OSError as e:
        raise CsprError(f"the CAN bridge cannot listen on {host}:{port}: {e}") from None


def main(argv: list[str] | None = None) -> int:
    """``python -m cspr_hil.tools.bridge``: serve one python-can bus over a websocket until
    SIGINT/SIGTERM; exit 2 for a refused option."""
    import logging  # noqa: PLC0415

    ap = argparse.ArgumentParser(prog="python -m cspr_hil.tools.bridge", description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("-i", "--interface", default="virtual", help="python-can interface of the bus served (default virtual)")
    ap.add_argument("-c", "--channel", default="cspr-hil", help="its channel (default cspr-hil)")
    ap.add_argument("-b", "--bitrate", type=int, default=None, help="force this bitrate on the bus")
    ap.add_argument("-H", "--host", default=DEFAULT_HOST, help=f"address to listen on (default {DEFAULT_HOST}, loopback only)")
    ap.add_argument("-p", "--port", type=int, default=DEFAULT_PORT, help=f"TCP port (default {DEFAULT_PORT}; 0: any free one)")
    ap.add_argument("--expose", action="store_true", help="allow a non-loopback --host (every machine that reaches it "
                    "can send frames to the drives: docs/security.md)")
    args = ap.parse_args(argv)
    logging.getLogger("can_remote").setLevel(logging.WARNING)
    try:
        server = bridge_server(args.interface, args.channel, host=args.host, port=args.port, expose=args.expose,
                               bitrate=args.bitrate)
    except ConfigError as e:
        print(f"cspr-hil bridge: configuration error: {e}", file=sys.stderr)
        return 2
    except CsprError as e:
        print(f"cspr-hil bridge: {e}", file=sys.stderr)
        return 1
    stop = threading.Event()

    def on_signal(signum, frame):
        stop.set()
        threading.Thread(target=server.shutdown, daemon=True).start()

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, on_signal)
    host, port = server.server_address[:2]
    print(f"cspr-hil bridge: ws://{host}:{port}/ serving {args.interface}:{args.channel}; Ctrl-C to stop",
          file=sys.stderr, flush=True)
    try:
        server.serve_forever(poll_interval=0.2)
    finally:
        server.server_close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
