"""``flapstitch stitch``: an embedded router, the five stages as separate processes, a recorder, and the
outputs of a run (mosaic.png, transforms.jsonl, summary.json, recording.mcap)."""
from __future__ import annotations

import json
import os
import shutil
import signal
import threading
import time
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from pipeline import __version__
from pipeline.errors import RunFailed, UserError
from pipeline.graph import Graph, lean_skip, load as load_graph
from pipeline.keys import Namespace, run_wildcard
from pipeline.params import parse_sets, resolve
from pipeline.processes import Child, Supervisor, stage_command
from pipeline.progress import Progress
from pipeline.recorder import Recorder
from pipeline.session import declare_barrier, free_tcp_port, open_session
from pipeline.tap import Tap
from pipeline.view import check_listen, start_view, stop_view
from schemas import DecodeError, EndOfStream, StageStatus, decode, peek

@dataclass
class Watch:
    """What the orchestrator learns from the bus: statuses, the sinks' progress, the end of the stream."""

    ns: Namespace
    graph: Graph = field(default_factory=load_graph)
    statuses: dict[str, StageStatus] = field(default_factory=dict)
    updates: int = 0            # distinct frames every sink has reported (a restarted sink repeats some)
    first_frame: float = 0.0    # monotonic time of the source's first frame
    last_update: float = 0.0    # and of the latest sink update
    done: threading.Event = field(default_factory=threading.Event)
    errors: int = 0
    latency_s: list[float] = field(default_factory=list)  # per frame: its source message to its first sink update
    _captured: dict[int, float] = field(default_factory=dict)  # seq -> monotonic time its source message was seen
    _seen: dict[str, set[int]] = field(default_factory=dict)
    _ended: set[str] = field(default_factory=set)

    def __post_init__(self) -> None:
        self._firsts = {(n.name, n.cls.stream_output) for n in self.graph.sources}
        self._sinks = {(n.name, n.cls.stream_output) for n in self.graph.sinks}
        self._seen = {n.name: set() for n in self.graph.sinks}

    def key_exprs(self) -> list[str]:
        """The keys ``on_message`` reads (statuses, error reports, the sources' and sinks' streams, the sinks'
        ends): what a launcher that records nothing subscribes to. Across a radio link the run's other
        traffic (the ground's raw frames: 28 MB in a 60-frame flight) would take the link's whole capacity."""
        prefix = f"fs/{self.ns.run}/{self.ns.variant}/"
        keys = [f"{prefix}*/*/status", f"{prefix}*/*/error"]
        keys += [f"{prefix}{name}/{output}" for name, output in sorted(self._firsts | self._sinks)]
        keys += [f"{prefix}{name}/eos" for name in sorted(self._seen)]
        return keys

    def on_message(self, key: str, payload: bytes) -> None:
        """One message of the pipeline's namespace (the rest of the run is ignored)."""
        prefix = f"fs/{self.ns.run}/{self.ns.variant}/"
        if not key.startswith(prefix):
            return
        parts = key[len(prefix):].split("/")
        try:
            if len(parts) == 3 and parts[2] == "status":
                st = decode(payload, StageStatus)
                self.statuses[f"{st.stage}/{st.instance}"] = st
            elif len(parts) == 3 and parts[2] == "error":
                self.errors += 1
            elif len(parts) != 2:
                return
            elif tuple(parts) in self._firsts:
                self.first_frame = self.first_frame or time.monotonic()
                self._captured.setdefault(peek(payload).seq, time.monotonic())
            elif tuple(parts) in self._sinks:
                seq = peek(payload).seq
                seen = self._seen[parts[0]]
                if seq not in seen:
                    seen.add(seq)
                    self.last_update = time.monotonic()
                    self.updates = min(len(v) for v in self._seen.values())
                    if seq in self._captured:
                        self.latency_s.append(self.last_update - self._captured.pop(seq))
            elif parts[1] == "eos" and parts[0] in self._seen:
                decode(payload, EndOfStream)
                self._ended.add(parts[0])
                if self._ended == set(self._seen):
                    self.done.set()
        except DecodeError:
            return


def plan(sets: list[str] | None, overrides: dict[str, dict[str, Any]], graph: Graph) -> dict[str, dict[str, Any]]:
    """Per-stage parameter values from ``--set`` plus the job's own, validated against each stage."""
    values = parse_sets(sets, graph.names)
    for stage in graph.names:
        values.setdefault(stage, {})
    for stage, vals in overrides.items():
        for key, value in vals.items():
            given = values[stage].get(key, value)
            if given != value:  # e.g. --set capture.source=B beside the command's own source A
                raise UserError(f"--set {stage}.{key}={given}: the command sets it itself ({value}); give it as "
                                "the command's argument instead")
        values.setdefault(stage, {}).update(vals)
    for node in graph.nodes:
        resolve(node.name, node.cls.Params, values.get(node.name, {}))
    return values


