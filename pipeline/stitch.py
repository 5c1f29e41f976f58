"""``flapstitch stitch``: an embedded router, the five stages as separate processes, a recorder, and the
outputs of a run (mosaic.png, transforms.jsonl, summary.json, recording.mcap)."""
from __future__ import annotations

import json
import subprocess
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline import __version__
from pipeline.errors import UserError
from pipeline.keys import Namespace, run_wildcard
from pipeline.params import parse_sets, resolve
from pipeline.processes import spawn, stage_command, tail
from pipeline.progress import Progress
from pipeline.recorder import Recorder
from pipeline.session import declare_barrier, free_tcp_port, open_session
from pipeline.tap import Tap
from pipeline.view import start_view, stop_view
from schemas import DecodeError, EndOfStream, MosaicUpdate, StageStatus, decode
from stages.registry import ORDER, load

# `--record lean`: the images after capture are left out (replay regenerates them); everything else stays
LEAN_SKIP = ("/denoise/frame", "/fuse/frame")


@dataclass
class Watch:
    """What the orchestrator learns from the bus: statuses, mosaic progress, the end of the stream."""

    ns: Namespace
    statuses: dict[str, StageStatus] = field(default_factory=dict)
    updates: int = 0
    first_frame: float = 0.0    # monotonic time of the source's first frame
    last_update: float = 0.0    # and of the latest mosaic update
    done: threading.Event = field(default_factory=threading.Event)
    errors: int = 0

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
            elif parts == ["mosaic", "update"]:
                decode(payload, MosaicUpdate)
                self.last_update = time.monotonic()
                self.updates += 1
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
    """Every stage's own checks before anything starts; the number of frames the source expects."""
    expected = None
    for stage in ORDER:
        cls = load(stage)[0]
        try:
            n = cls.preflight(resolve(stage, cls.Params, values.get(stage, {})))
        except ValueError as exc:
            raise UserError(str(exc)) from None
        expected = n if stage == ORDER[0] else expected
    return expected


def run_pipeline(values: dict[str, dict[str, Any]], out: Path, *, ns: Namespace, label: str,
                 expected: int | None, record: str = "full", instances: dict[str, int] | None = None,
                 feed=None, timeout_s: float = 600.0, meta: dict[str, Any] | None = None,
                 view: str | None = None) -> dict[str, Any]:
    """Run the stages listed in ``values`` (in pipeline order) on an embedded router until the mosaic's end
    of stream; ``feed`` (if given) replaces capture: it is called (on its own thread) with the router session
    and the Watch once the stages are up, and must publish the source messages. ``view`` (HOST:PORT) starts
    ``flapstitch view`` alongside."""
    out.mkdir(parents=True, exist_ok=True)
    logs = out / "logs"
    logs.mkdir(exist_ok=True)
    for old in logs.glob("*.log"):
        old.unlink()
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
    procs: dict[str, tuple[subprocess.Popen, Path]] = {}
    handles = []
    stages = [s for s in ORDER if s in values and (feed is None or s != "capture")]
    downstream = [s for s in stages if s != "capture"]
    progress = Progress(label, expected)
    try:
        for name in downstream:
            n = (instances or {}).get(name, 1)
            for i in range(n):
                log = logs / f"{name}-{i}.log"
                cmd = stage_command(name, connect=endpoint, ns=ns, instance=str(i), index=i, count=n,
                                    values=values.get(name, {}))
                proc, fh = spawn(cmd, log)
                procs[f"{name}/{i}"] = (proc, log)
                handles.append(fh)
        _wait_alive(router, ns, list(procs), procs, time.monotonic() + 120)
        feeder_error: list[BaseException] = []
        if feed is None:
            log = logs / "capture-0.log"
            cmd = stage_command("capture", connect=endpoint, ns=ns, values=values.get("capture", {}),
                                wait_for=downstream)
            proc, fh = spawn(cmd, log)
            procs["capture/0"] = (proc, log)
            handles.append(fh)
        else:
            def run_feed() -> None:
                try:
                    feed(router, watch)
                except BaseException as exc:  # noqa: BLE001 - reported by the main loop
                    feeder_error.append(exc)
            threading.Thread(target=run_feed, name="feed", daemon=True).start()
        last, last_change = -1, time.monotonic()
        while not watch.done.is_set():
            _check_processes(procs)
            if feeder_error:
                raise feeder_error[0]
            if watch.updates != last:
                last, last_change = watch.updates, time.monotonic()
                progress.update(last)
            elif time.monotonic() - last_change > timeout_s:
                raise UserError(f"no progress for {timeout_s:.0f} s; stage logs are in {logs}")
            watch.done.wait(0.1)
        progress.update(watch.updates)
        _join(procs, 30.0)
    finally:
        progress.close()
        stop_view(viewer)
        for proc, _ in procs.values():
            if proc.poll() is None:
                proc.terminate()
        for proc, _ in procs.values():
            try:
                proc.wait(5)
            except subprocess.TimeoutExpired:
                proc.kill()
        for fh in handles:
            if fh:
                fh.close()
        tap.close()
        barrier.undeclare()
        if recorder:
            recorder.close()
        router.close()
    wall = time.monotonic() - t0
    summary = summarise(watch, wall, procs, recorder)
    if watch.updates and watch.first_frame:  # throughput once frames flow, without process start-up
        stream = watch.last_update - watch.first_frame  # from the first frame in to the last placement out
        summary["startup_s"] = round(watch.first_frame - t0, 3)
        summary["stream_fps"] = round(watch.updates / stream, 2) if stream > 0 else 0.0
    return summary


