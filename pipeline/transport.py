"""Recoverable streams on Zenoh: zenoh-ext's advanced publisher and subscriber, as every stage uses them.

A stream publisher keeps its last ``depth`` samples in a publication cache and sends heartbeats, so a
subscriber that joins late (a restarted stage) gets them as history, and one that missed samples (a lost
link, a restarted router) recovers them from the cache. Only what no cache holds any more is a miss, and
the subscriber reports that through ``on_miss``.
"""
from __future__ import annotations

from typing import Callable

import zenoh
from zenoh.ext import (
    CacheConfig, HistoryConfig, MissDetectionConfig, RecoveryConfig, RepliesConfig, declare_advanced_publisher,
    declare_advanced_subscriber,
)

HEARTBEAT_S = 0.5  # how often a publisher tells subscribers its last sequence number (tail-loss detection)


def stream_publisher(session: zenoh.Session, key: str, depth: int):
    """A lossless publisher (blocking congestion control) whose last ``depth`` samples can be recovered."""
    block = zenoh.CongestionControl.BLOCK
    return declare_advanced_publisher(
        session, key, congestion_control=block, reliability=zenoh.Reliability.RELIABLE,
        cache=CacheConfig(max_samples=depth, replies_config=RepliesConfig(congestion_control=block)),
        sample_miss_detection=MissDetectionConfig(heartbeat=HEARTBEAT_S), publisher_detection=True)


class StreamSubscriber:
    """A subscriber that receives the publishers' caches on joining (and from publishers that appear
    later), recovers missed samples, and calls ``on_miss(n)`` for samples no cache holds any more."""

    def __init__(self, session: zenoh.Session, key: str, callback: Callable[[zenoh.Sample], None],
                 on_miss: Callable[[int], None] | None = None) -> None:
        self._sub = declare_advanced_subscriber(session, key, callback,
                                                history=HistoryConfig(detect_late_publishers=True),
                                                recovery=RecoveryConfig(heartbeat=True), subscriber_detection=True)
        self._misses = None if on_miss is None else \
            self._sub.sample_miss_listener(lambda miss: on_miss(int(miss.nb)))

    def undeclare(self) -> None:
        if self._misses is not None:
            self._misses.undeclare()
        self._sub.undeclare()

    def __enter__(self) -> "StreamSubscriber":
        return self

    def __exit__(self, *exc: object) -> None:
        self.undeclare()
