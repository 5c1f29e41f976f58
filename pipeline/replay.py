"""``flapstitch replay FILE -o OUT``: re-publish a recording's upstream messages into fresh downstream
stages, write the outputs of a run, and (``--verify``) compare every regenerated message with the recorded one.

``--from STAGE`` names the first stage that runs again (default: the first after the sources): the recorded
outputs of the stages before it in the graph's order (for the default graph, capture's frames and attitude)
are re-published, in recorded order, paced
by their capture stamps (``--rate R``) or as fast as the pipeline takes them (``--rate max``), never more
than a window of frames ahead of the mosaic, so nothing is lost either way.
The graph is the recording's own (kept in its metadata), or ``--graph FILE``.
"""
from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import msgspec
import zenoh

from pipeline import __version__
from pipeline.errors import UserError
from pipeline.keys import Namespace
from pipeline.limits import check_finite, check_instances, check_sizes
from pipeline.outputs import prepare_dir
from pipeline.params import parse_sets, resolve
from pipeline.recording import Recorded, Recording, read
from pipeline.stitch import Watch, run_pipeline
from pipeline.transport import stream_publisher
from schemas import DecodeError, EndOfStream, StageStatus, decode, decode_any, encode
from pipeline.graph import Graph, load as load_graph, parse as parse_graph

WINDOW = 128
FEED_DEPTH = 512  # the recorded messages kept for recovery: deeper than WINDOW plus a stage's memory


def _parse_topic(topic: str, graph: Graph) -> tuple[str, str, str, str] | None:
    """(run, variant, stage, output) of a stream key ``fs/run/variant/stage/output``; None otherwise."""
    parts = topic.split("/")
    if len(parts) != 5 or parts[0] != "fs" or parts[3] not in graph:
        return None
    return parts[1], parts[2], parts[3], parts[4]


def recorded_graph(rec: Recording, file: str | None) -> Graph:
    """``--graph FILE``, else the graph the recording was made with, else the default graph."""
    if file is not None:
        return load_graph(file)
    text = rec.metadata.get("graph", {}).get("toml")
    if text is None:
        return load_graph()
    import tomllib
    return parse_graph(tomllib.loads(text), f"{rec.path} (its recorded graph)")


def namespace_of(rec: Recording, variant: str | None, graph: Graph) -> Namespace:
    sources = {n.name for n in graph.sources}
    found = {(p[0], p[1]) for m in rec.messages if (p := _parse_topic(m.topic, graph)) and p[2] in sources}
    held = sorted({f[1] for f in found})
    if variant:
        found = {f for f in found if f[1] == variant}
    if not found:
        raise UserError(f"{rec.path} holds no messages of {', '.join(sorted(sources))}"
                        + (f" of variant {variant} (it holds {', '.join(held) or 'none'})" if variant else "")
                        + (f" (reading stopped early: {rec.stopped})" if rec.stopped else ""))
    if len(found) > 1:
        raise UserError(f"{rec.path} holds several pipelines ({', '.join(sorted('/'.join(f) for f in found))}); "
                        "pick one with --variant")
    return Namespace(*found.pop())


def stage_values(rec: Recording, variant: str, graph: Graph, stages: list[str], sets: dict[str, dict[str, Any]],
                 out: Path) -> dict[str, dict[str, Any]]:
    """The configuration ``variant`` recorded for each stage to re-run, with ``--set`` on top, validated;
    ``output_dir`` is ``out``, and ``compare_with`` the recorded run's folder if its outputs are beside it."""
    configs = rec.configs(variant)
    values: dict[str, dict[str, Any]] = {}
    for stage in stages:
        recorded = configs.get(f"{stage}/0", {})
        vals = json.loads(recorded["config"]) if recorded.get("config") else {}
        fields = graph[stage].cls.Params.__struct_fields__
        vals = {k: v for k, v in vals.items() if k in fields}  # another implementation may take others
        vals.update(sets.get(stage, {}))
        if "output_dir" in fields:
            vals["output_dir"] = str(out)
        if "compare_with" in fields and "compare_with" not in sets.get(stage, {}):
            run = Path(rec.path).parent  # the recorded run's own outputs, if they are beside it: an A/B picture
            vals["compare_with"] = str(run) if (run / "transforms.jsonl").is_file() and \
                (run / "mosaic.png").is_file() and run.resolve() != out.resolve() else ""
        resolve(stage, graph[stage].cls.Params, vals)
        values[stage] = vals
    return values


