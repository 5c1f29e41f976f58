"""The stage base class and the runner that connects one stage instance to the bus.

The runner subscribes to the stage's inputs, decodes and validates every message, reorders them by seq
(a bounded buffer), hands each complete seq to the adapter in order, publishes what the adapter returns, and
ends the stream with an EndOfStream once it has seen every seq its inputs announced. It also holds a
liveliness token, publishes a heartbeat and turns bad messages into error reports without stopping.
"""
from __future__ import annotations

import os
import queue
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any, ClassVar, Iterable, Iterator

import msgspec
import numpy as np
import zenoh

from pipeline import __version__
from pipeline.keys import Namespace, barrier_wildcard
from pipeline.params import config_hash, to_json
from pipeline.session import declare_barrier, flush
from schemas import DecodeError, EndOfStream, ErrorReport, StageStatus, decode, encode, peek
from schemas.messages import Message

Output = tuple[str, Message]


@dataclass(frozen=True)
class Input:
    """One input of a stage: the ``output`` of upstream ``stage``, decoded as ``type``."""

    name: str
    stage: str
    output: str
    type: type[Message]


@dataclass
class StageContext:
    """Where a stage instance lives: its namespace, its inputs' namespace, and its share of the seqs."""

    ns: Namespace
    input_ns: Namespace
    instance: str = "0"
    index: int = 0
    count: int = 1
    log_prefix: str = ""

    def owns(self, seq: int) -> bool:
        """Whether this instance computes ``seq`` (instances share seqs round-robin)."""
        return seq % self.count == self.index

    def log(self, text: str) -> None:
        print(f"{self.log_prefix}{text}", file=sys.stderr, flush=True)


class Stage:
    """Base of stage adapters: decode-free, encode-free glue between messages and a pure algorithm core.

    A transform stage implements ``process`` (called once per seq, in seq order, with every input present
    unless upstream lost it) and optionally ``finish``; a source stage implements ``produce``.
    """

    name: ClassVar[str]
    Params: ClassVar[type[msgspec.Struct]]
    inputs: ClassVar[tuple[Input, ...]] = ()
    outputs: ClassVar[dict[str, type[Message]]] = {}
    stream_output: ClassVar[str] = ""
    shardable: ClassVar[bool] = False

    def __init__(self, params: Any, ctx: StageContext) -> None:
        self.params = params
        self.ctx = ctx
        self.counters: dict[str, int] = {}

    @classmethod
    def preflight(cls, params: Any) -> int | None:
        """Check what can be checked before the pipeline starts (raise ValueError saying what is wrong);
        a source returns how many frames it expects, if it knows."""
        return None

    def count(self, name: str, n: int = 1) -> None:
        self.counters[name] = self.counters.get(name, 0) + n

    def process(self, seq: int, inputs: dict[str, Message], owned: bool) -> Iterable[Output]:
        raise TypeError(f"{type(self).__name__} is a source; it has no process()")

    def produce(self, stop: threading.Event) -> Iterator[Output]:
        raise TypeError(f"{type(self).__name__} is not a source; it has no produce()")

    def finish(self) -> Iterable[Output]:
        return ()

    def close(self) -> None:
        """Release resources (files, devices); called once, also after a failure."""


@dataclass
class _Timing:
    ms: list[float] = field(default_factory=list)

    def add(self, seconds: float) -> None:
        self.ms.append(seconds * 1000.0)

    def percentiles(self) -> tuple[float, float]:
        if not self.ms:
            return 0.0, 0.0
        p50, p95 = np.percentile(np.asarray(self.ms), [50, 95])
        return round(float(p50), 3), round(float(p95), 3)


