"""Canvas memory on a 10,000-frame flight: frames of the flight simulator's map pasted at their true
placements (one warp per frame, no blur: what is measured is the canvas, not the registration), with tile
freezing on and off, through the mosaic stage's public contract (``pipeline.testing.run_stage``). Prints, and
writes bench/results/canvas_memory.md: tiles, KiB held by the canvas, RSS growth, ms per frame, ms of a
frame that also renders a preview, and the final render.

Then the whole mosaic stage on a 10,000-frame racetrack (16 laps): keyframe refinement, the keyframe graph
with its loop edges, revisions and repainted tiles. Each frame is the map seen at its true placement; its
registration is the true motion from the previous frame with a 0.3 px error (the refinement and the graph
must hold the drift). Memory of the stage (RSS growth, and what the graph keeps per keyframe), ms per frame
(p50 / p95) and the slowest re-solve.

Usage: .venv/bin/python bench/canvas_memory.py [--frames N] [--out FILE]
"""
from __future__ import annotations

import argparse
import os
import sys
import time
import tempfile
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from pipeline.testing import run_stage  # noqa: E402
from register import StderrContext, machine, report  # noqa: E402
from schemas import FusedFrame, Registration  # noqa: E402
from stages.capture.simulate import Flight, FlightConfig  # noqa: E402
from stages.imagemsg import from_array  # noqa: E402
from stages.mosaic.graph import PoseGraph  # noqa: E402
from stages.mosaic.stage import MosaicParams, MosaicStage  # noqa: E402

RACETRACK = "900/90/300/90/900/90/300/90"


def rss_mib() -> int:
    """Resident set size of this process now."""
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") // (1 << 20)


def placed(flight: Flight, frames: int) -> Iterator[tuple[str, FusedFrame]]:
    """The flight's frames (the map seen through the true placement, no blur), each registered exactly
    against the one before: what the mosaic stage takes, one at a time."""
    c = flight.cfg
    prev = None
    for seq in range(frames):
        H = flight.frame_to_map(seq)  # frame -> map; the map tiles itself so a long flight never runs off it
        img = cv2.warpPerspective(flight.map, np.linalg.inv(H), (c.width, c.height), flags=cv2.INTER_LINEAR,
                                  borderMode=cv2.BORDER_WRAP)
        R = np.eye(3) if prev is None else np.linalg.inv(prev) @ H
        prev = H
        reg = Registration(seq=seq, stamp_ns=seq, reference_seq=seq - 1, model="homography", status="ok",
                           H=[float(v) for v in (R / R[2, 2]).ravel()])
        if seq % 500 == 0:
            print(f"  {seq}/{frames} frames, RSS {rss_mib()} MiB", file=sys.stderr)
        yield "frame", FusedFrame(seq=seq, stamp_ns=seq, source=f"sim#{seq}", status="ok", registration=reg,
                                  image=from_array(img))


def run(frames: int, legs: str, freeze_after: int) -> dict[str, float]:
    flight = Flight(FlightConfig(frames=frames, legs=legs, map_size=4096, seed=1))
    base_mib = rss_mib()
    with tempfile.TemporaryDirectory() as tmp:
        out = run_stage(MosaicStage, {"blend": "feather", "scale": 1.0, "refine": "none", "frame": "first",
                                      "freeze_after": freeze_after, "preview_every": 500, "output_dir": tmp},
                        placed(flight, frames))
        mosaic = cv2.imread(str(Path(tmp) / "mosaic.png"), cv2.IMREAD_UNCHANGED)
    k = out.counters
    assert k.get("placed") == frames, k
    previews = {m.seq for m in out.of("preview")}
    with_preview = [ms for seq, ms in enumerate(out.ms) if seq in previews]
    return dict(tiles=k["canvas_tiles"], frozen=k["canvas_frozen_tiles"], kib=k["canvas_kib"],
                rss_mib=rss_mib() - base_mib, frame_ms=float(np.median(out.ms)),
                preview_ms=float(np.median(with_preview)) if with_preview else 0.0, finish_s=out.finish_ms / 1000,
                mpx=mosaic.shape[0] * mosaic.shape[1] / 1e6)