def upstream_messages(rec: Recording, ns: Namespace, graph: Graph, upstream: list[str]
                      ) -> tuple[list[Recorded], int]:
    """The recorded stream messages of ``upstream`` stages, cut to the seqs every stream holds (a file cut
    short by a crash replays its complete prefix), and that prefix's length."""
    chosen, streams = [], {}
    for m in rec.messages:
        p = _parse_topic(m.topic, graph)
        if p is None or (p[0], p[1]) != (ns.run, ns.variant) or p[2] not in upstream or p[3] == "eos":
            continue
        chosen.append(m)
        if p[3] == graph[p[2]].cls.stream_output:
            streams.setdefault(m.topic, set()).add(m.sequence)
    if not streams:
        raise UserError(f"{rec.path} holds no recorded output of {', '.join(upstream)} to replay"
                        + (f" (reading stopped early: {rec.stopped})" if rec.stopped else ""))
    n = min(next(i for i in range(len(s) + 1) if i not in s) for s in streams.values())
    return sorted((m for m in chosen if m.sequence < n), key=lambda m: m.log_time), n


def missing_inputs(rec: Recording, ns: Namespace, graph: Graph, upstream: list[str], downstream: list[str]
                   ) -> list[str]:
    """The recorded outputs (``stage/output``) that the re-run stages take from ``upstream`` but the
    recording lacks (a lean recording leaves the images after capture out)."""
    topics = {m.topic for m in rec.messages}
    need = {(inp.stage, inp.output) for stage in downstream for inp in graph[stage].inputs if inp.stage in upstream}
    return sorted(f"{s}/{o}" for s, o in need if ns.key(s, o) not in topics)


def promised(rec: Recording, ns: Namespace, graph: Graph, upstream: list[str]) -> int | None:
    """How many frames the recording says its ``upstream`` stages sent: the largest of their ends of stream,
    of the file summary's message counts of their stream outputs (less the repeats among the readable
    messages: a restarted instance publishes again what others may lack) and of their last heartbeats'
    ``processed`` counters (summed over instances); None if it says nothing."""
    counts = []
    for stage in upstream:
        stream, eos = ns.key(stage, graph[stage].cls.stream_output), ns.key(stage, "eos")
        seqs: list[int] = []
        processed: dict[str, int] = {}
        for m in rec.messages:
            if m.topic == stream:
                seqs.append(m.sequence)
            elif m.topic == eos:
                try:
                    counts.append(decode(m.data, EndOfStream).count)
                except DecodeError:
                    continue
            elif m.topic.startswith(ns.key(stage, "")) and m.topic.endswith("/status"):
                try:
                    st = decode(m.data, StageStatus)
                except DecodeError:
                    continue
                processed[st.instance] = st.counters.get("processed", 0)
        total = rec.counts.get(stream)
        if total is not None:
            counts.append(total - (len(seqs) - len(set(seqs))))
        counts.append(sum(processed.values()) if processed else None)
    known = [c for c in counts if c is not None]
    return max(known) if known else None


def partial(rec: Recording, n: int, promise: int | None) -> str | None:
    """Why a verify of ``n`` replayed frames would not cover the recorded run; None if it does."""
    why = rec.stopped if not rec.complete else ""
    if promise is not None and n < promise:
        return f"replayed {n} of the {promise} frames the recording promises" + (f" ({why})" if why else "")
    if why or promise is None:
        return (f"replayed {n} frames of an incomplete recording ({why or 'no end of stream'}), which does not "
                "say how many it should hold")
    return None


def make_feed(msgs: list[Recorded], n: int, upstream: list[str], ns: Namespace, rate: float | None):
    def feed(session: zenoh.Session, watch: Watch) -> None:
        pubs: dict[str, zenoh.Publisher] = {}
        t0, s0 = time.monotonic(), msgs[0].publish_time if msgs else 0
        for m in msgs:
            while m.sequence - watch.updates > WINDOW and not watch.done.is_set():
                time.sleep(0.002)
            if rate:
                delay = (m.publish_time - s0) / 1e9 / rate - (time.monotonic() - t0)
                if delay > 0:
                    time.sleep(delay)
            pub = pubs.get(m.topic)
            if pub is None:  # a cache as deep as a stage's: a restarted stage gets its inputs again
                pub = pubs[m.topic] = stream_publisher(session, m.topic, FEED_DEPTH)
            pub.put(m.data)
        for stage in upstream:
            key = ns.key(stage, "eos")
            pubs[key] = stream_publisher(session, key, FEED_DEPTH)
            pubs[key].put(encode(EndOfStream(stage=stage, instance="replay", count=n)))
        watch.done.wait()  # the caches must outlive any restart until the run ends
        for pub in pubs.values():
            pub.undeclare()
    return feed


