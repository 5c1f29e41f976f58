"""Gyro mounting, convention and clock offset recovered from real block-matching registrations.

Flies the simulator (flapping, over every map in ../shared/data/maps), registers consecutive frames with the
register stage's core (``register_pair``, default configuration, no gyro), and for every one of the 24
axis-aligned IMU mountings, in both conventions, with the IMU's clock off by -40 .. +40 ms, estimates the
mounting from the registrations and the IMU's log (``stages.register.handeye.estimate``). Prints how many
were recovered exactly, the offset error and the fit's residual; writes bench/results/handeye.md.

Usage: .venv/bin/python bench/handeye.py [--frames N] [--map NAME] [--out FILE]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from register import DATA, machine  # noqa: E402
from stages.capture.simulate import Flight, FlightConfig, quaternion  # noqa: E402
from stages.register.core import RegisterConfig, register_pair  # noqa: E402
from stages.register.handeye import axis_aligned, axis_map, estimate  # noqa: E402

CLOCKS_MS = (-40.0, -13.0, 0.0, 23.0, 40.0)


def imu_log(f: Flight, M: np.ndarray, convention: str, clock_ms: float) -> tuple[np.ndarray, np.ndarray]:
    """What an IMU mounted so that camera = M imu logs at 200 Hz, its clock ``clock_ms`` ahead of the frames'."""
    t = np.arange(-0.2, f.cfg.frames / f.cfg.fps + 0.2, 1 / 200)
    qs = []
    for s in t:
        R = M.T @ f.pose(float(s))[1]
        qs.append(quaternion(R if convention == "world_to_body" else R.T))
    return np.round((t + clock_ms / 1000) * 1e9).astype(np.int64), np.array(qs)


def flight_rows(map_path: Path, frames: int) -> list[str]:
    cfg = FlightConfig(frames=frames, roll_deg=3.0, exposure_s=0.008, legs="300/90/300/90")
    f = Flight(cfg, cv2.imread(str(map_path), cv2.IMREAD_COLOR))
    grey = [cv2.cvtColor(s.image, cv2.COLOR_BGR2GRAY) for s in f.frames()]
    t0 = time.perf_counter()
    pairs = []
    for k in range(1, frames):
        res = register_pair(grey[k - 1], grey[k], RegisterConfig(), seed=k)
        if res.status == "ok":
            pairs.append((int(round((k - 1) / cfg.fps * 1e9)), int(round(k / cfg.fps * 1e9)), res.H))
    reg_s = time.perf_counter() - t0
    rows = []
    for convention in ("world_to_body", "body_to_world"):
        exact, offs, resid, times = 0, [], [], []
        for i, M in enumerate(axis_aligned()):
            clock = CLOCKS_MS[i % len(CLOCKS_MS)]
            t, q = imu_log(f, M, convention, clock)
            t1 = time.perf_counter()
            got = estimate(pairs, t, q, f.K[0, 0], (cfg.height, cfg.width))
            times.append(time.perf_counter() - t1)
            if got is None:
                continue
            exact += got.convention == convention and got.axis_map == axis_map(M)
            offs.append(abs(got.offset_ms + clock))
            resid.append(got.residual_deg)
        rows.append(f"| {map_path.name} | {convention} | {len(pairs)}/{frames - 1} ({reg_s:.1f} s) | {exact}/24 | "
                    f"{np.median(offs):.2f} / {max(offs):.2f} | {np.median(resid):.3f} | {np.mean(times):.2f} |")
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "handeye.md"))
    ap.add_argument("--map", default="", help="only the maps whose file name contains this")
    args = ap.parse_args()
    maps = [m for m in sorted((DATA / "maps").glob("*.png")) + sorted((DATA / "maps").glob("*.tif"))
            if args.map in m.name]
    if not maps:
        sys.exit(f"no maps under {DATA / 'maps'}")
    lines = ["# Gyro mounting from the images", "", f"Machine: {machine()}", "",
             f"Run: `bench/handeye.py --frames {args.frames}`: a flapping flight (roll 3 deg, 8 ms exposure) over "
             "each map, consecutive frames registered by `register_pair` (no gyro); for each convention the 24 "
             f"axis-aligned IMU mountings, the IMU clock off by {', '.join(f'{c:+g}' for c in CLOCKS_MS)} ms in turn.",
             "", "| map | convention | pairs registered (time) | mounting and convention exact | offset error "
             "median / max ms | residual deg (median) | s per estimate |", "|---|---|---|---|---|---|---|"]
    for m in maps:
        lines += flight_rows(m, args.frames)
    text = "\n".join(lines) + "\n"
    print(text)
    Path(args.out).write_text(text)


if __name__ == "__main__":
    main()