def graph_run(frames: int) -> dict[str, float]:
    """The mosaic stage on a racetrack of ``frames`` frames (see the module docstring)."""
    flight = Flight(FlightConfig(frames=frames, legs=RACETRACK, map_size=4096, seed=1))
    c = flight.cfg
    stage = MosaicStage(MosaicParams(), StderrContext())
    solves: list[tuple[float, int]] = []
    solve = PoseGraph.solve

    def timed(graph: PoseGraph, active: list[int], max_nfev: int = 30):
        t = time.perf_counter()
        out = solve(graph, active, max_nfev)
        solves.append((time.perf_counter() - t, len(set(active))))
        return out

    PoseGraph.solve = timed  # type: ignore[method-assign]
    error = np.array([[1.0, 0, 0.3], [0, 1.0, 0], [0, 0, 1.0]])
    base_mib = rss_mib()
    per_frame, previous, peak_mib = [], None, 0
    for seq in range(frames):
        H = flight.frame_to_map(seq)
        img = cv2.warpPerspective(flight.map, np.linalg.inv(H), (c.width, c.height), flags=cv2.INTER_LINEAR,
                                  borderMode=cv2.BORDER_WRAP)
        rel = np.eye(3) if previous is None else np.linalg.inv(previous) @ H @ error
        previous = H
        reg = Registration(seq=seq, stamp_ns=seq * 40_000_000, reference_seq=seq - 1, model="homography",
                           H=[float(v) for v in (rel / rel[2, 2]).ravel()], status="ok")
        f = FusedFrame(seq=seq, stamp_ns=seq * 40_000_000, source="", status="ok", registration=reg,
                       image=from_array(img, "bgr8"))
        t = time.perf_counter()
        list(stage.process(seq, {"frame": f}))
        per_frame.append(time.perf_counter() - t)
        if seq % 500 == 0:
            peak_mib = max(peak_mib, rss_mib() - base_mib)
            print(f"  graph: {seq}/{frames} frames, {stage.counters.get('keyframes', 0)} keyframes, "
                  f"{stage.counters.get('loop_edges', 0)} loop edges, RSS +{rss_mib() - base_mib} MiB", file=sys.stderr)
    PoseGraph.solve = solve  # type: ignore[method-assign]
    kept = sum(d.nbytes + pts.nbytes + g.nbytes + sub.memory_bytes()
               for (pts, d), g, sub in zip(stage.key_points, stage.key_grey, stage.submaps))
    keys = max(1, len(stage.key_seq))
    slowest = max(solves)
    n = stage.counters
    return dict(keyframes=keys, loop_edges=n.get("loop_edges", 0), rejected=n.get("loop_rejected", 0),
                revised=n.get("revised_frames", 0), tiles=n.get("revised_tiles", 0),
                rss_mib=max(peak_mib, rss_mib() - base_mib), canvas_mib=stage.canvas.memory_bytes() / 2**20,
                kib_per_key=kept / keys / 1024, p50=1000 * float(np.median(per_frame)),
                p95=1000 * float(np.percentile(per_frame, 95)), worst_solve=slowest[0], worst_nodes=slowest[1],
                solve_p50=1000 * float(np.median([s[0] for s in solves])))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=10_000)
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "canvas_memory.md"))
    a = ap.parse_args()
    cv2.setNumThreads(1)
    lines = ["# Canvas memory on a long flight", "", f"Machine: {machine()}", "",
             f"{a.frames} frames of 320x240 at their true placements through the mosaic stage "
             "(`pipeline.testing.run_stage`), feather blend, scale 1, no refinement. Flight paths: "
             "`racetrack` (the simulator's default legs, flown round and round) and `straight` (one leg: "
             "new ground in every frame, the worst case).", "",
             "| path | freeze_after | tiles | frozen | canvas MiB at the end | RSS growth MiB | ms/frame (median) "
             "| ms/frame with a preview | final render + write s | mosaic Mpx |", "|---|---|---|---|---|---|---|---|---|---|"]
    for legs, name in (("900/90/300/90/900/90/300/90", "racetrack"), ("1000000000", "straight")):
        for freeze in (100, 0):
            r = run(a.frames, legs, freeze)
            lines.append(f"| {name} | {freeze} | {r['tiles']} | {r['frozen']} | {r['kib'] / 1024:.0f} | "
                         f"{r['rss_mib']} | {r['frame_ms']:.2f} | {r['preview_ms']:.0f} | {r['finish_s']:.2f} | "
                         f"{r['mpx']:.1f} |")
    lines += ["", "RSS growth: resident memory after the flight minus before it (with the map already built).", "",
              f"## The mosaic stage with its keyframe graph, {a.frames} frames of a racetrack", "",
              "The stage's own work per frame: keyframe refinement (block registration), for each new keyframe its "
              "SIFT keypoints, loop edges to earlier laps, the graph solve, revisions and repainted tiles; "
              "previews every 25 frames. RSS: the largest growth over the flight.", "",
              "| keyframes | loop edges (rejected) | revised frames | repainted tiles | RSS growth MiB | canvas MiB "
              "| graph KiB per keyframe | ms/frame p50 / p95 | solve ms p50 | slowest solve s (keyframes) |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    r = graph_run(a.frames)
    lines.append(f"| {r['keyframes']} | {r['loop_edges']} ({r['rejected']}) | {r['revised']} | {r['tiles']} | "
                 f"{r['rss_mib']} | {r['canvas_mib']:.0f} | {r['kib_per_key']:.0f} | {r['p50']:.1f} / {r['p95']:.1f} | "
                 f"{r['solve_p50']:.0f} | {r['worst_solve']:.2f} ({r['worst_nodes']}) |")
    report(lines, a.out)


if __name__ == "__main__":
    main()