def preflight(values: dict[str, dict[str, Any]], graph: Graph) -> int | None:
    """Every stage's own checks before anything starts, and the limits between them (``pipeline.limits``);
    the number of frames the source expects."""
    from pipeline.limits import check_finite, check_sizes
    expected, size, params = None, None, {}
    for node in graph.nodes:
        params[node.name] = resolve(node.name, node.cls.Params, values.get(node.name, {}))
        check_finite(node.name, params[node.name])
        try:
            n = node.cls.preflight(params[node.name])
            if not node.inputs:
                expected, size = n, node.cls.frame_size(params[node.name])
        except ValueError as exc:
            raise UserError(str(exc)) from None
    check_sizes(params, size)
    return expected


def run_pipeline(values: dict[str, dict[str, Any]], out: Path, *, ns: Namespace, label: str, graph: Graph | None = None,
                 expected: int | None, record: str = "full", instances: dict[str, int] | None = None,
                 feed=None, timeout_s: float = 600.0, meta: dict[str, Any] | None = None,
                 extra: dict[str, Any] | None = None, max_restarts: int = 5, rate: float | None = None,
                 live: bool = False, view: str | None = None) -> dict[str, Any]:
    """Run the stages of ``graph`` listed in ``values`` (in topological order) on an embedded router until
    every sink's end of stream; ``feed`` (if given) replaces the sources: it is called (on its own thread)
    with the router session and the Watch once the stages are up, and must publish the upstream messages.
    ``view`` (HOST:PORT) starts ``flapstitch view`` alongside.

    A stage that crashes is restarted and resumes losslessly (``pipeline.stage``). ``summary.json`` is
    written every few seconds and at every ending, saying how the run ended (``ended``: ``eos``,
    ``interrupted`` or ``failed: ...``); the mosaic stage writes its outputs progressively and when stopped."""
    graph = graph or load_graph()
    out.mkdir(parents=True, exist_ok=True)
    logs = out / "logs"
    logs.mkdir(exist_ok=True)
    for old in logs.glob("*.log"):
        old.unlink()
    state = out / ".state"
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    t0 = time.monotonic()
    with ExitStack() as stack:
        router = stack.enter_context(open_session("router", listen=[endpoint]))
        viewer = start_view(endpoint, ns.run, view, logs / "view.log") if view else None
        stack.callback(stop_view, viewer)
        recorder = stack.enter_context(Recorder(out / "recording.mcap", skip=lean_skip(graph) if record == "lean"
                                                else ())) if record != "off" else None
        if recorder and meta:
            recorder.add_metadata("run", meta)
        if recorder:
            recorder.add_metadata("graph", {"toml": graph.dump()})
        watch = Watch(ns, graph)

        def on_message(key: str, payload: bytes) -> None:
            if recorder:
                recorder.write(key, payload)
            watch.on_message(key, payload)

        # one ordered, lossless tap feeds both: the recording ends with the last message, the watch sees every
        # update before the end of stream, and the statuses are the final ones
        stack.enter_context(Tap(router, run_wildcard(ns.run), on_message))
        stack.enter_context(declare_barrier(router, ns.barrier_key("stitch")))  # stages flush to the tap before exit
        progress = Progress(label, expected)
        sup = Supervisor(max_restarts, lambda text: progress.say(f"{label}: {text}"))
        stack.callback(sup.stop_all)
        stack.callback(progress.close)
        downstream = [n for n in graph.nodes if n.name in values and n.inputs]
        sources = [n for n in graph.sources if n.name in values] if feed is None else []
        ended, failed = "running", False  # failed: the run ended in an error (``ended`` says which, for people)

        def write_summary() -> dict[str, Any]:
            summary = summarise(watch, time.monotonic() - t0, sup, recorder)
            summary.update(extra or {}, ended=ended)
            if watch.updates and watch.first_frame:  # throughput once frames flow, without process start-up
                stream = watch.last_update - watch.first_frame  # from the first frame in to the last placement out
                summary["startup_s"] = round(watch.first_frame - t0, 3)
                summary["stream_fps"] = round(watch.updates / stream, 2) if stream > 0 else 0.0
            summary["latency_ms"] = latency(watch.latency_s)
            if failed and recorder:
                summary["rebuild"] = f"flapstitch replay {recorder.path} -o {out}-replay"
            write_json(out / "summary.json", summary)
            return summary

        try:
            for node in downstream:
                n = (instances or {}).get(node.name, 1)
                for i in range(n):
                    cmd = stage_command(node.name, node=node, connect=endpoint, ns=ns, instance=str(i), index=i,
                                        count=n, values=values.get(node.name, {}), state_dir=state)
                    sup.start(Child(f"{node.name}/{i}", cmd, logs / f"{node.name}-{i}.log"))
            feeder_error: list[BaseException] = []
            waiting = [c.name for c in sup.children]  # in topological order: the last is a sink, for the credit
            for node in sources:  # started with the others: a source sends nothing until they are alive
                cmd = stage_command(node.name, node=node, connect=endpoint, ns=ns, values=values.get(node.name, {}),
                                    wait_for=waiting, state_dir=state, rate=rate, live=live)
                sup.start(Child(f"{node.name}/0", cmd, logs / f"{node.name}-0.log"))
            write_summary()  # from the start: a run killed while its stages start up still says it was running
            _wait_alive(router, ns, waiting, sup, time.monotonic() + 120)
            if feed is not None:
                def run_feed() -> None:
                    try:
                        feed(router, watch)
                    except BaseException as exc:  # noqa: BLE001 - reported by the main loop
                        feeder_error.append(exc)
                threading.Thread(target=run_feed, name="feed", daemon=True).start()
            last, last_change, last_summary = -1, time.monotonic(), time.monotonic()
            while not watch.done.is_set():
                gave_up = sup.poll()
                if gave_up:
                    raise RunFailed(f"stage {gave_up[0].name} kept crashing ({gave_up[0].restarts} restarts): "
                                    f"{gave_up[0].why()} (log: {gave_up[0].log})")
                if feeder_error:
                    raise feeder_error[0]
                now = time.monotonic()
                if watch.updates != last:
                    last, last_change = watch.updates, now
                    progress.update(last)
                elif now - last_change > timeout_s:
                    raise RunFailed(f"no progress for {timeout_s:.0f} s; stage logs are in {logs}")
                if now - last_summary > 2.0:
                    write_summary()
                    last_summary = now
                watch.done.wait(0.1)
            progress.update(watch.updates)
            ended = "eos"
        except KeyboardInterrupt:
            ended = "interrupted"
            raise
        except (RunFailed, UserError) as exc:
            ended, failed = f"failed: {exc}", True
            if recorder and isinstance(exc, RunFailed):
                raise RunFailed(f"{exc}; what was recorded can rebuild the run: flapstitch replay {recorder.path} "
                                f"-o {out}-replay") from None
            raise
        finally:
            signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not cut the outputs short
            # in reverse: the progress line, the stages, the barrier, the tap (it hands over everything it got),
            # the recorder, the view, the router
            stack.close()
            shutil.rmtree(state, ignore_errors=True)  # checkpoints serve restarts within this run only
            summary = write_summary()
            signal.signal(signal.SIGINT, signal.default_int_handler)
    return summary


