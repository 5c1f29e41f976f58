"""``flapstitch ab RECORDING -o DIR --a k=v ... --b k=v ...``: replay one recording into several variants at
once, on one router, each under its own variant key space (``fs/<run>/<variant>/...``), and compare them
(``pipeline.abreport``: report.md, report.json and pictures).

A variant is a list of ``stage.param=value``, ``stage.impl=module:Class`` (another implementation) and
``graph=FILE`` (another graph); ``--sweep stage.param=v1,v2,...`` makes one variant per value. The
recording's messages are re-published into every variant from the first stage whose configuration,
implementation or wiring differs in any variant (the stages before it are the same for all, so their recorded
outputs are what each variant would compute). A variant whose stage keeps crashing is reported as crashed
while the others complete; each variant's outputs are those of a plain ``replay`` with its settings.
"""
from __future__ import annotations

import json
import threading
import time
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline import __version__
from pipeline.errors import UserError
from pipeline.graph import Graph, load as load_graph
from pipeline.keys import Namespace, check_chunk, run_wildcard
from pipeline.limits import check_finite
from pipeline.outputs import prepare_dir
from pipeline.params import parse_value, resolve, to_json
from pipeline.processes import Child, Supervisor, stage_command
from pipeline.recorder import Recorder
from pipeline.recording import Recording, read
from pipeline.replay import WINDOW, FEED_DEPTH, missing_inputs, namespace_of, partial, promised, recorded_graph, \
    stage_values, upstream_messages
from pipeline.session import declare_barrier, free_tcp_port, open_session
from pipeline.stitch import Watch, write_json
from pipeline.tap import Tap
from pipeline.transport import stream_publisher
from schemas import EndOfStream, encode


@dataclass
class Variant:
    """One arm of the comparison: its name (its key space), graph, parameter overrides and what it changes."""

    name: str
    items: list[str]
    graph: Graph
    sets: dict[str, dict[str, Any]] = field(default_factory=dict)
    values: dict[str, dict[str, Any]] = field(default_factory=dict)
    stages: list[str] = field(default_factory=list)   # what it runs again
    outcome: str = "running"                          # then: complete, crashed: ..., stalled: ...
    watch: Watch | None = None
    sup: Supervisor | None = None

    @property
    def label(self) -> str:
        return " ".join(self.items) or "as recorded"


def parse_variants(given: dict[str, list[str]], sweep: list[str]) -> list[tuple[str, list[str]]]:
    """(name, items) of every variant: ``--a``, ``--b``, ... in order, then one per ``--sweep`` value."""
    out = [(name, items) for name, items in given.items() if items is not None]
    for item in sweep:
        key, sep, values = item.partition("=")
        if not sep or "." not in key or not values:
            raise UserError(f"--sweep {item!r} is not of the form stage.param=v1,v2,... "
                            "(e.g. register.search=full,diamond,arps)")
        for v in values.split(","):
            out.append((check_chunk("a sweep value", f"{key.split('.', 1)[1]}-{v}"), [f"{key}={v}"]))
    if len(out) < 2:
        raise UserError("give at least two variants: --a k=v ... --b k=v ... (or --sweep stage.param=v1,v2)")
    return out


