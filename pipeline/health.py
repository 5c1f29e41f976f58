"""The pipeline's health as any router sees it: per run, variant and stage instance, the latest heartbeat
(StageStatus), liveliness, frame rates derived from successive heartbeats, and the last error reports.

``Health`` is the model (fed keys and payloads with the time they arrived; no I/O); ``HealthMonitor`` feeds
it from a Zenoh session through ring channels, which drop rather than block, so watching a pipeline never
slows it. ``flapstitch status`` and ``flapstitch view`` show the same ``snapshot``.
"""
from __future__ import annotations

import functools
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable

import zenoh

from pipeline.graph import load as load_graph
from pipeline.keys import ROOT
from schemas import DecodeError, ErrorReport, StageStatus, decode

LOSS_COUNTERS = ("missing", "skipped", "dropped", "lost")  # frames a stage instance could not have
FPS_WINDOW_S = 5.0
STATUS_KEYS = f"{ROOT}/*/*/*/*/*"          # fs/<run>/<variant>/<stage>/<instance>/{status,error}
ALIVE_KEYS = f"{ROOT}/*/*/alive/*/*"       # fs/<run>/<variant>/alive/<stage>/<instance>


@dataclass
class InstanceHealth:
    """What is known of one stage instance."""

    stage: str
    instance: str
    status: StageStatus | None = None
    seen: float | None = None                  # arrival time of the latest heartbeat
    alive: bool = False
    beats: deque = field(default_factory=lambda: deque(maxlen=64))  # (arrival, processed)
    errors: deque = field(default_factory=lambda: deque(maxlen=5))   # the last error reports
    error_count: int = 0

    def fps(self) -> float:
        """Frames processed per second over the last few heartbeats (0 with fewer than two)."""
        if len(self.beats) < 2:
            return 0.0
        t1, n1 = self.beats[-1]
        t0, n0 = next(((t, n) for t, n in self.beats if t1 - t <= FPS_WINDOW_S), self.beats[0])
        return round((n1 - n0) / (t1 - t0), 2) if t1 > t0 else 0.0

    def state(self, now: float, stale_s: float) -> str:
        """The heartbeat's state, or what the bus says instead: ``lost`` when the liveliness token went
        away while the instance was running, ``silent`` when its heartbeats stopped, ``starting`` when only
        the token is there."""
        if self.status is None:
            return "starting" if self.alive else "unknown"
        state = self.status.state
        if state in ("starting", "running"):
            if not self.alive and self.seen is not None and now - self.seen > 1.0:
                return "lost"
            if self.seen is not None and now - self.seen > stale_s:
                return "silent"
        return state

    def row(self, now: float, stale_s: float) -> dict[str, Any]:
        c = self.status.counters if self.status else {}
        losses = {k: c[k] for k in LOSS_COUNTERS if c.get(k)}
        return {
            "stage": self.stage, "instance": self.instance, "state": self.state(now, stale_s),
            "alive": self.alive, "pid": self.status.pid if self.status else None,
            "frames_in": c.get("received") or c.get("processed", 0),  # a source receives nothing
            "frames_out": c.get("processed", 0), "fps": self.fps(),
            "ms_p50": self.status.ms_p50 if self.status else 0.0,
            "ms_p95": self.status.ms_p95 if self.status else 0.0,
            "lost": sum(losses.values()), "losses": losses, "rejected": c.get("rejected", 0),
            "restarts": c.get("restarts", 0), "errors": self.error_count,
            "last_errors": list(self.errors), "heartbeat_age_s": round(now - self.seen, 1) if self.seen else None,
            "counters": dict(c),
        }


def _parse(key: str) -> tuple[str, str, list[str]] | None:
    parts = key.split("/")
    if len(parts) < 4 or parts[0] != ROOT:
        return None
    return parts[1], parts[2], parts[3:]


