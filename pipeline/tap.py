"""An ordered, lossless subscription: everything on a key expression, handed to one function on one thread.

zenoh-python runs a Python callback on a thread of its own per subscriber, behind an unbounded queue, and
undeclaring the subscriber discards what that thread has not handled yet. So two subscribers do not see
messages in arrival order, and whatever a slow consumer (the MCAP recorder) still has queued is lost at
shutdown. A Tap reads a FIFO channel on its own thread (Zenoh waits while the channel is full: back-pressure,
not loss) and ``close`` first hands over everything the session received before it was called. It is a
zenoh-ext advanced subscriber: what a lost link or a restarted router kept from it is recovered from the
stages' publication caches, so a recording has no holes where the stages have none.
"""
from __future__ import annotations

import sys
import threading
import uuid
from typing import Callable

import zenoh
from zenoh.ext import HistoryConfig, RecoveryConfig, declare_advanced_subscriber

Handle = Callable[[str, bytes], None]


def _concrete(key_expr: str, leaf: str) -> str:
    """A key inside ``key_expr``: wildcard chunks become ``leaf``."""
    chunks = key_expr.split("/")
    return "/".join(leaf if c in ("*", "**") else c.replace("$*", leaf) for c in chunks)


class Tap:
    """Calls ``handle(key, payload)`` for every sample on ``key_expr``, in the order the session got them."""

    def __init__(self, session: zenoh.Session, key_expr: str, handle: Handle, *, capacity: int = 1024) -> None:
        self._session = session
        self._handle = handle
        self._marker = _concrete(key_expr, f"tap-{uuid.uuid4().hex[:12]}")
        self._sub = declare_advanced_subscriber(session, key_expr, zenoh.handlers.FifoChannel(capacity),
                                                history=HistoryConfig(detect_late_publishers=True),
                                                recovery=RecoveryConfig(heartbeat=True), subscriber_detection=True)
        self._thread = threading.Thread(target=self._run, name=f"tap {key_expr}", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            try:
                sample = self._sub.handler.recv()
            except zenoh.ZError:  # undeclared
                return
            key = str(sample.key_expr)
            if sample.kind == zenoh.SampleKind.DELETE and key == self._marker:
                return
            try:
                self._handle(key, sample.payload.to_bytes())
            except Exception as exc:  # noqa: BLE001 - one bad message must not stop the tap
                print(f"tap: handling a message on {key} failed: {exc}", file=sys.stderr, flush=True)

    def close(self, timeout_s: float = 60.0) -> None:
        """Handle everything received so far, then stop. A session-local marker queued behind the samples
        tells the thread where "so far" ends."""
        if self._thread.is_alive():
            self._session.delete(self._marker, allowed_destination=zenoh.Locality.SESSION_LOCAL)
            self._thread.join(timeout_s)
        self._sub.undeclare()

    def __enter__(self) -> "Tap":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
