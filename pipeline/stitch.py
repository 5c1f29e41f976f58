"""``flapstitch stitch``: an embedded router, the five stages as separate processes, a recorder, and the
outputs of a run (mosaic.png, transforms.jsonl, summary.json, recording.mcap)."""
from __future__ import annotations

import json
import os
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline import __version__
from pipeline.errors import RunFailed, UserError
from pipeline.keys import Namespace, run_wildcard
from pipeline.params import parse_sets, resolve
from pipeline.processes import Child, Supervisor, stage_command, tail
from pipeline.progress import Progress
from pipeline.recorder import Recorder
from pipeline.session import declare_barrier, free_tcp_port, open_session
from pipeline.tap import Tap
from pipeline.view import start_view, stop_view
from schemas import DecodeError, EndOfStream, MosaicUpdate, StageStatus, decode, peek
from stages.registry import ORDER, load

# `--record lean`: the images after capture are left out (replay regenerates them); everything else stays
LEAN_SKIP = ("/denoise/frame", "/fuse/frame")


@dataclass
class Watch:
    """What the orchestrator learns from the bus: statuses, mosaic progress, the end of the stream."""

    ns: Namespace
    statuses: dict[str, StageStatus] = field(default_factory=dict)
    updates: int = 0            # distinct frames the mosaic has reported (a restarted mosaic repeats some)
    first_frame: float = 0.0    # monotonic time of the source's first frame
    last_update: float = 0.0    # and of the latest mosaic update
    done: threading.Event = field(default_factory=threading.Event)
    errors: int = 0
    latency_s: list[float] = field(default_factory=list)  # per frame: its capture frame to its mosaic update
    _seen: set[int] = field(default_factory=set)
    _captured: dict[int, float] = field(default_factory=dict)  # seq -> monotonic time its frame was seen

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
            elif parts == ["capture", "frame"]:
                self.first_frame = self.first_frame or time.monotonic()
                self._captured.setdefault(peek(payload).seq, time.monotonic())
            elif parts == ["mosaic", "update"]:
                seq = decode(payload, MosaicUpdate).seq
                if seq not in self._seen:
                    self._seen.add(seq)
                    self.last_update = time.monotonic()
                    self.updates += 1
                    if seq in self._captured:
                        self.latency_s.append(self.last_update - self._captured.pop(seq))
            elif parts == ["mosaic", "eos"]:
                decode(payload, EndOfStream)
                self.done.set()
        except DecodeError:
            return