def stage_rank(stage: str) -> tuple[int, str]:
    """Pipeline order: the default graph's stages first, in dataflow order, then any other by name."""
    order = _default_order()
    return (order.index(stage) if stage in order else len(order), stage)


@functools.cache
def _default_order() -> list[str]:
    return load_graph().names


class Health:
    """Per (run, variant, stage, instance) health, fed with bus messages and the time they arrived."""

    def __init__(self, stale_s: float = 3.5) -> None:
        self.stale_s = stale_s
        self.instances: dict[tuple[str, str, str, str], InstanceHealth] = {}
        self.undecodable = 0

    def _get(self, run: str, variant: str, stage: str, instance: str) -> InstanceHealth:
        key = (run, variant, stage, instance)
        inst = self.instances.get(key)
        if inst is None:
            inst = self.instances[key] = InstanceHealth(stage, instance)
        return inst

    def on_message(self, key: str, payload: bytes, now: float) -> None:
        """A heartbeat (``.../<stage>/<instance>/status``) or an error report (``.../error``); others are
        ignored."""
        parsed = _parse(key)
        if parsed is None or len(parsed[2]) != 3 or parsed[2][2] not in ("status", "error"):
            return
        run, variant, (stage, instance, what) = parsed
        try:
            msg = decode(payload, StageStatus if what == "status" else ErrorReport)
        except DecodeError:
            self.undecodable += 1
            return
        inst = self._get(run, variant, stage, instance)
        if isinstance(msg, StageStatus):
            if inst.status is not None and inst.status.pid != msg.pid:
                inst.beats.clear()  # a new process under the same name (a restart): its counters start again
            inst.status, inst.seen = msg, now
            inst.beats.append((now, msg.counters.get("processed", 0)))
        else:
            inst.error_count += 1
            inst.errors.append({"key": msg.key, "seq": msg.seq, "error": msg.error})

    def on_alive(self, key: str, alive: bool, now: float) -> None:
        """A liveliness token ``fs/<run>/<variant>/alive/<stage>/<instance>`` appeared or went away."""
        parsed = _parse(key)
        if parsed is None or len(parsed[2]) != 3 or parsed[2][0] != "alive":
            return
        run, variant, (_, stage, instance) = parsed
        inst = self._get(run, variant, stage, instance)
        inst.alive = alive

    def snapshot(self, now: float) -> dict[str, Any]:
        """Every run: its stage graph (stages in pipeline order, with instance counts) and one row per
        instance."""
        runs: dict[str, dict[str, Any]] = {}
        for (run, variant, stage, _), inst in sorted(self.instances.items(),
                                                      key=lambda kv: (kv[0][:2], stage_rank(kv[0][2]), kv[0][3])):
            r = runs.setdefault(f"{run}/{variant}", {"run": run, "variant": variant, "graph": [], "instances": []})
            r["instances"].append(inst.row(now, self.stale_s))
        for r in runs.values():
            counts: dict[str, int] = {}
            for row in r["instances"]:
                counts[row["stage"]] = counts.get(row["stage"], 0) + 1
            r["graph"] = [{"stage": s, "instances": n} for s, n in counts.items()]
            r["active"] = any(row["state"] in ("starting", "running") for row in r["instances"])
        return {"runs": runs}


def graph_line(run: dict[str, Any]) -> str:
    """``capture -> denoise -> register x2 -> fuse -> mosaic``"""
    return " -> ".join(g["stage"] + (f" x{g['instances']}" if g["instances"] > 1 else "") for g in run["graph"])


class Drain:
    """A subscriber with a ring channel (the oldest sample is dropped when the consumer falls behind, so the
    publisher is never held) and a thread handing each sample to ``handle``."""

    def __init__(self, declare: Callable[[Any], Any], capacity: int, handle: Callable[[zenoh.Sample], None],
                 name: str) -> None:
        self.sub = declare(zenoh.handlers.RingChannel(capacity))
        self._handle = handle
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while True:
            try:
                sample = self.sub.handler.recv()
            except (zenoh.ZError, RuntimeError):  # undeclared (from another thread, RuntimeError)
                return
            self._handle(sample)

    def close(self, timeout_s: float = 5.0) -> None:
        """Undeclare, then wait for the thread: one left in Zenoh's ``recv`` as the interpreter exits aborts
        the process ("FATAL: exception not rethrown") when it wakes to take the GIL."""
        try:
            self.sub.undeclare()
        except (zenoh.ZError, RuntimeError):
            pass
        if self._thread is not threading.current_thread():
            self._thread.join(timeout_s)


