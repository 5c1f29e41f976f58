"""Accuracy of the whole pipeline on a development corpus, beside chained ORB + RANSAC and chained ECC
(Euclidean) baselines run on the same frames. Prints markdown and writes bench/results/accuracy.md.

1. Simulated flights (``flapstitch stitch synthetic:...``) over every map in ../shared/data/maps, the
   simulator's procedural map and (``--full``) the panorama photos as maps; calm and flapping flights, and with
   ``--full`` low-texture maps, the gyro's rotation (register.model=attitude) and more seeds: global corner
   error (largest corner distance of every frame's placement relative to frame 0 against the exact truth,
   frame pixels), median over the flight and at its last frame.
2. Every real clip in ../shared/data (airplane01, rotate, shake, zoom, test3, the Brighton survey): frames
   placed, agreement of neighbours 1 and 30 frames apart (zero-mean NCC of the band-passed overlap that the
   two placements claim, ``stages.register.core.overlap_ncc``; pairs whose placements claim less than 15 %
   overlap are left out and counted), the same 1 apart over only the pairs every method measures (a mean over
   the pairs a chain gets right flatters it), placements a flat map cannot hold, and ms per frame of the
   pipeline's wall time.

Usage: .venv/bin/python bench/accuracy.py [--full] [--out FILE]  (default: a few minutes on 2 cores)
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from register import DATA, ecc, machine, orb, report  # noqa: E402
from stages.capture.simulate import Flight  # noqa: E402
from stages.capture.sources import synthetic  # noqa: E402
from stages.register.core import normalise_pair, overlap_fraction, overlap_ncc, placement_problem  # noqa: E402

Placements = list  # per frame: 3x3 frame -> common-plane pixels, or None where not placed


def stitch(source: str, sets: list[str]) -> tuple[Placements, dict]:
    """A ``flapstitch stitch`` run's placements (frame pixels -> mosaic pixels) and its summary."""
    with tempfile.TemporaryDirectory() as tmp:
        args = [sys.executable, "-m", "pipeline.cli", "stitch", source, "-o", tmp, "--record", "off"]
        for s in sets:
            args += ["--set", s]
        subprocess.run(args, check=True, cwd=ROOT, capture_output=True)
        recs = [json.loads(line) for line in (Path(tmp) / "transforms.jsonl").read_text().splitlines()]
        summary = json.loads((Path(tmp) / "summary.json").read_text())
    return [None if r["H"] is None else np.reshape(r["H"], (3, 3)) for r in recs], summary


def chain(pair_fn, frames: list[np.ndarray]) -> Placements:
    """A pairwise estimator (cur -> ref) chained onto frame 0; a frame whose pair fails is not placed and the
    next is registered against the last placed one."""
    out: Placements = [np.eye(3)]
    last = 0
    for k in range(1, len(frames)):
        R = pair_fn(frames[last], frames[k])
        if R is None or not np.isfinite(R).all():
            out.append(None)
            continue
        out.append(out[last] @ R)
        last = k
    return out


def corner_errors(H: Placements, truth: list[np.ndarray], shape: tuple[int, int]) -> np.ndarray:
    """Largest corner distance of each placement relative to frame 0 against the truth (NaN: not placed)."""
    h, w = shape
    c = np.array([[0, 0, 1], [w, 0, 1], [w, h, 1], [0, h, 1]], float).T
    if H[0] is None:
        return np.full(len(H), np.nan)
    H0 = np.linalg.inv(H[0])
    out = []
    for a, b in zip(H, truth):
        if a is None:
            out.append(np.nan)
            continue
        pa, pb = (H0 @ a) @ c, b @ c
        out.append(np.linalg.norm(pa[:2] / pa[2] - pb[:2] / pb[2], axis=0).max())
    return np.array(out)


def agreement(H: Placements, grey: list[np.ndarray], gap: int) -> tuple[dict[int, float], int]:
    """NCC of the band-passed overlap of each pair of frames ``gap`` apart as their placements put them (by
    the first frame's index), and the number of pairs left out because the placements claim < 15 % overlap."""
    vals, skipped = {}, 0
    for i in range(len(H) - gap):
        a, b = H[i], H[i + gap]
        if a is None or b is None:
            continue
        rel = np.linalg.inv(a) @ b
        rel = rel / rel[2, 2]
        if not np.isfinite(rel).all() or overlap_fraction(rel, grey[i].shape) < 0.15:
            skipped += 1
            continue
        x, y = normalise_pair(grey[i], grey[i + gap])
        vals[i] = overlap_ncc(x, y, rel)[0]
    return vals, skipped