def _first_difference(a: Any, b: Any, path: str = "") -> str:
    if type(a) is not type(b):
        return f"{path or '.'}: {a!r} vs {b!r}"
    if isinstance(a, dict):
        for k in sorted(set(a) | set(b)):
            if a.get(k) != b.get(k):
                return _first_difference(a.get(k), b.get(k), f"{path}.{k}")
    if isinstance(a, list):
        if len(a) != len(b):
            return f"{path}: {len(a)} items vs {len(b)}"
        for i, (x, y) in enumerate(zip(a, b)):
            if x != y:
                return _first_difference(x, y, f"{path}[{i}]")
    if isinstance(a, bytes):
        i = next((i for i, (x, y) in enumerate(zip(a, b)) if x != y), min(len(a), len(b)))
        return f"{path}: bytes differ from offset {i}"
    return f"{path or '.'}: {a!r} vs {b!r}"


def compare(old: Recording, new: Recording, ns: Namespace, graph: Graph, stages: list[str], n: int,
            with_eos: bool = True) -> dict[str, Any]:
    """Compare the regenerated stream messages of ``stages`` (seq < n) in ``ns`` with the recorded ones (an A/B
    recording's other variants are not this replay's), on the topics the recording holds: how many were
    compared, which topics differ (and in how many messages), and the first difference (topic, seq, field). Ends of stream are compared by the length they announce
    (``with_eos``: not for a partial replay, whose recording speaks of a longer stream)."""
    def index(rec: Recording) -> dict[tuple[str, int], Any]:
        """(topic, seq) -> payload; (eos topic, -1) -> the stream lengths its ends of stream say (one per
        instance: the instance count of a replay need not be the recorded one's)."""
        out: dict[tuple[str, int], Any] = {}
        for m in rec.messages:
            p = _parse_topic(m.topic, graph)
            if p is None or (p[0], p[1]) != (ns.run, ns.variant):
                continue
            if p[2] in stages and p[3] == "eos" and with_eos:
                try:
                    count = decode(m.data, EndOfStream).count
                except DecodeError as exc:
                    count = str(exc)
                out[(m.topic, -1)] = out.get((m.topic, -1), frozenset()) | {count}
            elif p[2] in stages and p[3] != "eos" and m.sequence < n:
                out[(m.topic, m.sequence)] = m.data
        return out
    a, b = index(old), index(new)
    topics = {k[0] for k in a}
    differing: dict[str, int] = {}
    first = ""
    for key in sorted(a, key=lambda k: (k[1] if k[1] >= 0 else n, graph.names.index(k[0].split("/")[3]), k[0])):
        topic, seq = key
        where = f"{topic} seq {seq}"
        if a[key] == b.get(key):
            continue
        differing[topic] = differing.get(topic, 0) + 1
        if first:
            continue
        if key not in b:
            first = f"{where}: recorded but not regenerated"
            continue
        if seq < 0:
            first = (f"{topic}: the recorded end of stream says {sorted(a[key], key=str)}, "
                     f"the new one {sorted(b[key], key=str)}")
            continue
        try:
            diff = _first_difference(msgspec.to_builtins(decode_any(a[key])), msgspec.to_builtins(decode_any(b[key])))
        except DecodeError as exc:
            diff = str(exc)
        first = f"{where}: field {diff}"
    if old.complete:
        for key in sorted(set(b) - set(a), key=str):
            if key[0] in topics:
                differing[key[0]] = differing.get(key[0], 0) + 1
                first = first or f"{key[0]} seq {key[1]}: regenerated but not in the recording"
    return {"compared": len(a), "differing_topics": differing, "first_difference": first or None}


