"""CPU milliseconds per frame of each process of ``flapstitch stitch`` (every stage and the orchestrator with
its recorder and router), measured as the marginal cost of frames: two runs of the same clip with
``capture.max_frames`` = ``--short`` and ``--long``, each process's CPU time (user + system, from /proc,
every thread) taken at its last poll before it exits; (long - short) / (long - short frames) leaves out the
start-up (imports, numba's cache, the router). CPU time, not wall time, so it means the same on a loaded
machine (less the cache misses a busy neighbour causes); the sum over processes, divided into the cores,
bounds the frames per second the pipeline can reach.

Usage: .venv/bin/python bench/cpu.py [--clip FILE] [--short N] [--long N] [--set stage.name=value ...] [--smoke]
"""
from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("FLAPSTITCH_DATA", ROOT.parent / "shared" / "data"))
ORDER = ["capture", "denoise", "register", "fuse", "mosaic", "orchestrator"]
TICK = os.sysconf("SC_CLK_TCK")


def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


def _cpu_s(pid: int) -> float | None:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / TICK  # utime, stime (this process's threads)


def _name(pid: int, root: int) -> str:
    if pid == root:
        return "orchestrator"
    try:
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return "orchestrator"
    m = re.search(r" stage (\w+)", " ".join(c.decode() for c in cmd))
    return m.group(1) if m else "orchestrator"  # a helper of the orchestrator (the router, if separate)


def run(clip: Path, frames: int, sets: list[str], out: Path) -> tuple[dict[str, float], dict]:
    """CPU seconds per process name of one stitch of ``frames`` frames, and its summary.json."""
    cmd = [sys.executable, "-m", "pipeline.cli", "stitch", str(clip), "-o", str(out), "--force",
           "--set", f"capture.max_frames={frames}"]
    for s in sets:
        cmd += ["--set", s]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    last: dict[int, tuple[str, float]] = {}
    while proc.poll() is None:
        for pid in [proc.pid, *_children(proc.pid)]:
            cpu = _cpu_s(pid)
            if cpu is not None:
                name = _name(pid, proc.pid)  # again each time: a fresh child is not exec'd yet, a zombie has none
                if name == "orchestrator" and pid in last:
                    name = last[pid][0]
                last[pid] = (name, cpu)
        time.sleep(0.05)
    if proc.returncode:
        raise SystemExit(f"stitch failed ({proc.returncode}): {proc.stderr.read().decode()[-400:]}")
    total: dict[str, float] = defaultdict(float)
    for name, cpu in last.values():
        total[name] += cpu
    return total, json.loads((out / "summary.json").read_text())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clip", action="append", help="source (default: airplane01.mjpeg, test3.mp4, shake.mjpeg)")
    ap.add_argument("--short", type=int, default=20, help="frames of the short run (default 20)")
    ap.add_argument("--long", type=int, default=200, help="frames of the long run (default 200)")
    ap.add_argument("--set", action="append", default=[], help="stage.name=value for both runs")
    ap.add_argument("--smoke", action="store_true", help="that it runs: the sample clip, 4 and 12 frames")
    a = ap.parse_args()
    if a.smoke:
        a.clip, a.short, a.long = [str(ROOT / "recordings" / "airplane01-120.mjpeg")], 4, 12
    clips = [Path(c) for c in a.clip] if a.clip else [DATA / "video" / n for n in
                                                      ("airplane01.mjpeg", "test3.mp4", "shake.mjpeg")]
    print(f"# CPU ms per frame by process (marginal: runs of {a.short} and {a.long} frames; "
          f"{os.cpu_count()} cores) {' '.join(a.set)}\n")
    print("| clip | frames | load before/after | " + " | ".join(ORDER) + " | total | fps bound (2 cores) |")
    print("|---|---|---|" + "---|" * (len(ORDER) + 2))
    for clip in clips:
        if not clip.exists():
            print(f"| {clip.name} | skipped: not present |")
            continue
        load0 = os.getloadavg()[0]
        with tempfile.TemporaryDirectory() as tmp:
            short, _ = run(clip, a.short, a.set, Path(tmp) / "short")
            long, summary = run(clip, a.long, a.set, Path(tmp) / "long")
        n = summary["frames_in"] - min(a.short, summary["frames_in"])
        ms = {k: 1000.0 * (long.get(k, 0.0) - short.get(k, 0.0)) / max(n, 1) for k in ORDER}
        total = sum(ms.values())
        print(f"| {clip.name} | {summary['frames_in']} | {load0:.1f}/{os.getloadavg()[0]:.1f} | "
              + " | ".join(f"{ms[k]:.2f}" for k in ORDER) + f" | {total:.2f} | {2000.0 / max(total, 1e-9):.0f} |",
              flush=True)


if __name__ == "__main__":
    main()
