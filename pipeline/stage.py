"""The stage base class and the runner that connects one stage instance to the bus.

The runner subscribes to the stage's inputs, decodes and validates every message, reorders them by seq
(a bounded buffer), hands each complete seq to the adapter in order, publishes what the adapter returns, and
ends the stream with an EndOfStream once it has seen every seq its inputs announced. It also holds a
liveliness token, publishes a heartbeat and turns bad messages into error reports without stopping.

Recovery: stream outputs go through publication caches (``pipeline.transport``) deeper than the credit
window, so a restarted instance (``resume``) gets what it needs again as history. A stage whose output for
seq k depends on the ``memory`` seqs before it re-observes that many before it publishes again; a stage that
depends on everything before (the mosaic) is checkpointed every ``checkpoint_every`` seqs and restored.
Downstream drops what it already has, so a run with a crash gives the outputs of a clean run. When several
instances die, the caches that held what a restarted one needs may be gone too: every heartbeat says what
its instance lacks of each upstream stage (``needs``), and an instance whose cache no longer holds that
computes it again (``_rewind``; a source reads it again), its own demand going upstream in turn.
"""
from __future__ import annotations

import os
import pickle
import queue
import sys
import threading
import time
import typing
from pathlib import Path
from collections import deque
from contextlib import ExitStack
from dataclasses import dataclass, field, replace
from typing import Any, ClassVar, Iterable, Iterator, Literal

import msgspec
import numpy as np
import zenoh

from pipeline import __version__
from pipeline.keys import Namespace, barrier_wildcard
from pipeline.params import config_hash, to_json
from pipeline.session import declare_barrier, flush
from pipeline.transport import StreamSubscriber, stream_publisher
from schemas import DecodeError, EndOfStream, ErrorReport, FrameTiming, StageStatus, decode, encode, peek
from schemas.messages import Message

LIVE_WINDOW = 8  # a live source drops a frame the last stage is this many behind (0.32 s at 25 fps): bounded lag

Output = tuple[str, Message]


@dataclass(frozen=True)
class Input:
    """One wired input port: port ``name`` takes the ``output`` of upstream ``stage``, decoded as ``type``."""

    name: str
    stage: str
    output: str
    type: type[Message]


class InputError(ValueError):
    """An input the adapter cannot use (an image that does not decode, a frame that has none): the runner
    emits the stage's failed output for that seq with this reason."""


class NoParams(msgspec.Struct, forbid_unknown_fields=True):
    """The parameters of a stage that has none."""


@dataclass
class StageContext:
    """Where a stage instance lives: its namespace, its inputs' namespace, and its share of the seqs."""

    ns: Namespace
    input_ns: Namespace
    instance: str = "0"
    index: int = 0
    count: int = 1
    log_prefix: str = ""
    alive: set[int] | None = None  # indexes of the live instances of this stage (None: not watched)

    def owns(self, seq: int) -> bool:
        """Whether this instance computes ``seq``: instances share seqs round-robin, and the lowest live
        instance takes over the share of one that is down until it is back (any instance computes the same
        output, so a seq computed twice is a duplicate that consumers drop)."""
        owner = seq % self.count
        if owner == self.index:
            return True
        alive = self.alive
        return alive is not None and owner not in alive and self.index == min(alive | {self.index})

    def log(self, text: str) -> None:
        print(f"{self.log_prefix}{text}", file=sys.stderr, flush=True)


Role = Literal["source", "transform", "sink"]


class Stage:
    """Base of stage adapters: decode-free, encode-free glue between messages and a pure algorithm core.

    A stage declares typed ports (``inputs``, ``outputs``: name -> message type) and a role, never its
    neighbours: the graph (``pipeline.graph``) wires ports. The runner handles the rest of the stream:

    - ``process(seq, inputs)`` is called in seq order for every seq this instance owns whose inputs all
      arrived; it yields ``(output, message)`` pairs, one of them on ``stream_output``.
    - ``observe(seq, inputs)`` (optional) sees the complete seqs other instances own (shards), and the seqs a
      restart re-observes: for adapters that keep history.
    - a seq whose input never arrived, or whose ``process`` raises ``InputError`` (``stages.imagemsg``'s
      ``ImageError`` is one), gets ``failed(seq, inputs, reason)`` instead, built from the stream output type.

    A source implements ``produce`` instead; a live one (a camera, ``live``) also ``dropped``.
    """

    name: ClassVar[str] = ""        # the node name when a graph does not give one (the class name otherwise)
    role: ClassVar[Role] = "transform"   # "source" when there are no inputs
    Params: ClassVar[type[msgspec.Struct]] = NoParams
    inputs: ClassVar[dict[str, type[Message]]] = {}
    outputs: ClassVar[dict[str, type[Message]]] = {}
    stream_output: ClassVar[str] = ""    # the output with one message per seq; default: the only output
    shardable: ClassVar[bool] = False
    live: bool = False  # a source that cannot wait (a camera): the runner drops what has no room, via dropped()

    def __init_subclass__(cls, **kw: Any) -> None:
        super().__init_subclass__(**kw)
        cls.name = cls.__dict__.get("name") or cls.__name__.lower()
        if not cls.inputs:
            cls.role = "source"
        if not cls.stream_output and len(cls.outputs) == 1:
            cls.stream_output = next(iter(cls.outputs))

    def __init__(self, params: Any, ctx: StageContext) -> None:
        self.params = params
        self.ctx = ctx
        self.counters: dict[str, int] = {}
        self.reports: dict[str, dict[str, str | float | int]] = {}  # what the stage estimated, by topic

    @classmethod
    def preflight(cls, params: Any) -> int | None:
        """Check what can be checked before the pipeline starts (raise ValueError saying what is wrong);
        a source returns how many frames it expects, if it knows."""
        return None

    @classmethod
    def frame_size(cls, params: Any) -> tuple[int, int] | None:
        """A source: the (width, height) of its first frame, if it can tell before it starts."""
        return None

    @classmethod
    def memory(cls, params: Any) -> int | None:
        """How many seqs before k the output for seq k depends on (0: none); None: all of them (the
        runner then checkpoints the adapter's state, see ``snapshot``)."""
        return 0

    def snapshot(self) -> dict[str, Any]:
        """The adapter's state, picklable (a checkpoint); by default every attribute but params and ctx."""
        return {k: v for k, v in vars(self).items() if k not in ("params", "ctx")}

    def restore(self, state: dict[str, Any]) -> None:
        """Take back a ``snapshot`` (a restarted instance continues where the checkpoint was taken)."""
        vars(self).update(state)

    def save(self, ended: str) -> None:
        """Write the outputs a person reads (files), as they stand: called at every checkpoint with
        ``ended="running"``, and once when the instance is stopped (``"interrupted"``)."""

    def count(self, name: str, n: int = 1) -> None:
        self.counters[name] = self.counters.get(name, 0) + n

    def process(self, seq: int, inputs: dict[str, Message]) -> Iterable[Output]:
        raise TypeError(f"{type(self).__name__} is a source; it has no process()")

    def observe(self, seq: int, inputs: dict[str, Message]) -> None:
        """A complete seq another instance computes (or a restart re-observes): keep history, emit nothing."""

    def failed(self, seq: int, inputs: dict[str, Message], reason: str) -> Message:
        """The stream output for a seq that cannot be computed (counted as ``failed``)."""
        self.count("failed")
        return failed_message(self.outputs[self.stream_output], seq, inputs, reason)

    def produce(self, stop: threading.Event) -> Iterator[Output]:
        raise TypeError(f"{type(self).__name__} is not a source; it has no produce()")

    def dropped(self, msg: Message) -> Message:
        """What a live source publishes instead of ``msg`` when the pipeline has no room for it."""
        raise TypeError(f"{type(self).__name__} cannot drop messages")

    def finish(self) -> Iterable[Output]:
        return ()

    def close(self) -> None:
        """Release resources (files, devices); called once, also after a failure."""