def plan(sets: list[str] | None, overrides: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per-stage parameter values from ``--set`` plus the job's own, validated against each stage."""
    values = parse_sets(sets, ORDER)
    for stage in ORDER:
        values.setdefault(stage, {})
    for stage, vals in overrides.items():
        values.setdefault(stage, {}).update(vals)
    for stage in ORDER:
        resolve(stage, load(stage)[0].Params, values.get(stage, {}))
    return values


def preflight(values: dict[str, dict[str, Any]]) -> int | None:
    """Every stage's own checks before anything starts, and the limits between them (``pipeline.limits``);
    the number of frames the source expects."""
    from pipeline.limits import check_finite, check_sizes
    from stages.capture.sources import SourceError, first_size
    expected, params = None, {}
    for stage in ORDER:
        cls = load(stage)[0]
        params[stage] = resolve(stage, cls.Params, values.get(stage, {}))
        check_finite(stage, params[stage])
        try:
            n = cls.preflight(params[stage])
        except ValueError as exc:
            raise UserError(str(exc)) from None
        expected = n if stage == ORDER[0] else expected
    try:
        check_sizes(params, first_size(params[ORDER[0]].source))
    except SourceError as exc:
        raise UserError(str(exc)) from None
    return expected


def run_pipeline(values: dict[str, dict[str, Any]], out: Path, *, ns: Namespace, label: str,
                 expected: int | None, record: str = "full", instances: dict[str, int] | None = None,
                 feed=None, timeout_s: float = 600.0, meta: dict[str, Any] | None = None,
                 extra: dict[str, Any] | None = None, max_restarts: int = 5, rate: float | None = None,
                 live: bool = False, view: str | None = None) -> dict[str, Any]:
    """Run the stages listed in ``values`` (in pipeline order) on an embedded router until the mosaic's end
    of stream; ``feed`` (if given) replaces capture: it is called (on its own thread) with the router session
    and the Watch once the stages are up, and must publish the source messages. ``view`` (HOST:PORT) starts
    ``flapstitch view`` alongside.

    A stage that crashes is restarted and resumes losslessly (``pipeline.stage``). ``summary.json`` is
    written every few seconds and at every ending, saying how the run ended (``ended``: ``eos``,
    ``interrupted`` or ``failed: ...``); the mosaic stage writes its outputs progressively and when stopped."""
    out.mkdir(parents=True, exist_ok=True)
    logs = out / "logs"
    logs.mkdir(exist_ok=True)
    for old in logs.glob("*.log"):
        old.unlink()
    state = out / ".state"
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    t0 = time.monotonic()
    router = open_session("router", listen=[endpoint])
    viewer = start_view(endpoint, ns.run, view, logs / "view.log") if view else None
    recorder = Recorder(out / "recording.mcap", skip=LEAN_SKIP if record == "lean" else ()) \
        if record != "off" else None
    if recorder and meta:
        recorder.add_metadata("run", meta)
    watch = Watch(ns)

    def on_message(key: str, payload: bytes) -> None:
        if recorder:
            recorder.write(key, payload)
        watch.on_message(key, payload)

    # one ordered, lossless tap feeds both: the recording ends with the last message, the watch sees every
    # update before the end of stream, and the statuses are the final ones
    tap = Tap(router, run_wildcard(ns.run), on_message)
    barrier = declare_barrier(router, ns.barrier_key("stitch"))  # stages flush to the tap before exiting
    progress = Progress(label, expected)
    sup = Supervisor(max_restarts, lambda text: progress.say(f"{label}: {text}"))
    stages = [s for s in ORDER if s in values and (feed is None or s != "capture")]
    downstream = [s for s in stages if s != "capture"]
    ended = "running"

    def write_summary() -> dict[str, Any]:
        summary = summarise(watch, time.monotonic() - t0, sup, recorder)
        summary.update(extra or {}, ended=ended)
        if watch.updates and watch.first_frame:  # throughput once frames flow, without process start-up
            stream = watch.last_update - watch.first_frame  # from the first frame in to the last placement out
            summary["startup_s"] = round(watch.first_frame - t0, 3)
            summary["stream_fps"] = round(watch.updates / stream, 2) if stream > 0 else 0.0
        summary["latency_ms"] = latency(watch.latency_s)
        if ended.startswith("failed") and recorder:
            summary["rebuild"] = f"flapstitch replay {recorder.path} -o {out}-replay"
        write_json(out / "summary.json", summary)
        return summary

    try:
        for name in downstream:
            n = (instances or {}).get(name, 1)
            for i in range(n):
                cmd = stage_command(name, connect=endpoint, ns=ns, instance=str(i), index=i, count=n,
                                    values=values.get(name, {}), state_dir=state)
                sup.start(Child(f"{name}/{i}", cmd, logs / f"{name}-{i}.log"))
        _wait_alive(router, ns, [c.name for c in sup.children], sup, time.monotonic() + 120)
        feeder_error: list[BaseException] = []
        if feed is None:
            cmd = stage_command("capture", connect=endpoint, ns=ns, values=values.get("capture", {}),
                                wait_for=[c.name for c in sup.children], state_dir=state, rate=rate, live=live)
            sup.start(Child("capture/0", cmd, logs / "capture-0.log"))
        else:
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
                                f"{tail(gave_up[0].log, 1) or 'no output'} (log: {gave_up[0].log})")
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
        ended = f"failed: {exc}"
        if recorder and isinstance(exc, RunFailed):
            raise RunFailed(f"{exc}; what was recorded can rebuild the run: flapstitch replay {recorder.path} "
                            f"-o {out}-replay") from None
        raise
    finally:
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # a second Ctrl-C must not cut the outputs short
        progress.close()
        stop_view(viewer)
        sup.stop_all()
        tap.close()
        barrier.undeclare()
        if recorder:
            recorder.close()
        router.close()
        if state.is_dir() and not any(state.iterdir()):
            state.rmdir()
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
            raise RunFailed(f"stage {gave_up[0].name} cannot start: {tail(gave_up[0].log, 1) or 'no output'} "
                            f"(log: {gave_up[0].log})")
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
    st = watch.statuses
    cap = next((v for k, v in st.items() if k.startswith("capture/")), None)
    mos = next((v for k, v in st.items() if k.startswith("mosaic/")), None)
    frames_in = cap.counters.get("position", 0) if cap else (mos.counters.get("position", 0) if mos else 0)
    placed = mos.counters.get("placed", 0) if mos else 0
    failed = mos.counters.get("failed", 0) if mos else 0
    rejected: dict[str, int] = {}
    for v in st.values():
        for name, n in v.counters.items():
            if name.startswith("rejected_") and n:
                rejected[name[len("rejected_"):]] = rejected.get(name[len("rejected_"):], 0) + n
    return {
        "frames_in": frames_in,
        "frames_placed": placed,
        "frames_failed": failed,
        "frames_dropped": cap.counters.get("dropped", 0) if cap else 0,
        "frames_unreadable": cap.counters.get("unreadable", 0) if cap else 0,
        "rejected_implausible": rejected,
        "lost": {k: v.counters["missing"] for k, v in st.items() if v.counters.get("missing")},
        "restarts": sup.restarts(),
        "errors_reported": watch.errors,
        "wall_s": round(wall, 3),
        "fps": round(frames_in / wall, 2) if wall > 0 else 0.0,
        "recording": {"messages": recorder.messages, "bytes": recorder.bytes} if recorder else None,
        "stages": {k: {"pid": v.pid, "state": v.state, "ms_p50": v.ms_p50, "ms_p95": v.ms_p95,
                       "config_hash": v.config_hash, "counters": v.counters}
                   for k, v in sorted(st.items())},
    }


def stitch(source: str, out: str, sets: list[str] | None, *, run: str = "stitch", record: str = "full",
           instances: dict[str, int] | None = None, force: bool = False, rate: float | None = None,
           live: bool = False, view: str | None = None) -> dict[str, Any]:
    """The main job: stitch ``source`` into ``out``; returns the summary (also written to summary.json)."""
    from pipeline.limits import check_instances
    from pipeline.outputs import prepare_dir
    out_dir = Path(out).resolve()
    values = plan(sets, {"capture": {"source": source}, "mosaic": {"output_dir": str(out_dir)}})
    if Path(source).is_dir():  # a survey's photos: close the loops between its flight lines unless told not to
        values["mosaic"].setdefault("adjust", True)
    check_instances(instances or {}, ORDER)
    expected = preflight(values)
    prepare_dir(out, force, keep=(Path(source),))
    ns = Namespace(run, "main")
    return run_pipeline(values, out_dir, ns=ns, label="stitch", expected=expected, record=record,
                        instances=instances, rate=rate, live=live, view=view, extra={"source": source},
                        meta={"command": "stitch", "source": source, "sets": sets or [], "version": __version__})