class HealthMonitor:
    """Keeps a ``Health`` up to date from a session (heartbeats, error reports, liveliness), thread-safe."""

    def __init__(self, session: zenoh.Session, clock: Callable[[], float] = time.monotonic) -> None:
        self.health = Health()
        self.clock = clock
        self.lock = threading.Lock()
        self._drains = [
            Drain(lambda h: session.declare_subscriber(STATUS_KEYS, h), 1024, self._on_status, "health status"),
            Drain(lambda h: session.liveliness().declare_subscriber(ALIVE_KEYS, h, history=True), 1024,
                  self._on_alive, "health alive"),
        ]

    def _on_status(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        with self.lock:
            self.health.on_message(str(sample.key_expr), payload, self.clock())

    def _on_alive(self, sample: zenoh.Sample) -> None:
        with self.lock:
            self.health.on_alive(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT, self.clock())

    def snapshot(self) -> dict[str, Any]:
        with self.lock:
            return self.health.snapshot(self.clock())

    def close(self) -> None:
        for d in self._drains:
            d.close()

    def __enter__(self) -> "HealthMonitor":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def table(snap: dict[str, Any]) -> str:
    """The text form of a snapshot: per run its graph, then one line per instance and its last errors."""
    if not snap["runs"]:
        return "no stage instances on this router"
    lines = []
    head = f"  {'instance':<14}{'state':<10}{'pid':>8}{'in':>8}{'out':>8}{'fps':>8}{'p50 ms':>9}{'p95 ms':>9}" \
           f"{'lost':>6}{'restarts':>9}{'errors':>7}"
    for name, run in snap["runs"].items():
        lines += [f"run {name}: {graph_line(run)}", head]
        for r in run["instances"]:
            lines.append(f"  {r['stage'] + '/' + r['instance']:<14}{r['state']:<10}{r['pid'] or '-':>8}"
                         f"{r['frames_in']:>8}{r['frames_out']:>8}{r['fps']:>8.1f}{r['ms_p50']:>9.2f}"
                         f"{r['ms_p95']:>9.2f}{r['lost']:>6}{r['restarts']:>9}{r['errors']:>7}")
        for r in run["instances"]:
            for e in r["last_errors"][-2:]:
                seq = f" seq {e['seq']}" if e["seq"] is not None else ""
                lines.append(f"  ! {r['stage']}/{r['instance']}{seq}: {e['error']}")
    return "\n".join(lines)


def status(connect: str, *, run: str | None = None, as_json: bool = False, watch: bool = False,
           wait_s: float = 2.5, zenoh_config: str | None = None) -> int:
    """``flapstitch status``: listen to the router for ``wait_s`` (two heartbeats give rates), print the
    health of every run (or ``run``); with ``watch``, again every second until Ctrl-C."""
    import json
    import sys

    from pipeline.session import open_session

    with open_session("client", connect=[connect], config_file=zenoh_config) as session, \
            HealthMonitor(session) as monitor:
        try:
            time.sleep(wait_s)
            while True:
                snap = monitor.snapshot()
                if run:
                    snap["runs"] = {k: v for k, v in snap["runs"].items() if v["run"] == run}
                text = json.dumps(snap) if as_json else table(snap)
                print(("\033[H\033[J" if watch and sys.stdout.isatty() else "") + text, flush=True)
                if not watch:
                    return 0
                time.sleep(1.0)
        except KeyboardInterrupt:
            return 0
