"""``flapstitch router``: a Zenoh session in router mode is a full router (what zenohd runs)."""
from __future__ import annotations

import signal
import threading

from pipeline.session import DEFAULT_PORT, open_session


def serve(listen: list[str] | None, config: str | None) -> int:
    """Run a router until SIGINT/SIGTERM; print its endpoints first."""
    if not listen and not config:
        listen = [f"tcp/0.0.0.0:{DEFAULT_PORT}"]
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    session = open_session("router", listen=listen, config_file=config)
    try:
        shown = ", ".join(listen) if listen else f"the endpoints of {config}"
        print(f"flapstitch router {session.zid()} listening on {shown}", flush=True)
        while not stop.wait(0.5):
            pass
    finally:
        session.close()
    print("router stopped", flush=True)
    return 0