def build_variant(name: str, items: list[str], rec: Recording, base: Graph) -> Variant:
    graph, sets = base, {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise UserError(f"--{name} {item!r} is not of the form stage.param=value, stage.impl=module:Class "
                            "or graph=FILE")
        if key == "graph":
            graph = load_graph(value)
            continue
        stage, dot, param = key.partition(".")
        if not dot or stage not in graph:
            raise UserError(f"--{name} {item!r}: no stage {stage!r} in the graph (stages: {', '.join(graph.names)})")
        if param == "impl":
            graph = graph.with_impl(stage, value, Path.cwd())
        else:
            sets.setdefault(stage, {})[param] = parse_value(value)
    for stage in sets:
        if stage not in graph:
            raise UserError(f"--{name}: no stage {stage!r} in its graph")
    return Variant(check_chunk("variant", name), items, graph, sets)


def _same(rec: Recording, ns: Namespace, v: Variant, stage: str, base: Graph) -> bool:
    """Whether ``stage`` computes in ``v`` what it computed in the recording: same implementation, wiring
    and (resolved) parameters."""
    if stage not in v.graph or stage not in base:
        return False
    mine, theirs = v.graph[stage], base[stage]
    if mine.impl != theirs.impl or mine.inputs != theirs.inputs:
        return False
    recorded = rec.configs(ns.variant).get(f"{stage}/0", {}).get("config")
    if not v.sets.get(stage):
        return True
    vals = dict(json.loads(recorded) if recorded else {}, **v.sets[stage])
    return to_json(resolve(stage, mine.cls.Params, vals)) == (recorded or to_json(resolve(stage, theirs.cls.Params, {})))


def common_upstream(rec: Recording, ns: Namespace, variants: list[Variant], base: Graph) -> list[str]:
    """The recorded stages every variant would compute alike (the sources, then a prefix of the recorded
    order), cut back until the recording holds what the variants' other stages take from them."""
    order = base.names
    upstream = [n.name for n in base.sources]
    for stage in order[len(upstream):]:
        if all(_same(rec, ns, v, stage, base) for v in variants):
            upstream.append(stage)
        else:
            break
    if len(upstream) == len(order):  # no variant differs: run the non-sources again
        upstream = [n.name for n in base.sources]
    while True:
        lacking = [x for v in variants for x in missing_inputs(rec, ns, v.graph, upstream,
                                                              [s for s in v.graph.names if s not in upstream])]
        if not lacking:
            return upstream
        if len(upstream) == len(base.sources):
            raise UserError(f"{rec.path} holds no {' or '.join(sorted(set(lacking)))} messages, which the variants "
                            "take")
        upstream.pop()


def _feed(router, rec_ns: Namespace, variants: list[Variant], msgs, n: int, upstream: list[str],
          stop: threading.Event) -> None:
    """The recording's upstream messages into every variant's key space, at most WINDOW frames ahead of the
    slowest variant still running; their ends of stream; the caches stay until the comparison ends."""
    prefix = f"fs/{rec_ns.run}/{rec_ns.variant}/"
    pubs: dict[str, Any] = {}

    def put(key: str, data: bytes) -> None:
        pub = pubs.get(key)
        if pub is None:
            pub = pubs[key] = stream_publisher(router, key, FEED_DEPTH)
        pub.put(data)
    for m in msgs:
        while not stop.is_set():
            running = [v.watch.updates for v in variants if v.outcome == "running" and v.watch]
            if not running or m.sequence - min(running) <= WINDOW:
                break
            time.sleep(0.002)
        rest = m.topic[len(prefix):]
        for v in variants:
            if v.outcome == "running":
                put(f"fs/{rec_ns.run}/{v.name}/{rest}", m.data)
    for v in variants:
        for stage in upstream:
            put(Namespace(rec_ns.run, v.name).key(stage, "eos"),
                encode(EndOfStream(stage=stage, instance="replay", count=n)))
    stop.wait()
    for pub in pubs.values():
        pub.undeclare()


def ab(file: str, out: str, given: dict[str, list[str]], sweep: list[str], *, force: bool = False,
       max_restarts: int = 2, timeout_s: float = 300.0) -> dict[str, Any]:
    """Run the comparison; returns the report (also written to OUT/report.json and OUT/report.md)."""
    from pipeline.abreport import write_report
    rec = read(file)
    base = recorded_graph(rec, None)
    ns = namespace_of(rec, None, base)
    variants = [build_variant(name, items, rec, base) for name, items in parse_variants(given, sweep)]
    if len({v.name for v in variants}) < len(variants):
        raise UserError("two variants have the same name")
    out_dir = Path(out).resolve()
    upstream = common_upstream(rec, ns, variants, base)
    for v in variants:
        v.stages = [s for s in v.graph.names if s not in upstream]
        v.values = stage_values(rec, ns.variant, v.graph, v.stages, v.sets, out_dir / v.name)
        for stage in v.stages:
            fields = v.graph[stage].cls.Params.__struct_fields__
            if "compare_with" in fields and "compare_with" not in v.sets.get(stage, {}):
                v.values[stage]["compare_with"] = ""  # the comparison is this report
            check_finite(stage, resolve(stage, v.graph[stage].cls.Params, v.values[stage]))
    msgs, n = upstream_messages(rec, ns, base, upstream)
    prepare_dir(out, force, keep=(Path(file),))
    for v in variants:
        (out_dir / v.name).mkdir(parents=True, exist_ok=True)
    logs = out_dir / "logs"
    logs.mkdir(exist_ok=True)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    with ExitStack() as stack:
        router = stack.enter_context(open_session("router", listen=[endpoint]))
        recorder = stack.enter_context(Recorder(out_dir / "recording.mcap"))
        recorder.add_metadata("run", {"command": "ab", "source": str(file), "version": __version__,
                                      "variants": json.dumps({v.name: v.items for v in variants})})
        for v in variants:
            v.watch = Watch(Namespace(ns.run, v.name), v.graph)
            v.sup = Supervisor(max_restarts, lambda text, v=v: print(f"ab {v.name}: {text}", flush=True))

        def on_message(key: str, payload: bytes) -> None:
            recorder.write(key, payload)
            for v in variants:
                v.watch.on_message(key, payload)
        stack.enter_context(Tap(router, run_wildcard(ns.run), on_message))
        stack.enter_context(declare_barrier(router, ns.barrier_key("ab")))
        stop = threading.Event()
        t0 = time.monotonic()
        try:
            for v in variants:
                vns = Namespace(ns.run, v.name)
                for stage in v.stages:
                    node = v.graph[stage]
                    cmd = stage_command(stage, node=node, connect=endpoint, ns=vns, values=v.values[stage],
                                        state_dir=out_dir / ".state")
                    v.sup.start(Child(f"{stage}/0", cmd, logs / f"{v.name}-{stage}-0.log"))
            _wait_up(router, ns, variants, time.monotonic() + 120)
            threading.Thread(target=_feed, args=(router, ns, variants, msgs, n, upstream, stop), daemon=True,
                             name="ab feed").start()
            moved = {v.name: (-1, time.monotonic()) for v in variants}
            while any(v.outcome == "running" for v in variants):
                for v in variants:
                    if v.outcome != "running":
                        continue
                    gave_up = v.sup.poll()
                    now = time.monotonic()
                    if gave_up:
                        v.outcome = f"crashed: {gave_up[0].name} {gave_up[0].why()}"
                        v.sup.stop_all()
                    elif v.watch.done.is_set():
                        v.outcome = "complete"
                    elif v.watch.updates != moved[v.name][0]:
                        moved[v.name] = (v.watch.updates, now)
                    elif now - moved[v.name][1] > timeout_s:
                        v.outcome = f"stalled: no progress for {timeout_s:.0f} s at frame {v.watch.updates}"
                time.sleep(0.1)
        finally:
            stop.set()
            for v in variants:
                v.sup.stop_all()
            stack.close()  # the barrier, the tap (it hands over everything it got), the recorder, the router
    wall = time.monotonic() - t0
    report = write_report(out_dir, rec, ns, variants, upstream, n, wall,
                          partial(rec, n, promised(rec, ns, base, upstream)))
    write_json(out_dir / "report.json", report)
    return report


def _wait_up(router, ns: Namespace, variants: list[Variant], deadline: float) -> None:
    """Until every variant's stages hold their liveliness tokens (or that variant crashed)."""
    while True:
        replies = router.liveliness().get(f"fs/{ns.run}/*/alive/*/*", timeout=1.0)
        parts = [str(r.ok.key_expr).split("/") for r in replies if r.ok is not None]
        alive = {f"{p[2]}/{p[4]}/{p[5]}" for p in parts if len(p) == 6}
        waiting = False
        for v in variants:
            if v.outcome != "running":
                continue
            gave_up = v.sup.poll()
            if gave_up:
                v.outcome = f"crashed: {gave_up[0].name} cannot start: {gave_up[0].why()}"
                v.sup.stop_all()
                continue
            waiting |= not {f"{v.name}/{c.name}" for c in v.sup.children} <= alive
        if not waiting or time.monotonic() > deadline:
            return
        time.sleep(0.1)