def failed_message(cls: type[Message], seq: int, inputs: dict[str, Message], reason: str) -> Message:
    """A ``cls`` message saying seq failed: its required fields from the same-named fields (or ports) of
    the inputs that arrived, ``status="failed"`` and ``reason``; a type that needs more is the adapter's to
    build (override ``Stage.failed``)."""
    values: dict[str, Any] = {"seq": seq, "status": "failed", "reason": reason}
    for f in msgspec.structs.fields(cls):
        if f.name in values or f.required is False:
            continue
        if f.name in inputs:
            values[f.name] = inputs[f.name]
            continue
        have = [getattr(m, f.name) for m in inputs.values() if hasattr(m, f.name)]
        base = typing.get_args(f.type)[0] if typing.get_origin(f.type) is typing.Annotated else f.type
        values[f.name] = have[0] if have else {int: 0, str: "?"}.get(base)
    try:
        return msgspec.convert(values, cls)
    except msgspec.ValidationError as exc:
        raise TypeError(f"cannot build a failed {cls.__name__} ({exc}): override failed() in the stage") from None


def call(adapter: Stage, ports: list[str], seq: int, inputs: dict[str, Message], owned: bool) -> list[Output]:
    """The stage contract for one seq: an owned complete seq goes to ``process``, another instance's to
    ``observe``; an owned seq with a missing input, or whose inputs the adapter cannot use (``InputError``),
    gets the adapter's failed output instead."""
    missing = [port for port in ports if port not in inputs]
    if not owned:
        if not missing:
            try:
                adapter.observe(seq, inputs)
            except InputError:
                pass  # its owner reports it
        return []
    if missing:
        reason = f"input {', '.join(missing)} never arrived"
    else:
        try:
            return list(adapter.process(seq, inputs))
        except InputError as exc:
            reason = str(exc)
    return [(adapter.stream_output, adapter.failed(seq, inputs, reason))]


