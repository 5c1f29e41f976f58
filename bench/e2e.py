"""End-to-end throughput and latency of ``flapstitch stitch``: frames per second, and capture frame to mosaic
update latency (p50/p95), on the bundled sample, airplane01.mjpeg (320x240) and test3.mp4 (640x480) when
../shared/data is present; at full speed (best of ``--runs``) and paced at 25 frames per second (``--rate``
is a factor of the clip's own frame rate: 25 / fps). Prints a table; run it with `make bench`.

Usage: .venv/bin/python bench/e2e.py [--runs N] [--paced-fps F] [--clip NAME ...] [--set stage.name=value ...]
       [--smoke]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

import cv2

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("FLAPSTITCH_DATA", ROOT.parent / "shared" / "data"))
CLIPS = [("sample (120 x 320x240)", ROOT / "recordings" / "airplane01-120.mjpeg"),
         ("airplane01 (300 x 320x240)", DATA / "video" / "airplane01.mjpeg"),
         ("test3 (665 x 640x480)", DATA / "video" / "test3.mp4")]
ORDER = ["capture", "denoise", "register", "fuse", "mosaic"]


def stitch(source: Path, out: Path, sets: list[str], rate: float | None) -> dict:
    cmd = [sys.executable, "-m", "pipeline.cli", "stitch", str(source), "-o", str(out), "--force"]
    if rate:
        cmd += ["--rate", f"{rate:.6f}"]
    for s in sets:
        cmd += ["--set", s]
    subprocess.run(cmd, check=True, cwd=ROOT, capture_output=True)
    return json.loads((out / "summary.json").read_text())


def row(name: str, pace: str, s: dict) -> str:
    ms = " ".join(f"{s['stages'][k]['ms_p50']:.2f}" for k in sorted(s["stages"],
                  key=lambda k: (ORDER + [k]).index(k.split("/")[0])))
    lat = s.get("latency_ms") or {}
    return (f"| {name} | {pace} | {s['frames_in']} | {s['frames_placed']} | {s['wall_s']:.2f} | {s['fps']:.1f} | "
            f"{s.get('stream_fps', 0):.1f} | {lat.get('p50')} | {lat.get('p95')} | {ms} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3, help="full-speed runs per clip, the best is shown (default 3)")
    ap.add_argument("--paced-fps", type=float, default=25.0, help="frame rate of the paced run (default 25)")
    ap.add_argument("--set", action="append", default=[], help="stage.name=value for every run")
    ap.add_argument("--clip", action="append", choices=[c[0].split()[0] for c in CLIPS],
                    help="only this clip (repeatable; default: every clip)")
    ap.add_argument("--smoke", action="store_true", help="that it runs: 12 frames of the sample, once, unpaced")
    a = ap.parse_args()
    if a.smoke:
        a.runs, a.set = 1, a.set + ["capture.max_frames=12"]
    print(f"# flapstitch stitch throughput and latency ({platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} cores, Python {platform.python_version()}, load {os.getloadavg()[0]:.1f}) "
          f"{' '.join(a.set)}\n")
    print("| clip | pace | frames | placed | wall s | fps | stream fps | latency p50 ms | latency p95 ms | "
          "per-stage ms p50 (capture denoise register fuse mosaic) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name, clip in CLIPS[:1] if a.smoke else [c for c in CLIPS if not a.clip or c[0].split()[0] in a.clip]:
        if not clip.exists():
            print(f"| {name} | skipped: {clip} not present |")
            continue
        with tempfile.TemporaryDirectory() as tmp:
            runs = [stitch(clip, Path(tmp) / str(i), a.set, None) for i in range(a.runs)]
            print(row(name, f"max (best of {a.runs})", min(runs, key=lambda s: s["wall_s"])), flush=True)
            if a.smoke:
                continue
            fps = cv2.VideoCapture(str(clip)).get(cv2.CAP_PROP_FPS) or 25.0
            paced = stitch(clip, Path(tmp) / "paced", a.set, a.paced_fps / fps)
            print(row(name, f"{a.paced_fps:g} fps (--rate {a.paced_fps / fps:.4g})", paced), flush=True)
    print("\nfps over the wall time; stream fps from the first frame in to the last placement out; latency from "
          "a frame's capture message to its mosaic update, both as the orchestrator's tap saw them.")


if __name__ == "__main__":
    main()
