"""An in-process harness for stage adapters: no router, no processes (like dora's ``MockNode``), and the
helpers fault tests share (a launch file for one clip, a stage instance's process).

``run_stage(MyStage, {"amount": 0.5}, [("frame", frame0), ("frame", frame1)])`` feeds the messages to the
adapter through the same contract the runner applies (``pipeline.stage.call``: seq order, ownership,
missing inputs, undecodable images, the failed output, ``finish``) and returns what it published. Every
message goes through encode/decode on the way in and out, as on the bus.
"""
from __future__ import annotations

import os
import re
import threading
import time
from pathlib import Path
from typing import Any, Iterable

import msgspec

from pipeline.keys import Namespace
from pipeline.params import resolve
from pipeline.stage import Output, Stage, StageContext, call
from schemas import decode, encode
from schemas.messages import Message


class Outputs(list):
    """What a stage published, in order, as (output, message) pairs; ``counters`` and ``reports`` are the
    adapter's, ``ms`` the time of each owned seq's call (process or failed output; decoding and encoding not
    included), ``finish_ms`` that of ``finish``."""

    counters: dict[str, int]
    reports: dict[str, dict]
    ms: list[float]
    finish_ms: float

    def of(self, output: str) -> list[Message]:
        return [m for o, m in self if o == output]


def _params(cls: type[Stage], params: Any) -> msgspec.Struct:
    if isinstance(params, msgspec.Struct):
        return params
    return resolve(cls.name, cls.Params, dict(params or {}))


def _published(cls: type[Stage], out: Output) -> Output:
    name, msg = out
    if name not in cls.outputs:
        raise TypeError(f"{cls.__name__} published on {name!r}, which is not one of its outputs "
                        f"({', '.join(cls.outputs)})")
    return name, decode(encode(msg), cls.outputs[name])


def run_stage(cls: type[Stage], params: Any = None, messages: Iterable[tuple[str, Message]] = (), *,
              seqs: int | None = None, index: int = 0, count: int = 1) -> Outputs:
    """Run adapter ``cls`` (``params``: a dict of its parameters or its Params) on ``messages`` ((port,
    message) pairs, any order) as instance ``index`` of ``count``, for seqs 0..``seqs``-1 (default: up to
    the highest seq given; a seq a port lacks gets the failed output). A source runs ``produce`` to its end."""
    p = _params(cls, params)
    ctx = StageContext(ns=Namespace("test", "main"), input_ns=Namespace("test", "main"), index=index,
                       count=count, log_prefix=f"{cls.name}: ")
    adapter = cls(p, ctx)
    outputs = Outputs()
    outputs.ms, outputs.finish_ms = [], 0.0

    def deliver(seq: int, inputs: dict[str, Message]) -> None:
        t0 = time.perf_counter()
        outs = call(adapter, list(cls.inputs), seq, inputs, ctx.owns(seq))
        if ctx.owns(seq):
            outputs.ms.append((time.perf_counter() - t0) * 1000.0)
        outputs.extend(_published(cls, o) for o in outs)
    try:
        if not cls.inputs:
            outputs.extend(_published(cls, o) for o in adapter.produce(threading.Event()))
        else:  # reordered by seq as the runner does; messages given in seq order stream through
            pending: dict[int, dict[str, Message]] = {}
            next_seq = 0
            for port, msg in messages:
                if port not in cls.inputs:
                    raise TypeError(f"{cls.__name__} has no input port {port!r} ({', '.join(cls.inputs)})")
                msg = decode(encode(msg), cls.inputs[port])
                pending.setdefault(msg.seq, {})[port] = msg  # type: ignore[attr-defined]
                while len(pending.get(next_seq, ())) == len(cls.inputs):
                    deliver(next_seq, pending.pop(next_seq))
                    next_seq += 1
            n = seqs if seqs is not None else max(max(pending, default=-1) + 1, next_seq)
            for seq in range(next_seq, n):
                deliver(seq, pending.pop(seq, {}))
        t0 = time.perf_counter()
        outputs.extend(_published(cls, o) for o in adapter.finish())
        outputs.finish_ms = (time.perf_counter() - t0) * 1000.0
    finally:
        adapter.close()
    outputs.counters = dict(adapter.counters)
    outputs.reports = dict(adapter.reports)
    return outputs


def flight_toml(source: Path, port: int, run: str, out: Path, *, instances: int = 1, max_restarts: int = 5,
                max_frames: int = 0) -> str:
    """A launch file: a router on loopback ``port`` and the five stages on ``source`` (``instances`` of
    register; capture stops after ``max_frames``, 0: every frame), without a recording."""
    return f"""[pipeline]
run = "{run}"
connect = "tcp/127.0.0.1:{port}"
max_restarts = {max_restarts}
out = "{out}"
record = "off"

[router]
listen = ["tcp/127.0.0.1:{port}"]

[stages.capture]
set = {{ source = "{source}", max_frames = {max_frames} }}
[stages.denoise]
[stages.register]
instances = {instances}
[stages.fuse]
[stages.mosaic]
set = {{ output_dir = "{{out}}" }}
"""


def stage_process(run: str, stage: str, instance: str = "0") -> int | None:
    """The pid of stage instance ``stage/instance`` of run ``run``, found in /proc as an operator would."""
    pattern = re.compile(rf"pipeline\.cli stage {stage} .*--run {run} .*--instance {instance} ")
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                cmd = Path(f"/proc/{entry}/cmdline").read_bytes().replace(b"\0", b" ").decode()
            except OSError:
                continue
            if pattern.search(cmd + " "):
                return int(entry)
    return None
