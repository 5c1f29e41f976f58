"""Where each millisecond of a frame goes: ``flapstitch stitch`` under py-spy (every stage process and the
orchestrator sampled together), CPU milliseconds per frame by stage and by the innermost project function
(pipeline/, stages/, schemas/) on each sampled stack; library time below it is counted in it.

Needs py-spy (installed with the test extra). Writes bench/results/profile.md.

Usage: .venv/bin/python bench/profile_stages.py [--clip FILE] [--rate HZ] [--top N] [--set stage.name=value ...]
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
from collections import Counter, defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("FLAPSTITCH_DATA", ROOT.parent / "shared" / "data"))
ORDER = ["capture", "denoise", "register", "fuse", "mosaic", "orchestrator"]
PROJECT = re.compile(r"^(.*) \(((?:pipeline|stages|schemas)/[^:]+):\d+\)$")
STARTUP = ("_find_and_load", "_wait_alive")
# py-spy's idle detection does not see these waits here: a stack ending in one is a thread waiting, not working
# (the signal relay thread of ``pipeline.processes.stop_on_signals`` sits in os.read on its pipe all run long)
WAITING = re.compile(r"^(Condition\.wait|Event\.wait|Queue\.get|Thread\.run|Thread\.join|_wait_for_tstate_lock|"
                     r"BaseSelector\.select|EpollSelector\.select|sleep|(?:stop_on_signals\.<locals>\.)?relay) ")


def process_names(lines: list[str]) -> dict[str, str]:
    """Stage of each sampled pid: the root is the orchestrator; a child is named by its command line
    (``stage NAME``), else by the stage code its samples run (py-spy does not always read a child's command
    line)."""
    named, seen = {}, defaultdict(Counter)
    for line in lines:
        procs = re.findall(r'process (\d+):"([^"]*)"', line)
        if not procs:
            continue
        named[procs[0][0]] = "orchestrator"  # the root of every stack: the stitch process
        pid, cmdline = procs[-1]
        m = re.search(r" stage (\w+)", cmdline)
        if m:
            named[pid] = m.group(1)
        seen[pid].update(re.findall(r"\(stages/(\w+)/stage\.py:", line))
    for pid, c in seen.items():
        if pid not in named:
            named[pid] = c.most_common(1)[0][0] if c else "orchestrator"
    return named


def where(stack: list[str]) -> str:
    """The innermost project function of a stack (file and function), or start-up, or the library's."""
    if any(f.startswith(STARTUP) for f in stack):
        return "start-up (imports, waiting for the stages)"
    for frame in reversed(stack):
        m = PROJECT.match(frame)
        if m:
            return f"{m.group(2)}: {m.group(1)}"
    return "outside the project (interpreter, zenoh threads)"


def aggregate(raw: Path) -> dict[str, Counter]:
    """Samples per stage process and place, from py-spy's raw (collapsed) output; waiting threads left out."""
    lines = raw.read_text().splitlines()
    names = process_names(lines)
    out: dict[str, Counter] = defaultdict(Counter)
    for line in lines:
        stack, _, count = line.rpartition(" ")
        frames = stack.split(";")
        procs = re.findall(r'process (\d+):', stack)
        rest = [f for f in frames if not f.startswith(("process ", "thread "))]
        if not rest or WAITING.match(rest[-1]):
            continue
        out[names.get(procs[-1], "orchestrator") if procs else "orchestrator"][where(rest)] += int(count)
    return out


def profile(clip: Path, sets: list[str], rate: int, top: int) -> list[str]:
    with tempfile.TemporaryDirectory() as tmp:
        run = [sys.executable, "-m", "pipeline.cli", "stitch", str(clip), "-o", f"{tmp}/out", "--force"]
        for s in sets:
            run += ["--set", s]
        cmd = [shutil.which("py-spy", path=str(Path(sys.executable).parent)) or "py-spy", "record",
               "--subprocesses", "--threads", "--rate", str(rate), "--format", "raw", "-o", f"{tmp}/raw.txt", "--"]
        load0 = os.getloadavg()[0]
        subprocess.run(cmd + run, check=True, cwd=ROOT, capture_output=True)
        summary = json.loads(Path(f"{tmp}/out/summary.json").read_text())
        samples = aggregate(Path(f"{tmp}/raw.txt"))
    frames = max(summary["frames_in"], 1)
    per_frame = 1000.0 / rate / frames
    lat = summary.get("latency_ms") or {}
    lines = [f"### {clip.name} {' '.join(sets)}".rstrip(), "",
             f"{summary['frames_in']} frames, {summary['wall_s']:.1f} s wall, {summary['fps']:.1f} fps "
             f"({summary.get('stream_fps', 0):.1f} streaming), latency p50 {lat.get('p50')} ms, p95 {lat.get('p95')} ms; "
             f"py-spy at {rate} Hz; load average {load0:.1f} before, {os.getloadavg()[0]:.1f} after, on 2 cores.", "",
             "| stage | ms per frame working (sampled) | stage's own ms p50 / p95 (summary.json) | where (ms per frame) |",
             "|---|---|---|---|"]
    for proc in sorted(samples, key=lambda p: ORDER.index(p) if p in ORDER else len(ORDER)):
        c = samples[proc]
        work = {k: v for k, v in c.items() if not k.startswith("start-up")}
        st = next((v for k, v in summary["stages"].items() if k.split("/")[0] == proc), None)
        own = f"{st['ms_p50']:.2f} / {st['ms_p95']:.2f}" if st else "-"
        parts = [f"{k} {v * per_frame:.2f}" for k, v in Counter(work).most_common(top)]
        rest = sum(work.values()) - sum(v for _, v in Counter(work).most_common(top))
        if rest:
            parts.append(f"the rest {rest * per_frame:.2f}")
        startup = sum(v for k, v in c.items() if k.startswith("start-up")) / rate
        lines.append(f"| {proc} | {sum(work.values()) * per_frame:.2f} | {own} | " + "; ".join(parts)
                     + (f" (and {startup:.1f} s of start-up)" if startup else "") + " |")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clip", action="append", help="source to stitch (default: test3.mp4 and airplane01.mjpeg)")
    ap.add_argument("--rate", type=int, default=100, help="py-spy samples per second (default 100)")
    ap.add_argument("--top", type=int, default=6, help="places named per stage (default 6)")
    ap.add_argument("--set", action="append", default=[], help="stage.name=value for the run (repeatable)")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "profile.md"))
    a = ap.parse_args()
    clips = [Path(c) for c in a.clip] if a.clip else [DATA / "video" / "test3.mp4", DATA / "video" / "airplane01.mjpeg"]
    lines = ["# Profile: where each millisecond of a frame goes", "",
             "`bench/profile_stages.py`: `flapstitch stitch` (recording on) under `py-spy record --subprocesses`; the "
             "samples of each process's working threads (waits left out) by the innermost project function of each "
             "sample (library time under it counts in it), divided by the frames. A working thread that waits for "
             "a core is sampled too, so under load these are wall milliseconds of work, not pure CPU. The stage's "
             "own ms is its wall time per frame (summary.json).", ""]
    for clip in clips:
        if not clip.exists():
            lines += [f"(skipped: {clip} not present)", ""]
            continue
        lines += profile(clip, a.set, a.rate, a.top) + [""]
        print("\n".join(lines[-12:]), file=sys.stderr)
    print("\n".join(lines))
    Path(a.out).write_text("\n".join(lines))


if __name__ == "__main__":
    main()