def replay(file: str, out: str, *, from_stage: str | None = None, rate: str = "max",
           sets: list[str] | None = None, verify: bool = False, variant: str | None = None,
           record: str = "full", force: bool = False, instances: dict[str, int] | None = None,
           allow_partial: bool = False, graph_file: str | None = None) -> tuple[dict[str, Any], int]:
    """Replay ``file`` into ``out``; the summary and the exit code (1: verify found a difference, or the
    recording is incomplete and ``allow_partial`` was not given)."""
    try:
        speed = None if rate == "max" else float(rate)
    except ValueError:
        speed = -1.0
    if speed is not None and not 0 < speed < float("inf"):
        raise UserError(f"--rate {rate}: give a positive factor (1 = recorded speed) or max")
    if verify and record == "off":
        raise UserError("--verify compares the new recording with the old one: give --record full or lean")
    if record != "off" and Path(file).resolve() == Path(out).expanduser().resolve() / "recording.mcap":
        raise UserError(f"-o {out}: the replay would record over {file}, which it reads; give another folder "
                        "(or --record off)")
    rec = read(file)
    graph = recorded_graph(rec, graph_file)
    order = graph.names  # the sources first
    rerun = order[len(graph.sources):]
    from_stage = from_stage or rerun[0]
    if from_stage not in rerun:
        raise UserError(f"--from {from_stage}: the first stage to run again is one of {', '.join(rerun)}")
    parsed = parse_sets(sets, order)
    ns = namespace_of(rec, variant, graph)
    i = order.index(from_stage)
    upstream, downstream = order[:i], order[i:]
    ignored = [s for s in order if s in parsed and s not in downstream]
    if ignored:
        stage = ignored[0]
        hint = f"replay --from {stage}" if stage in rerun else "stitch the source again"
        raise UserError(f"--set {stage}.{next(iter(parsed[stage]))}: this replay re-publishes {stage}'s recorded "
                        f"messages and runs only {', '.join(downstream)}; to change {stage}, {hint}")
    check_instances(instances or {}, graph, downstream)
    lacking = missing_inputs(rec, ns, graph, upstream, downstream)
    if lacking:
        usable = next((s for s in reversed(rerun[:rerun.index(from_stage)])
                       if not missing_inputs(rec, ns, graph, order[:order.index(s)], order[order.index(s):])), None)
        raise UserError(f"{file} holds no {' or '.join(lacking)} messages, which --from {from_stage} replays "
                        "(a lean recording leaves the images after the source out)"
                        + (f"; replay --from {usable}" if usable else ""))
    out_dir = Path(out).resolve()
    values = stage_values(rec, ns.variant, graph, downstream, parsed, out_dir)
    params = {stage: resolve(stage, graph[stage].cls.Params, values[stage]) for stage in downstream}
    for stage, p in params.items():
        check_finite(stage, p)
    check_sizes(params, first_size(rec, ns, graph))
    msgs, n = upstream_messages(rec, ns, graph, upstream)
    gap = partial(rec, n, promised(rec, ns, graph, upstream))
    prepare_dir(out, force, keep=(Path(file),))
    summary = run_pipeline(values, out_dir, graph=graph, ns=ns, label="replay", expected=n, record=record,
                           instances=instances, feed=make_feed(msgs, n, upstream, ns, speed),
                           meta={"command": "replay", "source": str(file), "from": from_stage, "rate": rate,
                                 "sets": json.dumps(parsed), "graph": graph.origin, "version": __version__})
    summary.update(source=str(file), replayed_from=from_stage, rate=rate, frames_in=n,
                   recording_complete=rec.complete, partial=gap)
    code = 0
    if verify:
        summary["verify"] = compare(rec, read(out_dir / "recording.mcap"), ns, graph, downstream, n,
                                    with_eos=gap is None)
        code = 1 if summary["verify"]["first_difference"] or (gap and not allow_partial) else 0
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary, code


def first_size(rec: Recording, ns: Namespace, graph: Graph) -> tuple[int, int] | None:
    """(width, height) of the recording's first source frame with an image."""
    keys = {ns.key(n.name, n.cls.stream_output): n.cls.outputs[n.cls.stream_output] for n in graph.sources}
    for m in rec.messages:
        if m.topic in keys:
            try:
                frame = decode(m.data, keys[m.topic])
            except DecodeError:
                continue
            if getattr(frame, "image", None) is not None:
                return frame.image.width, frame.image.height
    return None