def _wait_alive(router, ns: Namespace, instances: list[str], procs, deadline: float) -> None:
    """Wait until every stage instance ("stage/i") holds its liveliness token: the source must not start
    while one instance of a stage could still miss the first frames."""
    missing = set(instances)
    while missing:
        _check_processes(procs)
        replies = router.liveliness().get(ns.liveliness_key("*", "*"), timeout=1.0)
        missing -= {"/".join(str(r.ok.key_expr).split("/")[-2:]) for r in replies if r.ok is not None}
        if missing and time.monotonic() > deadline:
            raise UserError(f"stage instances {', '.join(sorted(missing))} did not start; see their logs")
        if missing:
            time.sleep(0.05)


def _check_processes(procs) -> None:
    for name, (proc, log) in procs.items():
        code = proc.poll()
        if code not in (None, 0):
            raise UserError(f"stage {name} exited with code {code}: {tail(log, 3) or 'no output'} (log: {log})")


def _join(procs, timeout: float) -> None:
    """Wait (up to ``timeout`` in all) for the stage processes to exit after their end of stream."""
    deadline = time.monotonic() + timeout
    for proc, _ in procs.values():
        try:
            proc.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            pass


def summarise(watch: Watch, wall: float, procs, recorder: Recorder | None) -> dict[str, Any]:
    st = watch.statuses
    cap = next((v for k, v in st.items() if k.startswith("capture/")), None)
    mos = next((v for k, v in st.items() if k.startswith("mosaic/")), None)
    frames_in = cap.counters.get("processed", 0) if cap else (mos.counters.get("received", 0) if mos else 0)
    placed = mos.counters.get("placed", 0) if mos else 0
    failed = mos.counters.get("failed", 0) if mos else 0
    return {
        "frames_in": frames_in,
        "frames_placed": placed,
        "frames_failed": failed,
        "frames_dropped": cap.counters.get("dropped", 0) if cap else 0,
        "frames_unreadable": cap.counters.get("unreadable", 0) if cap else 0,
        "errors_reported": watch.errors,
        "wall_s": round(wall, 3),
        "fps": round(frames_in / wall, 2) if wall > 0 else 0.0,
        "recording": {"messages": recorder.messages, "bytes": recorder.bytes} if recorder else None,
        "stages": {k: {"pid": v.pid, "state": v.state, "ms_p50": v.ms_p50, "ms_p95": v.ms_p95,
                       "config_hash": v.config_hash, "counters": v.counters}
                   for k, v in sorted(st.items())},
    }


def stitch(source: str, out: str, sets: list[str] | None, *, run: str = "stitch", record: str = "full",
           instances: dict[str, int] | None = None, view: str | None = None) -> dict[str, Any]:
    """The main job: stitch ``source`` into ``out``; returns the summary (also written to summary.json)."""
    out_dir = Path(out).resolve()
    values = plan(sets, {"capture": {"source": source}, "mosaic": {"output_dir": str(out_dir)}})
    if Path(source).is_dir():  # a survey's photos: close the loops between its flight lines unless told not to
        values["mosaic"].setdefault("adjust", True)
    expected = preflight(values)
    ns = Namespace(run, "main")
    summary = run_pipeline(values, out_dir, ns=ns, label="stitch", expected=expected, record=record,
                           instances=instances, meta={"command": "stitch", "source": source, "sets": sets or [],
                                                      "version": __version__}, view=view)
    summary["source"] = source
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary
