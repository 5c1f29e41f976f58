"""Gyro mounting, convention and clock offset: estimated offline from real registrations, and through the
register stage.

Flies the simulator (flapping, over every map in ../shared/data/maps and the simulator's procedural map, never
tuned on, and with ``--panorama`` a panorama photo as a map; a turn early in the flight) and, for
every one of the 24 axis-aligned IMU mountings, in both conventions, with the IMU's clock off by -40 .. +40 ms
(in turn, or every offset for every mounting with ``--all-offsets``):

- offline: consecutive frames registered by the core (``register_pair``, no gyro), the mounting estimated from
  all of them (``stages.register.handeye.estimate``);
- through the stage: the frames as capture publishes them with the IMU's log, registered by the register stage
  in process (``pipeline.testing.run_stage``) with ``register.focal_px`` and ``register.model=attitude`` and
  no mounting given: the stage's own estimate, the frame it adopts it at, and how many pairs it registered
  against the same frames without a gyro; and the same with the three given (``capture.attitude_frame`` and
  ``capture.attitude_offset_ms`` as capture applies them, ``register.imu_to_camera``); a fit adopted with a
  wrong mounting, convention or offset is counted;
- with ``--flights``: whole ``flapstitch stitch`` runs of bench/accuracy.py's flapping flight over each map with
  the IMU's log as ``capture.attitude`` (a few mountings), estimated and given, against the same flight
  without the gyro: global corner error median / end;
- with ``--onset``: the same flights (seeds 1 and 2, two mountings) through capture, denoise, register, fuse and
  mosaic in process, the gyro arriving mid-flight (mounting estimated; the log starting at frame 60) against no
  gyro and the gyro from frame 0: global corner error median / end, and the end frame's error relative to the
  onset frame (what the flight drifted after it).

Prints the tables and writes bench/results/handeye.md.

Usage: .venv/bin/python bench/handeye.py [--frames N] [--map NAME] [--seed N] [--panorama] [--all-offsets]
       [--flights] [--onset] [--smoke] [--out FILE]
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import cv2
import msgspec
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from register import DATA, machine  # noqa: E402
from pipeline.testing import run_stage  # noqa: E402
from schemas.messages import AttitudeWindow  # noqa: E402
from stages.capture.attitude import at, window, world_to_body  # noqa: E402
from stages.capture.simulate import Flight, imu_log  # noqa: E402
from stages.capture.sources import synthetic  # noqa: E402
from stages.capture.stage import CaptureStage  # noqa: E402
from stages.register.core import RegisterConfig, register_pair  # noqa: E402
from stages.register.handeye import axis_aligned, axis_map, estimate  # noqa: E402
from stages.register.stage import RegisterStage  # noqa: E402

CLOCKS_MS = (-40.0, -13.0, 0.0, 23.0, 40.0)
CONVENTIONS = ("world_to_body", "body_to_world")


def spec(map_path: Path | None, frames: int, seed: int = 1) -> str:
    """The flight over ``map_path`` (None: the procedural map)."""
    return f"synthetic:frames={frames},seed={seed},roll_deg=3,exposure_s=0.008,legs=100/90/300/90" + \
        (f",map={map_path}" if map_path else "")


def cases(mountings: list[np.ndarray], all_offsets: bool) -> list[tuple[int, np.ndarray, float]]:
    """(index, mounting, clock offset) to try: each mounting with the next offset in turn, or with all."""
    return [(i, M, c) for i, M in enumerate(mountings)
            for c in (CLOCKS_MS if all_offsets else (CLOCKS_MS[i % len(CLOCKS_MS)],))]


def offline_rows(f: Flight, name: str, todo: list) -> list[str]:
    cfg = f.cfg
    grey = [cv2.cvtColor(s.image, cv2.COLOR_BGR2GRAY) for s in f.frames()]
    t0 = time.perf_counter()
    pairs = []
    for k in range(1, cfg.frames):
        res = register_pair(grey[k - 1], grey[k], RegisterConfig(), seed=k)
        if res.status == "ok":
            pairs.append((int(round((k - 1) / cfg.fps * 1e9)), int(round(k / cfg.fps * 1e9)), res.H))
    reg_s = time.perf_counter() - t0
    rows = []
    for convention in CONVENTIONS:
        exact, offs, resid, times = 0, [], [], []
        for _, M, clock in todo:
            t, q = imu_log(f, M, convention, clock)
            t1 = time.perf_counter()
            got = estimate(pairs, t, q, f.K[0, 0], (cfg.height, cfg.width))
            times.append(time.perf_counter() - t1)
            if got is None:
                continue
            exact += got.convention == convention and got.axis_map == axis_map(M)
            offs.append(abs(got.offset_ms + clock))
            resid.append(got.residual_deg)
        rows.append(f"| {name} | {convention} | {len(pairs)}/{cfg.frames - 1} ({reg_s:.1f} s) | {exact}/{len(todo)} | "
                    f"{np.median(offs):.2f} / {max(offs):.2f} | {np.median(resid):.3f} | {np.mean(times):.3f} |")
    return rows


def stage_rows(f: Flight, source: str, name: str, todo: list) -> list[str]:
    frames = run_stage(CaptureStage, {"source": source}).of("frame")
    alone = sum(r.status == "ok" for r in run_stage(RegisterStage, {}, [("frame", x) for x in frames]).of(
        "registration"))
    params = {"focal_px": float(f.K[0, 0]), "model": "attitude"}
    rows = []
    for convention in CONVENTIONS:
        exact, offs, adopted, worse, worse_given, ms, false = 0, [], [], 0, 0, [], 0
        for _, M, clock in todo:
            t, q = imu_log(f, M, convention, clock)
            inputs = [("frame", msgspec.structs.replace(x, attitude=[float(v) for v in at(t, q, x.stamp_ns)[0]],
                                                        attitude_log=AttitudeWindow(**window(t, q, x.stamp_ns))))
                      for x in frames]
            out = run_stage(RegisterStage, params, inputs)
            ms += out.ms
            got = out.reports.get("gyro", {})
            worse += sum(r.status == "ok" for r in out.of("registration")) < alone
            # the same log with all three given: capture's attitude (convention, offset), the stage's mounting
            given = [("frame", msgspec.structs.replace(x, attitude=world_to_body(
                at(t, q, x.stamp_ns + int(round(clock * 1e6)))[0], convention))) for x in frames]
            out = run_stage(RegisterStage, dict(params, imu_to_camera=axis_map(M)), given)
            worse_given += sum(r.status == "ok" for r in out.of("registration")) < alone
            if got.get("adopted_seq", -1) < 0:
                continue
            right = got["attitude_frame"] == convention and got["imu_to_camera"] == axis_map(M)
            exact += right
            offs.append(abs(got["attitude_offset_ms"] + clock))
            false += not right or offs[-1] > 2.0
            adopted.append(got["adopted_seq"])
        span = f"{min(adopted)} / {int(np.median(adopted))} / {max(adopted)}" if adopted else "never"
        err = f"{np.median(offs):.2f} / {max(offs):.2f}" if offs else "-"
        rows.append(f"| {name} | {convention} | {len(adopted)}/{len(todo)} | {exact}/{len(todo)} | {false} | {err} | {span} | "
                    f"{alone}/{len(frames)} | {worse} | {worse_given} | {np.median(ms):.0f} / "
                    f"{np.percentile(ms, 95):.0f} |")
    return rows


def flight_rows(map_path: Path | None, name: str, mountings: list[np.ndarray], frames: int, seed: int,
                tmp: Path) -> list[str]:
    """bench/accuracy.py's flapping flight over the map, stitched without the gyro and with the IMU's log
    (each mounting, both conventions, clock offsets in turn), estimated and given: corner error median / end."""
    from accuracy import corner_errors, flight_spec, stitch
    source = flight_spec(str(map_path) if map_path else "", frames, seed, calm=False)
    cfg, img = synthetic(source)
    f = Flight(cfg, img)
    truth = [np.linalg.inv(f.frame_to_map(0)) @ f.frame_to_map(i) for i in range(frames)]

    def cell(sets: list[str]) -> tuple[str, dict]:
        placed, summary = stitch(source, sets)
        e = corner_errors(placed, truth, (cfg.height, cfg.width))
        end = f"{e[-1]:.2f}" if np.isfinite(e[-1]) else "lost"
        lost = int(np.isnan(e).sum())
        return f"{np.nanmedian(e):.2f} / {end}" + (f" ({lost} unplaced)" if lost else ""), summary
    alone, _ = cell([])
    rows = []
    for i, M in enumerate(mountings):
        for convention in CONVENTIONS:
            clock = CLOCKS_MS[(2 * i + (convention == "body_to_world")) % len(CLOCKS_MS)]
            t, q = imu_log(f, M, convention, clock)
            log = tmp / f"imu_{i}_{convention}.csv"
            np.savetxt(log, np.column_stack([t, q]), fmt=["%d"] + ["%.9f"] * 4, delimiter=",")
            sets = [f"capture.attitude={log}", "register.model=attitude", f"register.focal_px={f.K[0, 0]:.4f}"]
            est, summary = cell(sets)
            gyro = _find(summary, "adopted_seq")
            fit = "never adopted" if not gyro or gyro.get("adopted_seq", -1) < 0 else \
                (f"{gyro['imu_to_camera']} {gyro['attitude_frame']} {gyro['attitude_offset_ms'] + clock:+.2f} ms, "
                 f"from frame {gyro['adopted_seq']}")
            given, _ = cell(sets + [f"capture.attitude_frame={convention}", f"capture.attitude_offset_ms={-clock:g}",
                                    f"register.imu_to_camera={axis_map(M)}"])
            rows.append(f"| {name} | {axis_map(M)} {convention} {clock:+g} ms | {alone} | {est} | {fit} | {given} |")
            print(rows[-1], file=sys.stderr, flush=True)
    return rows


LATE = 60  # --onset: the IMU log's first sample is this frame's time


def _pipeline(source: str, capture: dict, register: dict) -> tuple[list, dict]:
    """Capture, denoise, register, fuse and mosaic in process: each frame's final placement (None where not
    placed) and the register stage's gyro report."""
    from stages.denoise.stage import DenoiseStage
    from stages.fuse.stage import FuseStage
    from stages.mosaic.stage import MosaicStage
    kept: list[MosaicStage] = []

    class Kept(MosaicStage):
        def __init__(self, *a, **k) -> None:
            super().__init__(*a, **k)
            kept.append(self)
    frames = run_stage(CaptureStage, dict(capture, source=source)).of("frame")
    den = run_stage(DenoiseStage, {}, [("frame", x) for x in frames])
    regs = run_stage(RegisterStage, register, den)
    run_stage(Kept, {"preview_every": 0}, run_stage(FuseStage, {}, den + regs))
    return [kept[0].placed.get(k) for k in range(len(frames))], regs.reports.get("gyro", {})


def onset_rows(map_path: Path | None, name: str, seeds: list[int], frames: int, tmp: Path) -> list[str]:
    """bench/accuracy.py's flapping flight over the map: without the gyro, the gyro arriving mid-flight (mounting
    estimated: adopted partway; the log starting at frame ``LATE``, all given) and the gyro from frame 0."""
    from accuracy import corner_errors, flight_spec
    rows = []
    for seed in seeds:
        source = flight_spec(str(map_path) if map_path else "", frames, seed, calm=False)
        cfg, img = synthetic(source)
        f = Flight(cfg, img)
        truth = [np.linalg.inv(f.frame_to_map(0)) @ f.frame_to_map(k) for k in range(frames)]
        shape = (cfg.height, cfg.width)

        def errors(placed: list, onset: int) -> tuple[np.ndarray, float]:
            rel = [np.linalg.inv(truth[onset]) @ t for t in truth[onset:]]
            return corner_errors(placed, truth, shape), float(corner_errors(placed[onset:], rel, shape)[-1])
        alone, _ = _pipeline(source, {}, {})
        for M, convention, clock in ((axis_aligned()[0], "world_to_body", -40.0),
                                     (axis_aligned()[17], "body_to_world", 23.0)):
            t, q = imu_log(f, M, convention, clock)
            reg = {"model": "attitude", "focal_px": round(float(f.K[0, 0]), 4)}  # as --flights sets it
            given = {"attitude_frame": convention, "attitude_offset_ms": -clock}
            cells = []
            for label in ("estimated", "late", "given"):
                keep = t - clock * 1e6 >= LATE / cfg.fps * 1e9 if label == "late" else np.ones(len(t), bool)
                log = tmp / f"imu_{seed}_{convention}_{label}.csv"
                np.savetxt(log, np.column_stack([t[keep], q[keep]]), fmt=["%d"] + ["%.9f"] * 4, delimiter=",")
                cap = {"attitude": str(log), **({} if label == "estimated" else given)}
                placed, gyro = _pipeline(source, cap, reg if label == "estimated" else
                                         dict(reg, imu_to_camera=axis_map(M)))
                onset = gyro.get("adopted_seq", -1) if label == "estimated" else LATE
                e, drift = errors(placed, onset if onset > 0 else LATE)
                _, drift_alone = errors(alone, onset if onset > 0 else LATE)
                cells.append(f"{np.nanmedian(e):.2f} / {e[-1]:.2f} ({drift:.2f}; {drift_alone:.2f})" +
                             (f", from {onset}" if label == "estimated" else ""))
            e, drift = errors(alone, LATE)
            rows.append(f"| {name} | {seed} | {axis_map(M)} {convention} {clock:+g} ms | {np.nanmedian(e):.2f} / "
                        f"{e[-1]:.2f} ({drift:.2f}) | " + " | ".join(cells) + " |")
            print(rows[-1], file=sys.stderr, flush=True)
    return rows


