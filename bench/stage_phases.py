"""Where the mosaic's and the register stage's CPU goes, phase by phase: the stage adapter run in-process
(``pipeline.testing.run_stage``) on the inputs a full recording holds, its main functions timed with the
calling thread's CPU time (``time.thread_time``: the same on a loaded machine, less cache effects), in ms
per frame. Phases nest (a keyframe's settle includes its repaint); the stage total includes decoding. The
mosaic's keyframe work (``_keyframe_job``) runs on its own thread: the totals give the calling (main)
thread's CPU, which bounds the stage's rate, and the whole process's (every thread).

The stage runs with the configuration the recording holds for it (a folder of photos sets ``mosaic.adjust``),
but no output folder; ``--set stage.key=value`` changes it. ``--profile N`` also prints cProfile's N functions of
most own time, of the calling thread only (``--set mosaic.keyframe_lag=0`` puts the keyframe work on it too).

Without ``--recording`` the clip is stitched first with ``--record full`` (``--frames`` frames).

Usage: .venv/bin/python bench/stage_phases.py [--recording FILE.mcap | --clip FILE] [--frames N] [--smoke]
       [--set mosaic.key=value] [--profile N]
"""
from __future__ import annotations

import argparse
import cProfile
import functools
import io
import json
import pstats
import os
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.update({k: "1" for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")})

import cv2  # noqa: E402

from pipeline import recording  # noqa: E402
from pipeline.testing import run_stage  # noqa: E402
from schemas import decode  # noqa: E402

DATA = Path(os.environ.get("FLAPSTITCH_DATA", ROOT.parent / "shared" / "data"))
PHASES = {  # stage -> (input topic suffix, [(module, owner or "", function)])
    "mosaic": ("fuse/frame", [("stages.mosaic.stage", "MosaicStage", f) for f in (
        "_refine", "_paste", "_paste_local", "_add_keyframe", "_keyframe_job", "_settle", "_repaint", "_paint",
        "_loop_blocks", "_preview", "finish")]
        + [("stages.mosaic.stage", "", "register_pair"), ("stages.mosaic.graph", "PoseGraph", "solve"),
           ("stages.mosaic.canvas", "TiledCanvas", "_freeze"), ("stages.mosaic.loops", "", "describe"),
           ("stages.mosaic.loops", "", "shared_points"), ("stages.register.horizon", "", "ground_top"),
           ("stages.register.features", "", "detect"), ("stages.mosaic.canvas", "TiledCanvas", "warp"),
           ("stages.mosaic.canvas", "TiledCanvas", "add")]),
    "register": ("denoise/frame", [("stages.register.stage", "", "register_pair")]
                 + [("stages.register.core", "", f) for f in (
                     "normalise_pair", "coarse_motion", "_block_vectors", "_fit", "_judge", "_feature_pair",
                     "global_motion_search")]
                 + [("stages.register.horizon", "", "ground_top")]),
}
CLASSES = {"mosaic": ("stages.mosaic.stage", "MosaicStage"), "register": ("stages.register.stage", "RegisterStage")}


def _timed(where: dict, calls: dict, label: str, f):
    @functools.wraps(f)
    def g(*a, **k):
        t = time.thread_time()
        try:
            return f(*a, **k)
        finally:
            where[label] += time.thread_time() - t
            calls[label] += 1
    return g


def recorded_params(rec: recording.Recording, stage: str, changes: list[str]) -> dict:
    """The stage's configuration as recorded (instance 0), without its output folder, with ``changes``
    (``stage.key=value``, the value JSON or a plain string) applied."""
    conf = rec.configs().get(f"{stage}/0")
    params = json.loads(conf["config"]) if conf else {}
    params.pop("output_dir", None)
    for change in changes:
        key, _, value = change.partition("=")
        name, _, field = key.partition(".")
        if name == stage:
            try:
                params[field] = json.loads(value)
            except json.JSONDecodeError:
                params[field] = value
    return params


def phases(rec: recording.Recording, stage: str, changes: list[str] = (), profile: int = 0) -> list[str]:
    import importlib
    topic, targets = PHASES[stage]
    mod, name = CLASSES[stage]
    cls = getattr(importlib.import_module(mod), name)
    port = next(iter(cls.inputs))
    msgs = [(port, decode(m.data, cls.inputs[port])) for m in rec.messages if m.topic.endswith(topic)]
    spent: dict[str, float] = defaultdict(float)
    calls: dict[str, int] = defaultdict(int)
    undo = []
    for module, owner, fn in targets:
        m = importlib.import_module(module)
        holder = getattr(m, owner) if owner else m
        if not hasattr(holder, fn):  # another version of the code (a comparison with an older checkout)
            continue
        label = f"{owner + '.' if owner else ''}{fn}".replace("MosaicStage.", "")
        undo.append((holder, fn, getattr(holder, fn)))
        setattr(holder, fn, _timed(spent, calls, label, getattr(holder, fn)))
    params = recorded_params(rec, stage, list(changes))
    prof = cProfile.Profile() if profile else None
    try:
        if prof is not None:
            prof.enable()
        t0, p0, w0 = time.thread_time(), time.process_time(), time.perf_counter()
        run_stage(cls, params, msgs)
        total, whole, wall = time.thread_time() - t0, time.process_time() - p0, time.perf_counter() - w0
    finally:
        if prof is not None:
            prof.disable()
        for holder, fn, f in undo:
            setattr(holder, fn, f)
    n = max(len(msgs), 1)
    lines = [f"### {stage}: {len(msgs)} frames, {1000 * total / n:.2f} CPU ms per frame on the main thread, "
             f"{1000 * whole / n:.2f} in all threads, {1000 * wall / n:.1f} wall (load {os.getloadavg()[0]:.1f} on "
             f"{os.cpu_count()} cores)", "", "| phase | ms per frame | calls | ms per call |", "|---|---|---|---|"]
    for label, v in sorted(spent.items(), key=lambda kv: -kv[1]):
        lines.append(f"| {label} | {1000 * v / n:.2f} | {calls[label]} | {1000 * v / calls[label]:.1f} |")
    if prof is not None:
        out = io.StringIO()
        pstats.Stats(prof, stream=out).sort_stats("tottime").print_stats(profile)
        lines += ["", "```", out.getvalue().strip(), "```"]
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recording", help="a recording made with --record full")
    ap.add_argument("--clip", default=str(DATA / "video" / "airplane01.mjpeg"), help="else: this clip, stitched")
    ap.add_argument("--frames", type=int, default=300, help="frames of the clip to stitch (default 300)")
    ap.add_argument("--stage", action="append", choices=sorted(PHASES), help="default: mosaic and register")
    ap.add_argument("--set", dest="changes", action="append", default=[], metavar="STAGE.KEY=VALUE",
                    help="change the recorded configuration")
    ap.add_argument("--profile", type=int, default=0, metavar="N", help="cProfile's N functions of most own time")
    ap.add_argument("--smoke", action="store_true", help="that it runs: 30 frames of the sample clip")
    a = ap.parse_args()
    if a.smoke:
        a.clip, a.frames, a.recording = str(ROOT / "recordings" / "airplane01-120.mjpeg"), 30, None
    cv2.setNumThreads(1)  # as in the stage processes
    with tempfile.TemporaryDirectory() as tmp:
        path = a.recording
        if not path:
            subprocess.run([sys.executable, "-m", "pipeline.cli", "stitch", a.clip, "-o", f"{tmp}/run", "--force",
                            "--record", "full", "--set", f"capture.max_frames={a.frames}"],
                           check=True, cwd=ROOT, capture_output=True)
            path = f"{tmp}/run/recording.mcap"
        rec = recording.read(path)
        print(f"# CPU per phase, in-process, {Path(a.recording or a.clip).name}\n")
        for stage in a.stage or ["mosaic", "register"]:
            print("\n".join(phases(rec, stage, a.changes, a.profile)) + "\n", flush=True)


if __name__ == "__main__":
    main()