def mean_of(vals: dict[int, float], pairs=None) -> float:
    """The mean of ``vals`` (over ``pairs`` only, if given); NaN when there is none."""
    picked = [v for i, v in vals.items() if pairs is None or i in pairs]
    return float(np.mean(picked)) if picked else float("nan")


def video(path: Path, n: int) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(path))
    out = []
    while not n or len(out) < n:
        ok, f = cap.read()
        if not ok:
            break
        out.append(cv2.cvtColor(f, cv2.COLOR_BGR2GRAY))
    return out


SMOKE = False  # --smoke


def real_rows(full: bool) -> list[str]:
    clips = [(DATA / "video" / name, 0 if full or name == "test3.mp4" else 200)
             for name in ("airplane01.mjpeg", "rotate.mjpeg", "shake.mjpeg", "zoom.mjpeg", "test3.mp4")]
    rows = ["| clip | method | placed | NCC 1 apart (pairs) | NCC 30 apart (pairs) | NCC 1 apart, pairs all "
            "measure | not on a flat map | ms/frame |", "|---|---|---|---|---|---|---|---|"]
    survey = DATA / "uav_brighton_beach" / "images"
    if SMOKE:  # that it runs: a few frames of one clip
        clips, survey = [(clips[0][0], 12)], None
    for path, n in clips + ([(survey, 0)] if survey else []):
        if not path.exists():
            rows.append(f"| {path.name} | (not present) | | | | | | |")
            continue
        if path.is_dir():
            files = sorted(p for p in path.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
            grey = [cv2.imread(str(p), cv2.IMREAD_REDUCED_GRAYSCALE_4) for p in files]
            sets, width = [], cv2.imread(str(files[0]), cv2.IMREAD_GRAYSCALE).shape[1]
        else:
            grey = video(path, n)
            width = grey[0].shape[1]
            sets = [f"capture.max_frames={n}"] if n else []
        t = time.perf_counter()
        ours, summary = stitch(str(path), sets)
        wall = time.perf_counter() - t
        worked = summary.get("reports", {}).get("resolution")  # photos halved to capture.max_side
        k = grey[0].shape[1] / (worked["width"] if worked else width)
        K = np.diag([1 / k, 1 / k, 1.0])  # reduced-image pixels -> the pixels the pipeline worked at
        ours = [None if H is None else H @ K for H in ours]
        methods = [("flapstitch", ours, 1000 * summary.get("wall_s", wall) / len(grey))]
        for label, fn in (("chained ORB + RANSAC", orb), ("chained ECC (euclidean)", ecc)):
            t = time.perf_counter()
            placed = chain(fn, grey)
            methods.append((label, placed, 1000 * (time.perf_counter() - t) / len(grey)))
        gaps = [gap for gap in (1, 30) if gap < len(grey)]
        scores = [{gap: agreement(H, grey, gap) for gap in gaps} for _, H, _ in methods]
        # the pairs every method measures: a mean over only the pairs a chain gets right flatters it
        common = {gap: set.intersection(*(set(s[gap][0]) for s in scores)) for gap in gaps}
        for (label, H, ms), score in zip(methods, scores):
            n_ok = sum(h is not None for h in H)
            cells = []
            for gap in (1, 30):
                vals, skipped = score.get(gap, ({}, 0))
                cells.append(f"{mean_of(vals):.3f} ({len(vals)}" + (f", {skipped} left out" if skipped else "") + ")")
            cells.append(f"{mean_of(score[1][0], common[1]):.3f} ({len(common[1])})" if 1 in score else "nan (0)")
            flat = sum(1 for h in H if h is not None and placement_problem(h / h[2, 2], grey[0].shape))
            name = path.parent.name if path.is_dir() else path.name
            rows.append(f"| {name} | {label} | {n_ok}/{len(H)} | {' | '.join(cells)} | {flat} | {ms:.0f} |")
            print(rows[-1], file=sys.stderr, flush=True)
    return rows


def low_texture(map_path: str, out: Path) -> str:
    """A map with a quarter of its contrast and its detail blurred away (sand, water, fields)."""
    img = cv2.imread(map_path, cv2.IMREAD_COLOR) if map_path else synthetic("synthetic:")[1]
    if img is None:
        img = Flight(synthetic("synthetic:")[0]).map
    soft = cv2.GaussianBlur(img, (0, 0), 2.0).astype(np.float32)
    soft = (soft - soft.mean()) * 0.25 + 128
    cv2.imwrite(str(out), np.clip(soft, 0, 255).astype(np.uint8))
    return str(out)


def flight_spec(map_path: str, frames: int, seed: int, calm: bool) -> str:
    """A flight whose path stays on the map: legs, speed and altitude scaled to its smaller side."""
    img = cv2.imread(map_path, cv2.IMREAD_COLOR) if map_path else None
    side = min(img.shape[:2]) if img is not None else 2400
    alt, leg, speed = 0.28 * side, 0.28 * side, 0.12 * side
    spec = f"synthetic:frames={frames},seed={seed},altitude={alt:.0f},speed={speed:.0f},legs={leg:.0f}/90/{leg:.0f}/90"
    if map_path:
        spec += f",map={map_path}"
    if calm:
        spec += ",roll_deg=0,pitch_deg=0,bob=0,exposure_s=0.001"
    else:
        spec += ",roll_deg=3,exposure_s=0.008"
    return spec


def sim_rows(full: bool, tmp: Path) -> list[str]:
    maps = [("procedural", "")] + [(p.name, str(p)) for p in sorted((DATA / "maps").glob("*"))
                                   if p.suffix.lower() in (".png", ".tif", ".jpg")]
    if full:
        maps += [(p.name, str(p)) for p in sorted((DATA / "panorama").glob("*1.jpg"))]
        maps += [(f"{name} (low texture)", low_texture(path, tmp / f"low_{i}.png")) for i, (name, path) in
                 enumerate(list(maps))]
    frames, seeds = (200, (1, 2, 3)) if full else (120, (1,))
    variants = [("calm", True, []), ("flapping", False, [])]
    if SMOKE:  # that it runs: one short calm flight over the procedural map
        maps, frames, variants = maps[:1], 12, variants[:1]
    if full:
        variants.append(("flapping, gyro rotation", False, ["register.model=attitude"]))
    rows = ["| map | flight | seed | flapstitch median / end px | chained ORB | chained ECC | wall s |",
            "|---|---|---|---|---|---|---|"]

    def cell(e: np.ndarray) -> str:
        lost = int(np.isnan(e).sum())
        if lost > len(e) // 2:
            return f"lost ({lost} unplaced)"
        end = f"{e[-1]:.2f}" if np.isfinite(e[-1]) else "lost"
        return f"{np.nanmedian(e):.2f} / {end}" + (f" ({lost} unplaced)" if lost else "")

    for name, path in maps:
        for label, calm, sets in variants:
            for seed in seeds:
                spec = flight_spec(path, frames, seed, calm)
                cfg, map_img = synthetic(spec)
                flight = Flight(cfg, map_img)
                truth = [np.linalg.inv(flight.frame_to_map(0)) @ flight.frame_to_map(i) for i in range(frames)]
                extra = [s + f",register.focal_px={flight.K[0, 0]:.4f}" for s in sets]
                t = time.perf_counter()
                ours, _ = stitch(spec, [x for s in extra for x in s.split(",")])
                wall = time.perf_counter() - t
                shape = (cfg.height, cfg.width)
                cells = [cell(corner_errors(ours, truth, shape))]
                if not sets:
                    grey = [cv2.cvtColor(f.image, cv2.COLOR_BGR2GRAY) for f in flight.frames()]
                    cells += [cell(corner_errors(chain(fn, grey), truth, shape)) for fn in (orb, ecc)]
                else:
                    cells += ["(as above)", "(as above)"]
                rows.append(f"| {name} | {label} | {seed} | " + " | ".join(cells) + f" | {wall:.1f} |")
                print(rows[-1], file=sys.stderr, flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--full", action="store_true", help="the whole corpus: more maps, variants, seeds, frames")
    ap.add_argument("--smoke", action="store_true", help="a few frames of each section (that the bench runs)")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "accuracy.md"))
    args = ap.parse_args()
    global SMOKE
    SMOKE = args.smoke
    cv2.setNumThreads(1)
    t = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        sims = sim_rows(args.full, Path(tmp))
    real = real_rows(args.full)
    lines = ["# Accuracy on the development corpus", "", f"Machine: {machine()}", "",
             f"Run: `bench/accuracy.py{' --full' if args.full else ''}`, {time.perf_counter() - t:.0f} s.", "",
             "## Simulated flights: global corner error against the exact truth", "",
             "Largest corner distance of each frame's placement relative to frame 0 (frame pixels, 320x240): "
             "median over the flight / at its last frame.", "", *sims, "",
             "## Real clips: frames placed and agreement of neighbours", "",
             "NCC: zero-mean normalised cross-correlation of the band-passed overlap the two placements claim "
             "(1 = identical); 'not on a flat map': placements that mirror, fold or stretch a frame more than "
             "8x across it. ms/frame: the pipeline's wall time per frame (all stages, 2 cores), the baselines' "
             "compute time.", "", *real]
    report(lines, args.out)


if __name__ == "__main__":
    main()