class StageRunner:
    """Runs one instance of a stage adapter on an open Zenoh session until end of stream or stop."""

    def __init__(self, adapter_cls: type[Stage], params: Any, session: zenoh.Session, ctx: StageContext, *,
                 impl: str, wait_for: list[str] | None = None, heartbeat_s: float = 1.0,
                 queue_size: int = 64, max_pending: int = 512, wait_timeout_s: float = 60.0,
                 resume: bool = False, window: int = 128) -> None:
        self.cls = adapter_cls
        self.params = params
        self.session = session
        self.ctx = ctx
        self.impl = impl
        self.wait_for = wait_for or []
        self.heartbeat_s = heartbeat_s
        self.max_pending = max_pending
        self.wait_timeout_s = wait_timeout_s
        self.resume = resume
        self.window = window
        self.drain_s = 2.0  # after every input's end of stream, how long to wait for stragglers
        self._sink_seq = -1
        self._sink_cv = threading.Condition()
        self.stop = threading.Event()
        self.queue: queue.Queue[tuple[str, Input | None, str, bytes]] = queue.Queue(maxsize=queue_size)
        self.hash = config_hash(adapter_cls.name, impl, params)
        self.counters = {"received": 0, "processed": 0, "published": 0, "rejected": 0, "duplicates": 0,
                         "missing": 0}
        self.timing = _Timing()
        self.state = "starting"
        self.emitted = 0
        self.adapter: Stage | None = None
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._lock = threading.Lock()

    # ---- bus helpers -------------------------------------------------------------------------------
    def _publisher(self, key: str) -> zenoh.Publisher:
        pub = self._pubs.get(key)
        if pub is None:
            pub = self.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK,
                                                 reliability=zenoh.Reliability.RELIABLE)
            self._pubs[key] = pub
        return pub

    def publish(self, output: str, msg: Message) -> None:
        self._publisher(self.ctx.ns.key(self.cls.name, output)).put(encode(msg))
        self.counters["published"] += 1

    def report_error(self, key: str, error: str, seq: int | None = None) -> None:
        self.counters["rejected"] += 1
        self.ctx.log(f"rejected message on {key}: {error}")
        report = ErrorReport(stage=self.cls.name, instance=self.ctx.instance, key=key, error=error, seq=seq,
                             count=self.counters["rejected"])
        self._publisher(self.ctx.ns.instance_key(self.cls.name, self.ctx.instance, "error")).put(encode(report))

    def status(self) -> StageStatus:
        p50, p95 = self.timing.percentiles()
        counters = dict(self.counters)
        if self.adapter is not None:
            counters.update(self.adapter.counters)
        return StageStatus(stage=self.cls.name, instance=self.ctx.instance, pid=os.getpid(), state=self.state,
                           config_hash=self.hash, counters=counters, ms_p50=p50, ms_p95=p95,
                           version=__version__, config=to_json(self.params), impl=self.impl)

    def _publish_status(self) -> None:
        with self._lock:
            msg = self.status()
        self._publisher(self.ctx.ns.instance_key(self.cls.name, self.ctx.instance, "status")).put(encode(msg))

    def _heartbeat(self) -> None:
        while not self.stop.wait(self.heartbeat_s):
            self._publish_status()

    # ---- lifecycle ---------------------------------------------------------------------------------
    def run(self) -> int:
        """Run to end of stream (exit code 0) or until stopped (0 too); raises on an adapter failure."""
        self.adapter = self.cls(self.params, self.ctx)  # first: alive means ready (kernels loaded, files open)
        subs = self._subscribe()
        token = self.session.liveliness().declare_token(self.ctx.ns.liveliness_key(self.cls.name,
                                                                                  self.ctx.instance))
        barrier = declare_barrier(self.session, self.ctx.ns.barrier_key(f"{self.cls.name}/{self.ctx.instance}"))
        beat = threading.Thread(target=self._heartbeat, name="heartbeat", daemon=True)
        try:
            self._publish_status()
            beat.start()
            self.state = "running"
            finished = self._run_source() if not self.cls.inputs else self._run_transform()
            if finished:
                for out in self.adapter.finish():
                    self.publish(*out)
                # the stream's length (seqs 0..count-1), also when this instance joined late
                count = self.emitted + self.counters.get("skipped", 0)
                self.publish("eos", EndOfStream(stage=self.cls.name, instance=self.ctx.instance, count=count))
            self.state = "finished" if finished else "stopped"
        finally:
            self.stop.set()
            self.adapter.close()
            self._publish_status()
            flush(self.session, barrier_wildcard(self.ctx.ns.run))  # the end of stream must not die with us
            barrier.undeclare()
            token.undeclare()
            for sub in subs:
                sub.undeclare()
        return 0

    def _subscribe(self) -> list[Any]:
        """One subscriber per upstream stage, on all its outputs and its end of stream: Zenoh keeps one
        publisher session's messages in order, and one subscriber's callbacks run in that order, so an end
        of stream never overtakes the data before it (with one subscriber per key it could)."""
        by_stage: dict[str, dict[str, Input]] = {}
        for inp in self.cls.inputs:
            by_stage.setdefault(inp.stage, {})[inp.output] = inp
        return [self.session.declare_subscriber(self.ctx.input_ns.key(stage, "*"), self._enqueue(wanted))
                for stage, wanted in by_stage.items()]

    def _enqueue(self, wanted: dict[str, Input]):
        def callback(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            output = key.rsplit("/", 1)[-1]
            inp = wanted.get(output)
            if output != "eos" and inp is None:
                return  # an output of that stage this one does not take
            item = ("eos" if inp is None else "msg", inp, key, sample.payload.to_bytes())
            while not self.stop.is_set():  # a full queue holds this subscriber's thread; Zenoh queues behind it
                try:
                    self.queue.put(item, timeout=0.5)
                    return
                except queue.Full:
                    continue
        return callback

    def _wait_for_peers(self) -> None:
        """Sources wait until the named stages ("stage": any instance, "stage/i": that one) are alive and
        someone subscribes to the main output."""
        deadline = time.monotonic() + self.wait_timeout_s
        missing = set(self.wait_for)
        while missing and not self.stop.is_set():
            replies = self.session.liveliness().get(self.ctx.ns.liveliness_key("*", "*"), timeout=1.0)
            for stage, instance in (str(r.ok.key_expr).split("/")[-2:] for r in replies if r.ok is not None):
                missing -= {stage, f"{stage}/{instance}"}
            if missing and time.monotonic() > deadline:
                raise TimeoutError(f"stages {', '.join(sorted(missing))} did not come up in "
                                   f"{self.wait_timeout_s:.0f} s")
            if missing:
                time.sleep(0.05)
        if self.wait_for and self.cls.stream_output:
            pub = self._publisher(self.ctx.ns.key(self.cls.name, self.cls.stream_output))
            while not pub.matching_status.matching and not self.stop.is_set():
                if time.monotonic() > deadline:
                    raise TimeoutError("no subscriber for the stream output appeared")
                time.sleep(0.02)

    def _on_sink(self, sample: zenoh.Sample) -> None:
        try:
            head = peek(sample.payload.to_bytes())
        except DecodeError:
            return
        if head.type != EndOfStream.__struct_config__.tag:
            with self._sink_cv:
                self._sink_seq = max(self._sink_seq, head.seq)
                self._sink_cv.notify_all()

    def _await_credit(self, seq: int) -> None:
        """Offline sources stay at most ``window`` frames ahead of the last stage they wait for, so no
        consumer's reorder buffer overflows on a long flight (lossless back-pressure end to end)."""
        with self._sink_cv:
            while seq - self._sink_seq > self.window and not self.stop.is_set():
                self._sink_cv.wait(0.1)

    def _run_source(self) -> bool:
        sink = None
        if self.wait_for and self.window > 0:
            sink = self.session.declare_subscriber(self.ctx.ns.key(self.wait_for[-1], "*"), self._on_sink)
        try:
            return self._produce_all(sink is not None)
        finally:
            if sink is not None:
                sink.undeclare()

    def _produce_all(self, paced: bool) -> bool:
        self._wait_for_peers()
        assert self.adapter is not None
        produced = self.adapter.produce(self.stop)
        while True:
            t0 = time.perf_counter()
            try:
                out = next(produced)
            except StopIteration:
                return not self.stop.is_set()
            if paced and out[0] == self.cls.stream_output:
                seq = getattr(out[1], "seq", 0)
                if getattr(self.adapter, "live", False):  # a live source never waits: it drops, once
                    if seq - self._sink_seq > self.window:
                        out = (out[0], self.adapter.dropped(out[1]))  # type: ignore[attr-defined]
                else:
                    waited = time.perf_counter()
                    self._await_credit(seq)
                    t0 += time.perf_counter() - waited  # time spent waiting for credit is not work
            with self._lock:
                self.publish(*out)
                if out[0] == self.cls.stream_output:
                    self.emitted += 1
                    self.counters["processed"] += 1
                    self.timing.add(time.perf_counter() - t0)
            if self.stop.is_set():
                return False

    def _run_transform(self) -> bool:
        assert self.adapter is not None
        names = {inp.name for inp in self.cls.inputs}
        by_stage = {inp.stage for inp in self.cls.inputs}
        totals: dict[str, int] = {}
        pending: dict[int, dict[str, Message]] = {}
        next_seq = 0
        idle_since: float | None = None  # since when the queue has stayed empty (time spent working is not idle)
        while not self.stop.is_set():
            if len(totals) == len(by_stage) and next_seq >= min(totals.values()):
                return True
            try:
                kind, inp, key, payload = self.queue.get(timeout=0.2)
                idle_since = None
            except queue.Empty:
                now = time.monotonic()
                idle_since = idle_since or now - 0.2
                if len(totals) == len(by_stage) and now - idle_since > self.drain_s:
                    # every input has ended and nothing more comes: what is still missing is lost
                    self._deliver_incomplete(next_seq, pending.pop(next_seq, {}), names, "its inputs ended")
                    next_seq = self._deliver_ready(next_seq + 1, pending, names)
                continue
            if kind == "eos":
                try:
                    eos = decode(payload, EndOfStream)
                except DecodeError as exc:
                    self.report_error(key, str(exc))
                    continue
                if eos.stage in totals and totals[eos.stage] != eos.count:
                    self.report_error(key, f"end of stream says {eos.count} frames, earlier {totals[eos.stage]}")
                totals[eos.stage] = min(eos.count, totals.get(eos.stage, eos.count))
                continue
            assert inp is not None
            self.counters["received"] += 1
            try:
                msg = decode(payload, inp.type)
            except DecodeError as exc:
                self.report_error(key, str(exc))
                continue
            seq = msg.seq  # type: ignore[attr-defined]
            if self.resume and next_seq == 0 and not pending and seq > 0:
                self.counters["skipped"] = seq  # joined late (a restart): earlier seqs are gone
                self.ctx.log(f"resuming at seq {seq}")
                next_seq = seq
            slot = pending.get(seq)
            if seq < next_seq or (slot is not None and inp.name in slot):
                self.counters["duplicates"] += 1
                continue
            pending.setdefault(seq, {})[inp.name] = msg
            next_seq = self._deliver_ready(next_seq, pending, names)
        return False

    def _deliver_ready(self, next_seq: int, pending: dict[int, dict[str, Message]], names: set[str]) -> int:
        """Deliver seqs from ``next_seq`` on while they are complete, or while the buffer is over full (then
        the oldest seq goes as it is, even if nothing of it came); returns the next seq to deliver."""
        while (next_seq in pending and len(pending[next_seq]) == len(names)) or len(pending) > self.max_pending:
            got = pending.pop(next_seq, {})
            if len(got) < len(names):
                self._deliver_incomplete(next_seq, got, names, f"{self.max_pending} later seqs arrived first")
            else:
                self._deliver(next_seq, got)
            next_seq += 1
        return next_seq

    def _deliver_incomplete(self, seq: int, got: dict[str, Message], names: set[str], why: str) -> None:
        """Report what seq lost, then let the adapter emit its failed output for it (nothing vanishes)."""
        lost = ", ".join(sorted(names - set(got)))
        self.counters["missing"] += 1
        self.report_error(self.ctx.input_ns.key("*", "*"), f"seq {seq} never got its {lost} input; {why}", seq)
        self._deliver(seq, got)

    def _deliver(self, seq: int, inputs: dict[str, Message]) -> None:
        assert self.adapter is not None
        owned = self.ctx.owns(seq)
        t0 = time.perf_counter()
        outs = list(self.adapter.process(seq, inputs, owned))
        with self._lock:
            for out in outs:
                self.publish(*out)
            if owned:
                self.timing.add(time.perf_counter() - t0)
                self.counters["processed"] += 1
            self.emitted += 1