def _find(tree, key: str) -> dict | None:
    """The first dict in a summary.json tree holding ``key``."""
    if isinstance(tree, dict):
        if key in tree:
            return tree
        tree = list(tree.values())
    if isinstance(tree, list):
        for v in tree:
            if (hit := _find(v, key)) is not None:
                return hit
    return None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "handeye.md"))
    ap.add_argument("--map", default="", help="only the maps whose file name contains this ('procedural': that one)")
    ap.add_argument("--seed", type=int, default=1, help="the simulator's seed (noise, wing beat phases, map)")
    ap.add_argument("--panorama", action="store_true", help="also a panorama photo (boat1.jpg) as a map")
    ap.add_argument("--all-offsets", action="store_true", help="every clock offset for every mounting")
    ap.add_argument("--flights", action="store_true", help="also whole stitch runs of a 120-frame flapping flight")
    ap.add_argument("--flights-only", action="store_true", help="only those")
    ap.add_argument("--onset", action="store_true", help="only the gyro arriving mid-flight, in process (seeds 1, 2)")
    ap.add_argument("--smoke", action="store_true", help="one map, 40 frames, 3 mountings, through the stage only")
    args = ap.parse_args()
    found = sorted((DATA / "maps").glob("*.png")) + sorted((DATA / "maps").glob("*.tif"))
    if not found:
        sys.exit(f"no maps under {DATA / 'maps'}")
    everything: list[tuple[str, Path | None]] = [(m.name, m) for m in found] + [("procedural", None)] + \
        ([("panorama boat1.jpg", DATA / "panorama" / "boat1.jpg")] if args.panorama else [])
    maps = [(n, m) for n, m in everything if (args.map or ("aukerman" if args.smoke else "")) in n]
    if not maps:
        sys.exit(f"no map matches --map {args.map}")
    frames = 40 if args.smoke else args.frames
    mountings = axis_aligned()[::8] if args.smoke else axis_aligned()
    todo = cases(mountings, args.all_offsets)
    clocks = ", ".join(f"{c:+g}" for c in CLOCKS_MS)
    run = " ".join(a for i, a in enumerate(sys.argv[1:]) if not a.startswith("--out") and sys.argv[i] != "--out")
    load = ", ".join(f"{v:.1f}" for v in os.getloadavg())
    lines = ["# Gyro mounting from the images", "", f"Machine: {machine()}; load average at the start {load}", "",
             f"Run: `bench/handeye.py {run}`: a flapping flight (roll 3 deg, 8 ms exposure, seed {args.seed}, a 90 deg "
             f"turn from frame 17 on) over each map; for each convention {len(mountings)} axis-aligned IMU mountings, "
             f"the IMU clock off by {clocks} ms {'each' if args.all_offsets else 'in turn'} ({len(todo)} cases).", ""]
    if not args.smoke and not args.flights_only and not args.onset:
        lines += ["## Offline: every pair of the flight registered by `register_pair` (no gyro), one estimate", "",
                  "| map | convention | pairs registered (time) | mounting and convention exact | offset error "
                  "median / max ms | RMS residual deg (median of the cases) | s per estimate |", "|---|---|---|---|---|---|---|"]
        for name, m in maps:
            cfg, img = synthetic(spec(m, frames, args.seed))
            lines += offline_rows(Flight(cfg, img), name, todo)
            print(*lines[-2:], sep="\n", file=sys.stderr, flush=True)
        lines.append("")
    stage = ["## Through the register stage (`register.model=attitude`): mounting estimated, and given", "",
              "| map | convention | fit adopted | mounting and convention exact | adopted wrong (mounting, convention or "
              "offset over 2 ms) | offset error median / max ms | "
              "adopted at frame min / median / max | pairs registered without gyro | cases with fewer pairs "
              "registered than without, estimated | the same, all given | ms per frame p50 / p95 (estimated) |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    if args.onset:
        lines += ["## The gyro arriving mid-flight (in process, bench/accuracy.py's flapping flight, "
                  f"{args.frames} frames)", "",
                  "Global corner error median / end px, and in brackets the end frame's error relative to the gyro's "
                  f"onset frame (the adopted seq; frame {LATE} for the late log and the columns without an onset) "
                  "for the run and for the run without the gyro.", "",
                  "| map | seed | IMU mounting, convention, clock | without the gyro | mounting estimated | log from "
                  f"frame {LATE}, the rest given | all given, log from frame 0 |", "|---|---|---|---|---|---|---|"]
        with tempfile.TemporaryDirectory() as tmp:
            for name, m in maps:
                lines += onset_rows(m, name, [args.seed, args.seed + 1], args.frames, Path(tmp))
        args.flights_only = True
    lines += [] if args.flights_only else stage
    for name, m in ([] if args.flights_only else maps):
        source = spec(m, frames, args.seed)
        cfg, img = synthetic(source)
        lines += stage_rows(Flight(cfg, img), source, name, todo)
        print(*lines[-2:], sep="\n", file=sys.stderr, flush=True)
    if (args.flights or args.flights_only) and not args.onset:
        lines += ["", "## Whole flights (`flapstitch stitch`, bench/accuracy.py's flapping flight, 120 frames): global "
                  "corner error median / end px", "",
                  "| map | IMU mounting, convention, clock | without the gyro | gyro estimated | the fit (offset error) "
                  "| all given |", "|---|---|---|---|---|---|"]
        with tempfile.TemporaryDirectory() as tmp:
            for name, m in maps:
                lines += flight_rows(m, name, axis_aligned()[5::12], 120, args.seed, Path(tmp))
    text = "\n".join(lines) + "\n"
    print(text)
    Path(args.out).write_text(text)


if __name__ == "__main__":
    main()