def write_json(path: Path, doc: dict[str, Any]) -> None:
    """Replace ``path`` atomically with ``doc`` as indented JSON."""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(doc, indent=2) + "\n")
    os.replace(tmp, path)


def _wait_alive(router, ns: Namespace, instances: list[str], sup: Supervisor, deadline: float) -> None:
    """Wait until every stage instance ("stage/i") holds its liveliness token: the source must not start
    while one instance of a stage could still miss the first frames."""
    missing = set(instances)
    while missing:
        gave_up = sup.poll()
        if gave_up:
            raise RunFailed(f"stage {gave_up[0].name} cannot start: {gave_up[0].why()} (log: {gave_up[0].log})")
        replies = router.liveliness().get(ns.liveliness_key("*", "*"), timeout=1.0)
        missing -= {"/".join(str(r.ok.key_expr).split("/")[-2:]) for r in replies if r.ok is not None}
        if missing and time.monotonic() > deadline:
            raise RunFailed(f"stage instances {', '.join(sorted(missing))} did not start; see their logs")
        if missing:
            time.sleep(0.05)


def latency(values: list[float]) -> dict[str, Any]:
    """p50/p95 (ms) of capture-frame-to-mosaic-update times, as the orchestrator's tap saw both messages
    (one clock). Operational data like the stages' timings: it never enters a replayed result."""
    if not values:
        return {"frames": 0, "p50": None, "p95": None}
    p50, p95 = np.percentile(np.asarray(values) * 1000.0, [50, 95])
    return {"frames": len(values), "p50": round(float(p50), 2), "p95": round(float(p95), 2)}