def _common_start(seen: dict[str, set[int]]) -> int | None:
    """The first seq from which every input's history is complete up to its newest (a restarted upstream
    instance's cache can leave holes further back), or None while some input has nothing."""
    starts = []
    for seqs in seen.values():
        if not seqs:
            return None
        start = max(seqs)
        while start - 1 in seqs:
            start -= 1
        starts.append(start)
    return max(starts)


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
                 impl: str, name: str | None = None, inputs: tuple[Input, ...] | None = None,
                 wait_for: list[str] | None = None, heartbeat_s: float = 1.0,
                 queue_size: int = 64, max_pending: int = 4096, resume: bool = False, window: int = 128,
                 state_dir: str | None = None, checkpoint_every: int = 64, restarts: int = 0,
                 rate: float | None = None, live: bool = False, linger: bool = False) -> None:
        self.cls = adapter_cls
        self.name = name or adapter_cls.name  # the node's name in the graph: its key space
        self.inputs = inputs if inputs is not None else tuple(
            Input(port, "", "", t) for port, t in adapter_cls.inputs.items())
        if any(not i.stage for i in self.inputs):
            raise ValueError(f"stage {self.name}: every input port needs its wiring (pipeline.graph)")
        self.params = params
        self.session = session
        self.ctx = ctx
        self.impl = impl
        self.wait_for = wait_for or []
        self.heartbeat_s = heartbeat_s
        self.max_pending = max_pending
        self.resume = resume
        self._resuming = resume  # a restarted instance tells no position until it has chosen where it resumes
        self.window = window
        self.memory = adapter_cls.memory(params)
        self.checkpoint_every = checkpoint_every
        # every cache reaches further back than anything a consumer can still lack: the credit window, plus
        # what a restarted consumer re-observes or replays from its last checkpoint, plus a margin
        self.depth = window + max(self.memory or 0, checkpoint_every) + 64
        self.state_file = Path(state_dir) / f"{ctx.ns.run}.{ctx.ns.variant}.{self.name}.{ctx.instance}.state" \
            if state_dir else None
        self.rate = rate
        self.live = live
        self.linger = linger  # after the end of stream, stay (serving the caches) until stopped
        # how long a missing seq's dead producers get to come back: a restart on a loaded machine (imports,
        # kernels, the re-observed history) has been seen to take over 8 s
        self.restart_grace_s = 30.0
        self.ended_grace_s = 8.0  # and producers that are gone after their end of stream: they finished
        self.max_refetches = 10  # cache fetches (3 s apart, doubling to 24 s: ~165 s) for a seq that does not come
        # how long one fetch of the caches may take: across a thin link a cache of frames takes minutes (zenoh-ext's
        # own recovery queries give up after 10 s, and their late replies are discarded)
        self.refetch_timeout_s = 120.0
        self._fetching = 0  # cache fetches whose replies are still coming (their final reply ends them)
        self._fetch_lock = threading.Lock()
        self._sink_seq = -1
        self._sink_ended = False  # the last stage has ended its stream (a source then knows it may go)
        self._sink: StreamSubscriber | None = None
        self._sink_stage = ""  # a source: the last stage, whose stream and position give the credit
        self._sink_cv = threading.Condition()
        self._missed = 0  # samples the transport reported missed, all told
        self._missed_used = 0  # and up to which count a stall has taken them as its hint (see _hole)
        self.stop = threading.Event()
        self.queue: queue.Queue[tuple[str, Input | None, str, bytes]] = queue.Queue(maxsize=queue_size)
        self.hash = config_hash(self.name, impl, params)
        self.counters = {"received": 0, "processed": 0, "published": 0, "rejected": 0, "duplicates": 0,
                         "missing": 0}
        if restarts:
            self.counters["restarts"] = restarts
        self.timing = _Timing()
        self.state = "starting"
        self.next_seq = 0  # the stream position: seqs below it are done (delivered, or produced)
        # a sharded stage keeps its recent inputs, to recompute what a sibling that went down had not sent
        self._recent: deque[tuple[int, dict[str, Message]]] = deque(maxlen=self.depth)
        self._down: deque[tuple[int, float]] = deque()  # siblings whose token went away, and when
        self._finished: set[int] = set()  # siblings that ended their stream (not down: done)
        self.adapter: Stage | None = None
        self._subs: dict[str, Any] = {}  # upstream stage -> its stream subscriber
        self._pubs: dict[str, Any] = {}
        self._lock = threading.Lock()
        self._tokens: set[str] = set()  # the pipeline's instances holding a liveliness token ("stage/i")
        self._tokens_lock = threading.Lock()  # not _lock: that one is held across (blocking) publications
        # demand: what each live consumer instance ("stage/i") lacks of this stage's stream (their heartbeats'
        # ``needs``), and the positions of the others; a consumer that lacks what this instance's cache no
        # longer holds (several instances restarted one after another) gets it computed again (``_rewind``)
        self._demand: dict[str, tuple[int, bool]] = {}  # and whether it said the same the heartbeat before
        self._positions: dict[str, int] = {}
        self._demand_changed = False
        self._cached: deque[int] = deque(maxlen=self.depth)  # the stream output's seqs in the publication cache
        self._from = 0  # the first seq published since this instance started, restarted or rewound
        self._high = 0  # one past the highest seq this instance has done: below it, a seq is done again
        self._unservable = -1  # the lowest demand already said to be beyond recomputing (said once)
        self._checkpointed = 0  # the seq the last checkpoint (written or restored) goes on from
        self._pending: dict[int, dict[str, Message]] = {}  # a transform's reorder buffer: seq -> inputs so far
        self._totals: dict[str, int] = {}  # upstream stage -> the frame count its end of stream said
        self._observe_until = 0  # seqs below it only rebuild the adapter's memory (a restart), none is published
        self._pace: tuple[float, int] | None = None  # a paced source: (monotonic time, stamp) of its first frame

    # ---- bus helpers -------------------------------------------------------------------------------
    def _publisher(self, key: str):
        """Every key a stage says anything on gets a stream publisher. A plain publisher's samples carry no
        source sequence, so an advanced subscriber (the run's tap, the view) orders them by the router's
        timestamps alone and drops any that arrive after a later-stamped one from another stage: the fuzz test
        once saw 26 of 27 error reports, and ab's per-frame times lost 1-8 of 120 frames per stage."""
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = stream_publisher(self.session, key, self.depth)
        return pub

    def publish(self, output: str, msg: Message) -> None:
        self._publisher(self.ctx.ns.key(self.name, output)).put(encode(msg))
        self.counters["published"] += 1
        if output == self.cls.stream_output:
            self._cached.append(msg.seq)  # type: ignore[attr-defined]

    def report_error(self, key: str, error: str, seq: int | None = None) -> None:
        self.counters["rejected"] += 1
        self.ctx.log(f"rejected message on {key}: {error}")
        report = ErrorReport(stage=self.name, instance=self.ctx.instance, key=key, error=error, seq=seq,
                             count=self.counters["rejected"])
        self._publisher(self.ctx.ns.instance_key(self.name, self.ctx.instance, "error")).put(encode(report))

    def _timed(self, seq: int, stamp_ns: int, seconds: float) -> None:
        """Count the work on ``seq`` in the heartbeat's percentiles and say it on ``<stage>/<instance>/timing``
        (a per-frame time for ``flapstitch ab``'s plot; operational, apart from the verified stream)."""
        self.timing.add(seconds)
        msg = FrameTiming(stage=self.name, instance=self.ctx.instance, seq=seq, stamp_ns=max(0, stamp_ns),
                          ms=round(seconds * 1000.0, 3))
        self._publisher(self.ctx.ns.instance_key(self.name, self.ctx.instance, "timing")).put(encode(msg))

    def status(self) -> StageStatus:
        p50, p95 = self.timing.percentiles()
        counters = dict(self.counters) if self._resuming else dict(self.counters, position=self.next_seq)
        lacks = -1 if self._resuming else self.next_seq if self.memory is not None or not self.state_file else \
            min(self.next_seq, self._checkpointed)  # what a restart from its checkpoint would lack
        needs = {i.stage: lacks for i in self.inputs} or msgspec.UNSET
        if self.adapter is not None:
            counters.update(self.adapter.counters)
        reports = dict(self.adapter.reports) if self.adapter is not None and self.adapter.reports \
            else msgspec.UNSET
        return StageStatus(stage=self.name, instance=self.ctx.instance, pid=os.getpid(), state=self.state,
                           config_hash=self.hash, counters=counters, ms_p50=p50, ms_p95=p95,
                           version=__version__, config=to_json(self.params), impl=self.impl, report=reports,
                           needs=needs)

    def _publish_status(self) -> None:
        with self._lock:
            msg = self.status()
        self._publisher(self.ctx.ns.instance_key(self.name, self.ctx.instance, "status")).put(encode(msg))

    def _heartbeat(self) -> None:
        while not self.stop.wait(self.heartbeat_s):
            self._publish_status()

    def _on_miss(self, n: int) -> None:
        """Samples the transport's recovery did not bring: the caches are fetched again at once, and a seq is
        given up (counted in ``missing``) only if that does not bring it either."""
        self._missed += n
        self.counters["transport_misses"] = self._missed
        self.ctx.log(f"the transport missed {n} samples; fetching the caches again")

    # ---- lifecycle ---------------------------------------------------------------------------------
    def run(self) -> int:
        """Run to end of stream (exit code 0) or until stopped (0 too); raises on an adapter failure."""
        self.adapter = self.cls(self.params, self.ctx)  # first: alive means ready (kernels loaded, files open)
        if self.state_file and not self.resume:
            self.state_file.unlink(missing_ok=True)  # a fresh start: an earlier run's checkpoint is not ours
        self._subs = self._subscribe()
        demand = self.session.declare_subscriber(self.ctx.ns.instance_key("*", "*", "status"), self._on_status)
        token = self.session.liveliness().declare_token(self.ctx.ns.liveliness_key(self.name,
                                                                                  self.ctx.instance))
        tokens = self._watch_tokens()
        barrier = declare_barrier(self.session, self.ctx.ns.barrier_key(f"{self.name}/{self.ctx.instance}"))
        siblings = self._watch_siblings() if self.ctx.count > 1 else None
        beat = threading.Thread(target=self._heartbeat, name="heartbeat", daemon=True)
        finished = False
        try:
            self._publish_status()
            beat.start()
            self.state = "running"
            if self.inputs:
                finished = self._run_transform()
            else:  # a source's stream ends where it stops, also when it is told to (a camera flight's end)
                finished = self._run_source() or self.next_seq > 0
                if self.stop.is_set():
                    self.ctx.log(f"stopped: the stream ends after {self.next_seq} frames")
            if finished:
                for out in self.adapter.finish():
                    self.publish(*out)
                self.publish("eos", EndOfStream(stage=self.name, instance=self.ctx.instance,
                                                count=self.next_seq))
                if self._sink is not None and not self.live and not self.stop.is_set():
                    self._await_sink_end()
            self.state = "finished" if finished else "stopped"
            if finished and self.linger:  # the caches stay up for a consumer that may still restart
                self._publish_status()
                while not self.stop.wait(0.2):
                    self._discard_queue()
                    if (due := self._due()) is not None:  # and what they no longer hold is computed again
                        self._again(due)
        finally:
            self.stop.set()
            if beat.is_alive():
                beat.join(5)  # its last heartbeat must not arrive after the final status
            if not finished:
                self.adapter.save("interrupted")
            self.adapter.close()
            self._publish_status()
            flush(self.session, barrier_wildcard(self.ctx.ns.run))  # the end of stream must not die with us
            if finished and self.state_file:
                self.state_file.unlink(missing_ok=True)
            barrier.undeclare()
            tokens.undeclare()
            for sub in siblings or ():
                sub.undeclare()
            token.undeclare()
            demand.undeclare()
            for sub in [*self._subs.values()] + ([self._sink] if self._sink is not None else []):
                sub.undeclare()
            for pub in self._pubs.values():
                pub.undeclare()
        return 0

    def _again(self, n: int) -> None:
        """After the end of stream: a consumer lacks seq ``n``, which no cache holds any more (it restarted
        from a checkpoint after the instances that held it did): compute or read the stream again from it."""
        self.state = "running"  # its own demand upstream counts while it runs again
        if self.inputs:
            if self._rewind(n, {inp.name for inp in self.inputs}) is not None and self._run_transform():
                for out in self.adapter.finish():
                    self.publish(*out)
        elif not self.live:
            self._produce(self._read_again(n), 0, self.next_seq)
        self.state = "finished"
        self._publish_status()

    def _discard_queue(self) -> None:
        """After the end of stream, what still comes (an upstream's repeats for a restarted consumer) is not
        needed, and a full queue would hold the subscriber's thread: take it out."""
        try:
            while True:
                self.queue.get_nowait()
        except queue.Empty:
            pass

    def _watch_siblings(self) -> list[Any]:
        """Keep ``ctx.alive`` (the live instances of this stage, by index) from their liveliness tokens, and
        which of them ended their stream (their token goes away then too, but nothing is left to do)."""
        self.ctx.alive = set(range(self.ctx.count))  # started together; a token that goes away says otherwise

        def on_eos(sample: zenoh.Sample) -> None:
            try:
                name = decode(sample.payload.to_bytes(), EndOfStream).instance
            except DecodeError:
                return
            if name.isdigit():
                self._finished.add(int(name))

        def on_token(sample: zenoh.Sample) -> None:
            name = str(sample.key_expr).rsplit("/", 1)[-1]
            if not name.isdigit():
                return
            if sample.kind == zenoh.SampleKind.DELETE:
                self._down.append((int(name), time.monotonic()))  # decided in the main loop, see _take_over
            else:
                self.ctx.alive = set(self.ctx.alive or ()) | {int(name)}
        return [self.session.liveliness().declare_subscriber(self.ctx.ns.liveliness_key(self.name, "*"),
                                                             on_token),
                self.session.declare_subscriber(self.ctx.ns.key(self.name, "eos"), on_eos)]

    def _subscribe(self, stages: set[str] | None = None) -> dict[str, Any]:
        """One subscriber per upstream stage (or those of ``stages``), on all its outputs and its end of
        stream: one publisher session's messages stay in order, and one subscriber's callbacks run in that
        order, so an end of stream never overtakes the data before it (with one subscriber per key it could)."""
        by_stage: dict[str, dict[str, Input]] = {}
        for inp in self.inputs:
            if stages is None or inp.stage in stages:
                by_stage.setdefault(inp.stage, {})[inp.output] = inp
        return {stage: StreamSubscriber(self.session, self.ctx.input_ns.key(stage, "*"), self._enqueue(wanted),
                                        self._on_miss) for stage, wanted in by_stage.items()}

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

    def _watch_tokens(self):
        """Follow the pipeline's liveliness tokens as they come and go (``_tokens``): pushed, so a loaded
        machine or a slow link cannot make a live producer look dead, as a query with a timeout can."""
        def on_token(sample: zenoh.Sample) -> None:
            name = "/".join(str(sample.key_expr).split("/")[-2:])
            with self._tokens_lock:
                if sample.kind == zenoh.SampleKind.DELETE:
                    self._tokens.discard(name)
                    self._demand.pop(name, None)
                    self._positions.pop(name, None)
                else:
                    self._tokens.add(name)
        return self.session.liveliness().declare_subscriber(self.ctx.ns.liveliness_key("*", "*"), on_token,
                                                            history=True)

    def _on_status(self, sample: zenoh.Sample) -> None:
        """Take another instance's heartbeat: its position, and what it lacks of this stage's stream."""
        try:
            st = decode(sample.payload.to_bytes(), StageStatus)
        except DecodeError:
            return
        who = f"{st.stage}/{st.instance}"
        if st.stage == self.name:
            return
        running = st.state in ("starting", "running")
        if running and "position" in st.counters:
            self._positions[who] = st.counters["position"]
            if st.stage == self._sink_stage:  # what it holds: a sink restored from its checkpoint says so here
                with self._sink_cv:
                    self._sink_seq = max(self._sink_seq, st.counters["position"] - 1)
                    self._sink_cv.notify_all()
        else:
            self._positions.pop(who, None)
        lacks = st.needs.get(self.name) if isinstance(st.needs, dict) else None
        if running and lacks is not None:
            self._demand[who] = (lacks, self._demand.get(who, (None,))[0] == lacks)
            self._demand_changed = True
        else:
            self._demand.pop(who, None)

    def _consumers(self) -> list[int]:
        """What each live consumer instance lacks of this stage's stream (-1: restarting, not decided)."""
        with self._tokens_lock:
            alive = set(self._tokens)
        return [n for who, (n, _) in list(self._demand.items()) if who in alive]

    def _demanded(self) -> int | None:
        """The first seq any live consumer instance lacks, once every one has said; None if none has."""
        wants = self._consumers()
        return min(wants) if wants and min(wants) >= 0 else None

    def _await_decisions(self, since: float, bound_s: float = 10.0) -> int | None:
        """After a restart: wait (bounded) until every live consumer instance has said what it lacks (one
        restarting too says so once it has chosen where it resumes), then ``_demanded``."""
        while time.monotonic() - since < bound_s and -1 in self._consumers() and not self.stop.is_set():
            time.sleep(0.1)
        return self._demanded()

    def _floor(self) -> int:
        """The lowest seq of the stream output this instance's publication cache still holds."""
        return min(self._cached) if len(self._cached) == self._cached.maxlen else self._from

    def _due(self) -> int | None:
        """A seq a live consumer lacks (all of them have said) that this instance's cache no longer holds
        and it will not publish: the instances that held it died, or a consumer went back to a checkpoint."""
        if not self._demand_changed or self._resuming:
            return None
        self._demand_changed = False
        n = self._demanded()
        if n is None or n >= self._floor():
            return None
        # only a consumer that stands at it (said twice): one that lags but receives is not served twice
        return n if all(steady for m, steady in list(self._demand.values()) if m == n) else None

    def _alive(self, stage: str = "*") -> set[str]:
        """The instances ("stage/i") holding a liveliness token in this pipeline: those followed, and those
        a query finds (the followed set may not have its history yet)."""
        replies = self.session.liveliness().get(self.ctx.ns.liveliness_key(stage, "*"), timeout=1.0)
        found = {"/".join(str(r.ok.key_expr).split("/")[-2:]) for r in replies if r.ok is not None}
        with self._tokens_lock:
            followed = {t for t in self._tokens if stage == "*" or t.split("/")[0] == stage}
        return found | followed

    def _wait_for_peers(self, quiet_s: float = 3.0) -> None:
        """Sources wait until the named stages ("stage": any instance, "stage/i": that one) are alive (their
        subscribers are declared by then, and fetch from the cache whatever reached the router before them);
        what is missing is said once it has been missing for ``quiet_s`` (peers started at the same time take a
        moment), and the wait goes on."""
        missing = set(self.wait_for)
        said, since = "", time.monotonic()
        while missing and not self.stop.is_set():
            alive = self._alive()
            missing -= alive | {a.split("/")[0] for a in alive}
            if missing:
                now = ", ".join(sorted(missing))
                if now != said and time.monotonic() - since > quiet_s:
                    self.ctx.log(f"waiting for {now} to come up (is the other side started?)")
                    said = now
                time.sleep(0.05)

    def _on_sink(self, sample: zenoh.Sample) -> None:
        try:
            head = peek(sample.payload.to_bytes())
        except DecodeError:
            return
        with self._sink_cv:
            if head.type == EndOfStream.__struct_config__.tag:
                self._sink_ended = True
            else:
                self._sink_seq = max(self._sink_seq, head.seq)
            self._sink_cv.notify_all()

    def _await_credit(self, seq: int) -> int | None:
        """Offline sources stay at most ``window`` frames ahead of the last stage they wait for, so no
        consumer's reorder buffer overflows on a long flight (lossless back-pressure end to end). Returns
        early with a seq a consumer lacks and no cache holds (``_due``): the last stage may wait for it."""
        with self._sink_cv:
            while seq - self._sink_seq > self.window and not self.stop.is_set():
                if (due := self._due()) is not None:
                    return due
                self._sink_cv.wait(0.1)
        return None

    # ---- sources -----------------------------------------------------------------------------------
    def _run_source(self) -> bool:
        if self.wait_for and self.window > 0:  # watched until the end of stream has gone through (run)
            self._sink_stage = self.wait_for[-1].split("/")[0]
            self._sink = StreamSubscriber(self.session, self.ctx.ns.key(self._sink_stage, "*"), self._on_sink)
        self._wait_for_peers()
        assert self.adapter is not None
        self.live = self.live or self.adapter.live
        skip, offset = self._resume_point() if self.resume else (0, 0)
        self._from, self._resuming = skip, False
        if skip:
            self.ctx.log(f"resuming: seqs below {skip} are downstream already")
        # after a restart, what the last stage has is published again for the caches at once: the pace
        # (``rate``) goes on from the first frame it lacks
        done = self._produce(skip, offset, self._sink_seq + 1 if self.resume and not self.live else 0)
        while done and self._sink is not None and not self.live:
            due = self._await_delivery()
            if due is None:
                break
            done = self._produce(self._read_again(due), 0, self.next_seq)
        return done

    def _read_again(self, n: int) -> int:
        """A consumer lacks seq ``n``, which no cache holds any more: a fresh adapter reads the source again
        and publishes from ``n`` (a replayable source; a live one's restart declares what it lost)."""
        self.ctx.log(f"a consumer lacks seq {n}, which no cache holds any more: reading again from seq {n}")
        self.counters["rewinds"] = self.counters.get("rewinds", 0) + 1
        assert self.adapter is not None
        self.adapter.close()
        self.adapter = self.cls(self.params, self.ctx)
        self._cached.clear()
        self._from = n
        return n

    def _await_delivery(self, stall_s: float = 30.0) -> int | None:
        """An offline source ends (and may be stopped) only once the last stage has its last frame: across a
        thin link its publication caches are the only copy of what is still in flight. Bounded: after
        ``stall_s`` without progress it ends and says so. Returns early with a seq to read again (``_due``)."""
        last = self.next_seq - 1
        with self._sink_cv:
            seen, since = self._sink_seq, time.monotonic()
            while self._sink_seq < last and time.monotonic() - since < stall_s and not self.stop.is_set():
                if (due := self._due()) is not None:
                    return due
                self._sink_cv.wait(0.2)
                if self._sink_seq != seen:
                    seen, since = self._sink_seq, time.monotonic()
        if self._sink_seq < last:
            self.ctx.log(f"the last stage is at seq {self._sink_seq} of {last} after {stall_s:.0f} s without "
                         "progress; ending without waiting for it")
        return None

    def _await_sink_end(self, bound_s: float = 30.0) -> None:
        """An offline source reports itself finished (and a launcher may stop it) only once the last stage
        has ended its stream too: until then, its end of stream may still be in flight (a thin link, a
        restarting router) and its cache is the only copy. Bounded by ``bound_s`` without a consumer's demand
        to serve, said if reached; what a consumer lacks and no cache holds is read again meanwhile."""
        deadline = time.monotonic() + bound_s
        while not self._sink_ended and time.monotonic() < deadline and not self.stop.is_set():
            if (due := self._due()) is not None:
                self._produce(self._read_again(due), 0, self.next_seq)
                deadline = time.monotonic() + bound_s
            with self._sink_cv:
                self._sink_cv.wait(0.2)
        if not self._sink_ended and not self.stop.is_set():
            self.ctx.log(f"the last stage has not ended its stream {bound_s:.0f} s after this one; going anyway")

    def _resume_point(self) -> tuple[int, int]:
        """After a restart: (seqs a replayable source skips, the seq offset of a live one). A replayable one
        goes on from what its consumers lack (or, if none says, what the last stage lacks); a live source's
        frames go on after the highest seq any stage holds."""
        since = time.monotonic()
        time.sleep(0.5)  # the sink's cache arrives as history
        if not self.live:
            lacks = self._await_decisions(since)
            return self._sink_seq + 1 if lacks is None else lacks, 0
        seen = [self._sink_seq]

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                head = peek(sample.payload.to_bytes())
                seen.append(head.seq)
            except DecodeError:
                pass
        with ExitStack() as subs:  # a second of every waited-for stage's stream, caches included
            for s in dict.fromkeys(self.wait_for):
                subs.enter_context(StreamSubscriber(self.session, self.ctx.ns.key(s.split("/")[0], "*"), on_sample))
            time.sleep(1.0)
        offset = max(seen) + 1
        self.report_error(self.ctx.ns.key(self.name, self.cls.stream_output),
                          f"restarted during a live capture: the frames of the outage are lost; seqs go on at {offset}",
                          offset)
        return 0, offset

    def _produce(self, skip: int, offset: int, caught: int) -> bool:
        """Publish the adapter's frames from seq ``skip`` on (paced by ``rate`` from ``caught``, by credit when
        there is a last stage) until the source ends (True) or a stop; a seq a consumer lacks that no cache
        holds (``_due``) makes it read again from there."""
        assert self.adapter is not None
        paced = self._sink is not None
        produced = self.adapter.produce(self.stop)
        while True:
            t0 = time.perf_counter()
            try:
                out = next(produced)
            except StopIteration:
                return not self.stop.is_set()
            seq = getattr(out[1], "seq", 0)
            if offset:
                out = (out[0], msgspec.structs.replace(out[1], seq=seq + offset))  # type: ignore[type-var]
                seq += offset
            main = out[0] == self.cls.stream_output
            if seq < skip:
                self.next_seq = max(self.next_seq, seq + 1)
                continue
            if main and self.rate and seq >= caught:
                stamp = getattr(out[1], "stamp_ns", 0)
                if self._pace is None:
                    self._pace = (time.monotonic(), stamp)
                delay = (stamp - self._pace[1]) / 1e9 / self.rate - (time.monotonic() - self._pace[0])
                if delay > 0 and self.stop.wait(delay):
                    return False
                t0 = time.perf_counter()
            due = self._due() if main and not self.live else None
            if paced and main:
                if self.live:  # a live source never waits: it drops, once
                    if seq - self._sink_seq > LIVE_WINDOW:
                        out = (out[0], self.adapter.dropped(out[1]))
                elif due is None:
                    waited = time.perf_counter()
                    due = self._await_credit(seq)
                    t0 += time.perf_counter() - waited  # time spent waiting for credit is not work
            if due is not None:
                produced.close()
                skip, caught = self._read_again(due), self.next_seq
                produced = self.adapter.produce(self.stop)
                continue
            with self._lock:
                self.publish(*out)
                if main and seq < self.next_seq:  # read again for a consumer
                    self.counters["republished"] = self.counters.get("republished", 0) + 1
                elif main:
                    self.next_seq = seq + 1
                    self.counters["processed"] += 1
                    self._timed(seq, getattr(out[1], "stamp_ns", 0), time.perf_counter() - t0)
            if self.stop.is_set():
                return False

    # ---- transforms --------------------------------------------------------------------------------
    def _run_transform(self) -> bool:
        """Deliver the stream in seq order until every input's end of stream (True) or a stop; again after
        a rewind (``_rewind``), from where it goes back to."""
        assert self.adapter is not None
        names = {inp.name for inp in self.inputs}
        by_stage = {inp.stage for inp in self.inputs}
        totals, pending = self._totals, self._pending
        if self.resume and self._resuming:
            self._observe_until = self._resume(pending, totals, names)
            self._from = self._observe_until
            self._resuming = False
        next_seq = self._deliver_ready(self.next_seq, pending, names)
        # where and since when the stream stands at a hole, when its caches were last fetched, and how often
        stalled_at, stalled_since, refetched, tries = -1, 0.0, 0.0, 0
        while not self.stop.is_set():
            if len(totals) == len(by_stage) and next_seq >= min(totals.values()):
                return True
            while self._down and time.monotonic() - self._down[0][1] > 0.5:  # its end of stream had time
                self._take_over(self._down.popleft()[0])
            if (due := self._due()) is not None and (rewound := self._rewind(due, names)) is not None:
                next_seq, stalled_at = rewound, -1
            try:
                kind, inp, key, payload = self.queue.get(timeout=0.2)
            except queue.Empty:
                hole = self._hole(next_seq, pending, totals, by_stage)
                now = time.monotonic()
                if hole is None:
                    continue
                if stalled_at != next_seq:
                    stalled_at, stalled_since, tries = next_seq, now, 0
                why = self._verdict(hole, now - stalled_since, tries, ended=len(totals) == len(by_stage))
                if why:
                    self._deliver_incomplete(next_seq, pending.pop(next_seq, {}), names, why)
                    next_seq = self._deliver_ready(next_seq + 1, pending, names)
                    tries, self._missed_used = 0, self._missed
                elif not self._fetching and now - refetched > min(3.0 * 2 ** tries, 24.0) and \
                        (hole == "lost" or now - stalled_since > 3.0):
                    # a reported miss, or a history fetch come back short: once the last fetch has ended, ask
                    # again for what is missing, ever less often (a thin link needs the time to carry the replies)
                    got = pending.get(next_seq, {})
                    self._refetch(next_seq, {inp.stage for inp in self.inputs if inp.name not in got})
                    refetched, tries = now, tries + 1
                continue
            if kind == "eos":
                self._take_eos(key, payload, totals)
                continue
            msg = self._decode(inp, key, payload)
            if msg is None:
                continue
            seq = msg.seq  # type: ignore[attr-defined]
            slot = pending.get(seq)
            if seq < next_seq or (slot is not None and inp.name in slot):
                self.counters["duplicates"] += 1
                continue
            pending.setdefault(seq, {})[inp.name] = msg
            next_seq = self._deliver_ready(next_seq, pending, names)
            if tries and next_seq > stalled_at:  # the seq it stood at came after its caches were fetched again
                self.counters["recovered"] = self.counters.get("recovered", 0) + 1
                tries, self._missed_used = 0, self._missed
        return False

    def _rewind(self, n: int, names: set[str]) -> int | None:
        """A consumer lacks seq ``n``, which no cache holds any more: compute the stream again from there (a
        fresh adapter re-observes the ``memory`` seqs before it; what the upstream caches no longer hold,
        this instance's own demand asks of them in turn). Returns the next seq to deliver, or None if this
        stage cannot (said once)."""
        if self.memory is None:  # its state is the whole stream: only its checkpoint brings it back
            if n != self._unservable:
                self._unservable = n
                self.report_error(self.ctx.ns.key(self.name, self.cls.stream_output),
                                  f"a consumer lacks seq {n}, which no cache holds any more, and this stage "
                                  f"cannot compute it again (it keeps state since seq 0)", n)
            return None
        lo = max(0, n - self.memory)
        self.ctx.log(f"a consumer lacks seq {n}, which no cache holds any more: computing again from seq {lo}")
        self.counters["rewinds"] = self.counters.get("rewinds", 0) + 1
        assert self.adapter is not None
        self.adapter.close()
        self.adapter = self.cls(self.params, self.ctx)
        for seq in [s for s in self._pending if s < lo]:
            del self._pending[seq]
        self._recent.clear()
        self._cached.clear()
        self._from = self._observe_until = n
        self.next_seq = lo
        self._publish_status()  # what it lacks now goes upstream at once
        self._refetch(lo)
        return self._deliver_ready(lo, self._pending, names)

    def _take_eos(self, key: str, payload: bytes, totals: dict[str, int]) -> None:
        try:
            eos = decode(payload, EndOfStream)
        except DecodeError as exc:
            self.report_error(key, str(exc))
            return
        if eos.stage in totals and totals[eos.stage] != eos.count:
            self.report_error(key, f"end of stream says {eos.count} frames, earlier {totals[eos.stage]}")
        totals[eos.stage] = min(eos.count, totals.get(eos.stage, eos.count))

    def _decode(self, inp: Input | None, key: str, payload: bytes) -> Message | None:
        assert inp is not None
        self.counters["received"] += 1
        try:
            return decode(payload, inp.type)
        except DecodeError as exc:
            self.report_error(key, str(exc))
            return None

    def _hole(self, next_seq: int, pending: dict[int, dict[str, Message]], totals: dict[str, int],
              by_stage: set[str]) -> str | None:
        """Whether the stream stands at a seq that has not come while later seqs (or every end of stream)
        have: None if not; "lost" if the transport reported a loss; "gone" if no producer of the missing input
        is alive (a restart gets its grace); "alive" if one is, or if the router is not reachable (restarting),
        and the seq may still come."""
        ahead = any(s > next_seq for s in pending)
        if len(totals) < len(by_stage) and not ahead:
            return None
        if self._missed > self._missed_used and ahead:  # a miss no earlier stall has taken as its own
            return "lost"
        got = pending.get(next_seq, {})
        missing = {inp.stage for inp in self.inputs if inp.name not in got}
        alive = {a.split("/")[0] for a in self._alive()}
        connected = bool(self.session.info.routers_zid() or self.session.info.peers_zid())
        return "alive" if not connected or self.name not in alive or alive & missing else "gone"

    def _verdict(self, hole: str, stalled_s: float, tries: int, *, ended: bool) -> str | None:
        """Why the seq the stream stands at is to be given up, or None to keep waiting (bounded). A reported
        miss is only a hint: zenoh-ext reports one when its recovery query ends short, and that query gives up
        after 10 s (a router restart, a thin link) while the caches still hold the samples; so a seq is lost
        only once two fetches of the caches have ended (every reply in) without it. Producers gone after their
        end of stream (``ended``) finished: they get the short grace, not a restart's."""
        if hole == "gone" and stalled_s > (self.ended_grace_s if ended else self.restart_grace_s):
            return "its producers are gone"
        if hole == "lost" and tries >= 2 and not self._fetching:
            return "the transport lost it and no cache holds it any more"
        if tries >= self.max_refetches:
            return f"it did not come in {stalled_s:.0f} s although its producers are alive"
        return None

    def _refetch(self, seq: int, stages: set[str] | None = None) -> None:
        """Query the publication caches of ``stages`` (default: every upstream stage) for everything they hold,
        into the input queue (consumers drop duplicates); the fetch ends with its final reply or after
        ``refetch_timeout_s``. Only those stages: across a thin link a cache is megabytes."""
        stages = set(self._subs) if stages is None else stages & set(self._subs)
        self.ctx.log(f"the inputs before seq {seq} have not come; fetching the caches of "
                     f"{', '.join(sorted(stages))} again")
        self.counters["refetches"] = self.counters.get("refetches", 0) + 1

        def ended() -> None:
            with self._fetch_lock:
                self._fetching -= 1
        for stage in stages:
            enqueue = self._enqueue({inp.output: inp for inp in self.inputs if inp.stage == stage})

            def on_reply(reply: zenoh.Reply, enqueue=enqueue) -> None:
                if reply.ok is not None:
                    enqueue(reply.ok)
            with self._fetch_lock:
                self._fetching += 1
            self.session.get(f"{self.ctx.input_ns.key(stage, '*')}/@adv/pub/**",
                             zenoh.handlers.Callback(on_reply, ended), target=zenoh.QueryTarget.ALL,
                             consolidation=zenoh.ConsolidationMode.NONE, accept_replies=zenoh.ReplyKeyExpr.ANY,
                             timeout=self.refetch_timeout_s)

    def _resume(self, pending: dict[int, dict[str, Message]], totals: dict[str, int], names: set[str]) -> int:
        """A restart: restore the checkpoint (a stage with whole-stream memory), or collect the upstream
        caches and start where the consumers' demand says, re-observing ``memory`` seqs before it; returns
        the first seq to publish. What the upstream caches no longer hold (they restarted too), this
        instance's demand asks of them (``_due``), down to a source that reads it again."""
        if self.memory is None:
            state = self._load_checkpoint()
            if state is not None:
                self.next_seq = self._checkpointed = state["next_seq"]
                assert self.adapter is not None
                self.adapter.restore(state["adapter"])
                self.ctx.log(f"resuming from the checkpoint at seq {self.next_seq}")
            return self.next_seq
        seen: dict[str, set[int]] = {name: set() for name in names}
        t_start = time.monotonic()
        quiet_since = None
        while not self.stop.is_set():  # the caches arrive as history, in any order; collect them first
            try:
                kind, inp, key, payload = self.queue.get(timeout=0.1)
                quiet_since = None
                if kind == "eos":
                    self._take_eos(key, payload, totals)
                elif (msg := self._decode(inp, key, payload)) is not None:
                    assert inp is not None
                    seen[inp.name].add(msg.seq)  # type: ignore[attr-defined]
                    pending.setdefault(msg.seq, {})[inp.name] = msg  # type: ignore[attr-defined]
            except queue.Empty:
                quiet_since = quiet_since or time.monotonic()
            waited = time.monotonic() - t_start
            # the history has come (it went quiet; a live stream never does: 3 s), every heartbeat by too, and
            # every consumer restarting with this one has decided (10 s at most)
            if waited > 1.5 and (quiet_since is not None and time.monotonic() - quiet_since > 0.3 or waited > 3) \
                    and (-1 not in self._consumers() or waited > 10):
                break
        base = _common_start(seen)
        start = self._demanded()
        if start is None:  # no consumer has said (none is up): below every other position, all have it
            start = min(self._positions.values(), default=base + self.memory if base else 0)
        self.next_seq = max(0, start - self.memory)
        for seq in [s for s in pending if s < self.next_seq]:
            del pending[seq]
        self.ctx.log(f"resuming at seq {self.next_seq}" + (f", publishing from seq {start}" if start > self.next_seq
                                                           else ""))
        return start

    def _load_checkpoint(self) -> dict[str, Any] | None:
        if self.state_file is None or not self.state_file.is_file():
            return None
        try:
            state = pickle.loads(self.state_file.read_bytes())
        except (OSError, pickle.UnpicklingError, EOFError, AttributeError, ImportError) as exc:
            self.ctx.log(f"checkpoint {self.state_file} is unreadable ({exc}); starting from seq 0")
            return None
        if state.get("config_hash") != self.hash:
            self.ctx.log(f"checkpoint {self.state_file} is of another configuration; starting from seq 0")
            return None
        return state

    def _checkpoint(self) -> None:
        """The adapter's state after seq ``next_seq - 1``, replaced atomically, and the readable outputs."""
        assert self.adapter is not None and self.state_file is not None
        data = pickle.dumps({"next_seq": self.next_seq, "config_hash": self.hash,
                             "adapter": self.adapter.snapshot()}, protocol=pickle.HIGHEST_PROTOCOL)
        self.state_file.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.state_file.with_suffix(".tmp")
        tmp.write_bytes(data)
        os.replace(tmp, self.state_file)
        self._checkpointed = self.next_seq
        self.adapter.save("running")

    def _take_over(self, index: int) -> None:
        """A sibling went down: if this is the lowest live instance, recompute the sibling's seqs among the
        recent inputs (what it had not sent yet is among them) with a fresh adapter that first re-observes
        the ``memory`` seqs before; its later seqs this instance owns until it is back (``ctx.owns``)."""
        if index in self._finished or f"{self.name}/{index}" in self._alive(self.name):
            return  # it ended its stream, or it is back already
        alive = (self.ctx.alive or set()) - {index}
        self.ctx.alive = alive
        if self.ctx.index != min(alive | {self.ctx.index}) or self.memory is None:
            return
        recent = list(self._recent)
        self.ctx.log(f"instance {index} is down: recomputing its seqs of the last {len(recent)} and taking "
                     "over its share until it is back")
        shadow = self.cls(self.params, replace(self.ctx, index=index, alive=None))
        start = recent[0][0] + self.memory if recent and recent[0][0] > 0 else 0
        for seq, inputs in recent:
            outs = self._call(shadow, seq, inputs, seq % self.ctx.count == index and seq >= start)
            with self._lock:
                for out in outs:
                    self.publish(*out)
        self.counters["taken_over"] = self.counters.get("taken_over", 0) + 1
        shadow.close()

    def _deliver_ready(self, next_seq: int, pending: dict[int, dict[str, Message]], names: set[str]) -> int:
        """Deliver seqs from ``next_seq`` on while they are complete, or while the buffer is over full (then
        the oldest seq goes as it is, even if nothing of it came); returns the next seq to deliver."""
        while (next_seq in pending and len(pending[next_seq]) == len(names)) or len(pending) > self.max_pending:
            got = pending.pop(next_seq, {})
            if len(got) < len(names):
                self._deliver_incomplete(next_seq, got, names, f"{self.max_pending} later seqs arrived first")
            else:
                self._deliver(next_seq, got, next_seq < self._observe_until)
            next_seq += 1
        return next_seq

    def _deliver_incomplete(self, seq: int, got: dict[str, Message], names: set[str], why: str) -> None:
        """Report what seq lost, then emit the stage's failed output for it (nothing vanishes)."""
        lost = ", ".join(sorted(names - set(got)))
        self.counters["missing"] += 1
        self.report_error(self.ctx.input_ns.key("*", "*"), f"seq {seq} never got its {lost} input; {why}", seq)
        self._deliver(seq, got)

    def _call(self, adapter: Stage, seq: int, inputs: dict[str, Message], owned: bool) -> list[Output]:
        return call(adapter, [inp.name for inp in self.inputs], seq, inputs, owned)

    def _deliver(self, seq: int, inputs: dict[str, Message], observe: bool = False) -> None:
        assert self.adapter is not None
        owned = self.ctx.owns(seq) and not observe
        t0 = time.perf_counter()
        outs = self._call(self.adapter, seq, inputs, owned)
        with self._lock:
            if not observe:
                for out in outs:
                    self.publish(*out)
            if owned and seq < self._high:
                self.counters["republished"] = self.counters.get("republished", 0) + 1
            elif owned:
                self._timed(seq, next((getattr(o[1], "stamp_ns", 0) for o in outs), 0), time.perf_counter() - t0)
                self.counters["processed"] += 1
            self.next_seq = seq + 1
            self._high = max(self._high, self.next_seq)
        if self.ctx.count > 1:
            self._recent.append((seq, inputs))
        if self.memory is None and self.state_file and self.next_seq % self.checkpoint_every == 0:
            self._checkpoint()
