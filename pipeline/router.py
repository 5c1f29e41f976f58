"""``flapstitch router``: a Zenoh session in router mode is a full router (what zenohd runs)."""
from __future__ import annotations

import threading
from pathlib import Path

import json5
import zenoh

from pipeline.processes import stop_on_signals
from pipeline.session import DEFAULT_PORT, open_session


def config_endpoints(config: str) -> list[str]:
    """The listen endpoints a JSON5 router config names (for printing; zenoh itself reads the file)."""
    try:
        doc = json5.loads(Path(config).read_text())
    except (OSError, ValueError):
        return []
    return list((doc.get("listen") or {}).get("endpoints") or [])


def _has_access_control(config: str) -> bool:
    try:
        doc = json5.loads(Path(config).read_text())
    except (OSError, ValueError):
        return False
    return bool((doc.get("access_control") or {}).get("enabled"))


def serve(listen: list[str] | None, config: str | None) -> int:
    """Run a router until SIGINT/SIGTERM; print its endpoints first."""
    if not listen and not config:
        listen = [f"tcp/0.0.0.0:{DEFAULT_PORT}"]
    if config and _has_access_control(config):
        # every message the access-control list denies (Zenoh says so at trace level), on stdout
        zenoh.init_log_from_env_or("warn,zenoh::net::routing::interceptor::access_control=trace")
    stop = threading.Event()
    stop_on_signals(stop)
    with open_session("router", listen=listen, config_file=config) as session:
        shown = ", ".join(listen or config_endpoints(config) or [f"the endpoints of {config}"])
        print(f"flapstitch router {session.zid()} listening on {shown}", flush=True)
        while not stop.wait(0.5):
            pass
    print("router stopped", flush=True)
    return 0