def summarise(watch: Watch, wall: float, sup: Supervisor, recorder: Recorder | None) -> dict[str, Any]:
    """The run in numbers: frames in (the sources), placed and failed (the sinks' counters), losses, rejections,
    restarts and every instance's status."""
    st = watch.statuses

    def total(nodes, counter: str) -> int:
        names = {n.name for n in nodes}
        return sum(v.counters.get(counter, 0) for k, v in st.items() if k.split("/")[0] in names)
    frames_in = total(watch.graph.sources, "position") or total(watch.graph.sinks, "position")
    rejected: dict[str, int] = {}
    for v in st.values():
        for name, n in v.counters.items():
            if name.startswith("rejected_") and n:
                rejected[name[len("rejected_"):]] = rejected.get(name[len("rejected_"):], 0) + n
    reports: dict[str, Any] = {}  # what stages estimated (sharded instances agree: the first one's)
    for _, v in sorted(st.items()):
        for topic, values in ({} if v.report is msgspec.UNSET else v.report).items():
            reports.setdefault(topic, dict(values, stage=v.stage))
    return {
        "frames_in": frames_in,
        "frames_placed": total(watch.graph.sinks, "placed"),
        "frames_failed": total(watch.graph.sinks, "failed"),
        "frames_dropped": total(watch.graph.sources, "dropped"),
        "frames_unreadable": total(watch.graph.sources, "unreadable"),
        "rejected_implausible": rejected,
        **({"reports": reports} if reports else {}),
        "lost": {k: v.counters["missing"] for k, v in st.items() if v.counters.get("missing")},
        # what the transport reported missed, how often a stage fetched its producers' caches again, and the
        # seqs that then came (a seq neither recovered nor lost came without a stall); how often an instance
        # computed or read its stream again for a consumer whose seqs no cache held, and the frames it did again
        "recovery": {c: sum(v.counters.get(c, 0) for v in st.values())
                     for c in ("transport_misses", "refetches", "recovered", "rewinds", "republished")},
        "restarts": sup.restarts(),
        "errors_reported": watch.errors,
        "wall_s": round(wall, 3),
        "fps": round(frames_in / wall, 2) if wall > 0 else 0.0,
        "recording": {"messages": recorder.messages, "bytes": recorder.bytes} if recorder else None,
        "stages": {k: {"pid": v.pid, "state": v.state, "ms_p50": v.ms_p50, "ms_p95": v.ms_p95,
                       "config_hash": v.config_hash, "counters": v.counters}
                   for k, v in sorted(st.items())},
    }


def job_values(graph: Graph, source: str, out_dir: Path) -> dict[str, dict[str, Any]]:
    """What a job sets by itself: the sources' ``source`` parameter and every ``output_dir``."""
    values: dict[str, dict[str, Any]] = {}
    for node in graph.nodes:
        fields = node.cls.Params.__struct_fields__
        v = values.setdefault(node.name, {})
        if not node.inputs and "source" in fields:
            v["source"] = source
        if "output_dir" in fields:
            v["output_dir"] = str(out_dir)
    return values


def stitch(source: str, out: str, sets: list[str] | None, *, run: str = "stitch", record: str = "full",
           instances: dict[str, int] | None = None, force: bool = False, rate: float | None = None,
           live: bool = False, view: str | None = None, graph_file: str | None = None) -> dict[str, Any]:
    """The main job: stitch ``source`` into ``out`` through the default graph (or ``graph_file``); returns the
    summary (also written to summary.json)."""
    from pipeline.limits import check_instances
    from pipeline.outputs import prepare_dir
    graph = load_graph(graph_file)
    out_dir = Path(out).resolve()
    values = plan(sets, job_values(graph, source, out_dir), graph)
    if Path(source).is_dir():  # a survey's photos: close the loops between its flight lines unless told not to
        for node in graph.nodes:
            if "adjust" in node.cls.Params.__struct_fields__:
                values[node.name].setdefault("adjust", True)
    check_instances(instances or {}, graph)
    expected = preflight(values, graph)
    if view:
        check_listen(view)  # before the output folder is touched: a typo must not cost an earlier run
    prepare_dir(out, force, keep=(Path(source),))
    ns = Namespace(run, "main")
    return run_pipeline(values, out_dir, graph=graph, ns=ns, label="stitch", expected=expected, record=record,
                        instances=instances, rate=rate, live=live, view=view, extra={"source": source},
                        meta={"command": "stitch", "source": str(source), "sets": sets or [],
                              "graph": graph.origin, "version": __version__})
