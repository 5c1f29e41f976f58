"""The one place that builds Zenoh sessions: mode, endpoints, and an optional JSON5 config file."""
from __future__ import annotations

import json
import socket
import time
from pathlib import Path
from typing import Callable

import zenoh

from pipeline.errors import UserError

DEFAULT_PORT = 7447


def free_tcp_port() -> int:
    """A TCP port on loopback that is free right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def make_config(mode: str, *, connect: list[str] | None = None, listen: list[str] | None = None,
                config_file: str | None = None) -> zenoh.Config:
    """A Zenoh config: the JSON5 file (if any), then mode and endpoints given explicitly on top."""
    if config_file:
        path = Path(config_file)
        if not path.is_file():
            raise UserError(f"zenoh config {config_file} does not exist: give the path of a JSON5 file")
        try:
            conf = zenoh.Config.from_file(str(path))
        except zenoh.ZError as exc:
            raise UserError(f"zenoh config {config_file} is not valid: {_first_line(exc)}") from None
    else:
        conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    if conf.get_json("queries_default_timeout") in ("null", None):
        # a restarted stage fetches publication caches of hundreds of frames: under load that takes long
        conf.insert_json5("queries_default_timeout", "60000")
    for endpoint in (connect or []) + (listen or []):
        protocol, sep, address = endpoint.partition("/")
        if not (sep and protocol and address):
            raise UserError(f"endpoint {endpoint!r}: give <protocol>/<address>, e.g. tcp/127.0.0.1:7447")
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(connect))
    if listen:
        conf.insert_json5("listen/endpoints", json.dumps(listen))
    if connect or listen:
        # Explicit endpoints: no multicast scouting, so a pipeline never joins a stranger's by accident, and
        # no waiting for it either (a router otherwise spends scouting's default 500 ms in zenoh.open).
        conf.insert_json5("scouting/multicast/enabled", "false")
        if conf.get_json("scouting/delay") in ("null", None):
            conf.insert_json5("scouting/delay", "0")
    return conf


class SessionUnavailable(UserError):
    """No session on the endpoints (no router there yet, or a bad endpoint): worth trying again later,
    unlike a port already in use."""


def open_session(mode: str = "client", *, connect: list[str] | None = None, listen: list[str] | None = None,
                 config_file: str | None = None) -> zenoh.Session:
    """Open a session; failures (port in use, bad endpoint, no router) become one-line UserErrors."""
    conf = make_config(mode, connect=connect, listen=listen, config_file=config_file)
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        msg = _first_line(exc)
        if "Address already in use" in msg:
            raise UserError(f"cannot listen on {', '.join(listen or ['the configured endpoint'])}: the port is "
                            "already in use; stop the other router or pick another port with --listen") from None
        target = ", ".join(connect or listen or ["the configured endpoints"])
        raise SessionUnavailable(f"cannot open a Zenoh {mode} session on {target}: {msg}") from None


def open_when_up(mode: str, connect: list[str], say, stop=None, *, config_file: str | None = None,
                 alive: Callable[[], bool] | None = None) -> zenoh.Session | None:
    """Open a session to a router that may not be up yet: say once what it waits for, and keep trying
    (None if ``stop`` is set first, or once ``alive`` says the router process waited for has exited)."""
    said = False
    while True:
        try:
            return open_session(mode, connect=connect, config_file=config_file)
        except SessionUnavailable:
            if alive is not None and not alive():
                return None
            if not said:
                say(f"waiting for the router at {', '.join(connect)} (is it started?)")
                said = True
        if stop is None:
            time.sleep(1.0)
        elif stop.wait(1.0):
            return None


def declare_barrier(session: zenoh.Session, key: str) -> zenoh.Queryable:
    """Answer delivery barriers on ``key`` (wildcards allowed): a reply leaves after everything published to
    this session before the barrier's query (Zenoh keeps one link's messages of one priority in order)."""
    def answer(query: zenoh.Query) -> None:
        concrete = "/".join("x" if c in ("*", "**") else c for c in str(query.key_expr).split("/"))
        query.reply(concrete, b"")
    return session.declare_queryable(key, answer)


def flush(session: zenoh.Session, barriers: str, timeout_s: float = 10.0) -> int:
    """Wait until every session answering ``barriers`` has received what this session published so far, or
    ``timeout_s``; returns how many answered. A process that exits right after its last put can otherwise
    lose that put (an end of stream) in its send queue."""
    replies = session.get(barriers, target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE,
                          timeout=timeout_s)
    return sum(1 for r in replies if r.ok is not None)


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return text.split(" at /")[0]
