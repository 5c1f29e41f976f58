"""End-to-end throughput of ``flapstitch stitch``: frames per second on the bundled sample and on
airplane01.mjpeg (when ../shared/data is present). Prints a table; run it with `make bench`."""
from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline.health import stage_rank  # noqa: E402
DATA = Path(os.environ.get("FLAPSTITCH_DATA", ROOT.parent / "shared" / "data"))
CLIPS = [("sample (120 frames)", ROOT / "recordings" / "airplane01-120.mjpeg"),
         ("airplane01 (300 frames)", DATA / "video" / "airplane01.mjpeg")]


def stitch(source: Path, out: Path, sets: list[str]) -> dict:
    cmd = [sys.executable, "-m", "pipeline.cli", "stitch", str(source), "-o", str(out), "--force"]
    for s in sets:
        cmd += ["--set", s]
    subprocess.run(cmd, check=True, cwd=ROOT, capture_output=True)
    return json.loads((out / "summary.json").read_text())


def main() -> None:
    smoke = "--smoke" in sys.argv  # that it runs: 12 frames of the sample, once
    sets = [a for a in sys.argv[1:] if a not in ("--set", "--smoke")]  # e.g. bench/e2e.py --set mosaic.refine=none
    sets += ["capture.max_frames=12"] if smoke else []
    print(f"# flapstitch stitch throughput ({platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} cores, Python {platform.python_version()}) {' '.join(sets)}")
    print(f"{'clip':26} {'frames':>6} {'placed':>6} {'wall s':>7} {'fps':>7} {'start s':>7} {'stream fps':>10}"
          "  per-stage ms p50 (capture denoise register fuse mosaic)")
    for name, clip in CLIPS[:1] if smoke else CLIPS:
        if not clip.exists():
            print(f"{name:26} skipped: {clip} not present")
            continue
        runs = []
        with tempfile.TemporaryDirectory() as tmp:
            for i in range(1 if smoke else 3):
                runs.append(stitch(clip, Path(tmp) / str(i), sets))
        best = min(runs, key=lambda s: s["wall_s"])
        ms = " ".join(f"{best['stages'][k]['ms_p50']:.2f}"
                      for k in sorted(best["stages"], key=lambda k: stage_rank(k.split("/")[0])))
        print(f"{name:26} {best['frames_in']:6d} {best['frames_placed']:6d} {best['wall_s']:7.2f} "
              f"{best['fps']:7.1f} {best.get('startup_s', 0):7.2f} {best.get('stream_fps', 0):10.1f}  {ms}"
              "   (best of 3; fps over the wall time, stream fps from the first frame in to the last placement out)")


if __name__ == "__main__":
    main()
