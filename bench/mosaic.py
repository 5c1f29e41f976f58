"""Mosaic and fusion benchmark. Prints markdown tables (and writes bench/results/mosaic.md):
1. ms per frame of each blending method and each fusion method at 320x240 and 640x480;
2. fusion quality on registered real pairs (airplane01): Q^AB/F (Xydeas & Petrovic), spatial frequency and
   entropy of wavelet fusion against plain averaging;
3. global corner error of every frame against ground truth on 300-frame synthetic flapping flights (4 seeds):
   the stitch pipeline with and without the gyro's rotation and with each drift correction, beside chained
   cv2.findTransformECC and ORB + RANSAC;
4. loop closure live on a two-lap racetrack: how far the second lap's frames are from the first lap's at the
   crossing, in the updates and revisions the mosaic stage published, with and without the gyro.

Usage: .venv/bin/python bench/mosaic.py [--frames N] [--out FILE]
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

from pipeline.testing import run_stage  # noqa: E402
from register import DATA, ecc, machine, orb, report  # noqa: E402
from schemas import FusedFrame, Registration  # noqa: E402
from stages.capture.simulate import Flight, FlightConfig, quaternion  # noqa: E402
from stages.denoise.core import sharpness  # noqa: E402
from stages.fuse import core as fusion  # noqa: E402
from stages.mosaic.blend import METHODS as BLENDS  # noqa: E402
from stages.imagemsg import from_array  # noqa: E402
from stages.mosaic.stage import MosaicStage  # noqa: E402
from stages.register.core import RegisterConfig, rectifier, register_pair  # noqa: E402


def sim(n: int, size: tuple[int, int], seed: int = 3) -> list:
    w, h = size
    return list(Flight(FlightConfig(frames=n, width=w, height=h, altitude=300.0 * w / 320, seed=seed)).frames())


def placed_frames(frames: list) -> list[tuple[str, FusedFrame]]:
    """The mosaic stage's input for simulated frames at their true placements: each registered exactly
    against the one before (the mosaic then places frame k at frame 0's inverse times its truth)."""
    out = []
    for k, f in enumerate(frames):
        H = np.eye(3) if k == 0 else np.linalg.inv(frames[k - 1].H) @ f.H
        reg = Registration(seq=k, stamp_ns=k, reference_seq=k - 1, model="homography", status="ok",
                           H=[float(v) for v in (H / H[2, 2]).ravel()])
        out.append(("frame", FusedFrame(seq=k, stamp_ns=k, source=f"sim#{k}", status="ok", registration=reg,
                                        image=from_array(f.image))))
    return out


def blend_rows(n: int) -> list[str]:
    rows = ["| method | 320x240 ms/frame | 640x480 ms/frame |", "|---|---|---|"]
    flights = {s: sim(n, s) for s in ((320, 240), (640, 480))}
    for method in BLENDS:
        cells = []
        for frames in flights.values():
            out = run_stage(MosaicStage, {"blend": method, "scale": 1.0, "refine": "none", "preview_every": 0},
                            placed_frames(frames))
            assert out.counters.get("placed") == len(frames), out.counters
            cells.append(f"{np.median(out.ms[1:]):.2f}")
        rows.append(f"| blend {method} | " + " | ".join(cells) + " |")
    for method in ("average", "wavelet"):
        cells = []
        for frames in flights.values():
            ts = []
            for a, b in zip(frames[:-1], frames[1:]):
                h, w = b.image.shape[:2]
                M = np.linalg.inv(b.H) @ a.H
                t = time.perf_counter()
                warped = cv2.warpPerspective(a.image, M, (w, h))
                mask = cv2.warpPerspective(np.full((h, w), 255, np.uint8), M, (w, h)) > 0
                fusion.fuse([b.image, warped], [np.ones((h, w), bool), mask], method, [1.0, 1.0])
                ts.append(time.perf_counter() - t)
            cells.append(f"{1000 * np.median(ts):.2f}")
        rows.append(f"| fuse {method} (window 1, incl. warp) | " + " | ".join(cells) + " |")
    return rows


def fusion_rows(n: int) -> list[str]:
    path = DATA / "video" / "airplane01.mjpeg"
    if not path.exists():
        return [f"(skipped: {path} not present)"]
    cap = cv2.VideoCapture(str(path))
    frames = []
    while len(frames) < n + 1:
        ok, img = cap.read()
        if not ok:
            break
        frames.append(img)
    scores = {"wavelet": [], "average": []}
    wins = 0
    for a, b in zip(frames[:-1], frames[1:]):
        ga, gb = (cv2.cvtColor(x, cv2.COLOR_BGR2GRAY) for x in (a, b))
        r = register_pair(ga, gb, RegisterConfig(), seed=1)
        if r.status != "ok":
            continue
        h, w = a.shape[:2]
        bw = cv2.warpPerspective(b, r.H, (w, h))
        mask = cv2.erode(cv2.warpPerspective(np.full((h, w), 255, np.uint8), r.H, (w, h)), np.ones((7, 7), np.uint8)) > 0
        crop = np.ix_(mask.any(1), mask.any(0))
        s = [sharpness(a[crop]), sharpness(bw[crop])]
        q = {}
        for method in scores:
            f = fusion.fuse([a, bw], [np.ones((h, w), bool), mask], method, s)
            q[method] = fusion.qabf(a[crop], bw[crop], f[crop])
            scores[method].append((q[method], fusion.spatial_frequency(f[crop]), fusion.entropy(f[crop])))
        wins += q["wavelet"] > q["average"]
    rows = ["| fusion | Q^AB/F | spatial frequency | entropy |", "|---|---|---|---|"]
    for method, vals in scores.items():
        v = np.array(vals)
        rows.append(f"| {method} | {v[:, 0].mean():.4f} | {v[:, 1].mean():.3f} | {v[:, 2].mean():.4f} |")
    rows.append(f"\nWavelet fusion beats averaging on Q^AB/F in {wins} of {len(scores['wavelet'])} registered "
                f"airplane01 pairs.")
    return rows


def corner_errors(H: list[np.ndarray], G: list[np.ndarray], w: int = 320, h: int = 240) -> np.ndarray:
    c = np.array([[0, 0, 1], [w, 0, 1], [w, h, 1], [0, h, 1]], float).T
    out = []
    for a, b in zip(H, G):
        if a is None:
            out.append(np.nan)
            continue
        pa, pb = a @ c, b @ c
        out.append(np.linalg.norm(pa[:2] / pa[2] - pb[:2] / pb[2], axis=0).max())
    return np.array(out)


def chained(pair_fn, frames: list[np.ndarray]) -> list[np.ndarray | None]:
    """Chain a pairwise estimator (cur -> ref) into frame -> first-frame transforms; a failed pair breaks it."""
    out, H = [np.eye(3)], np.eye(3)
    for ref, cur in zip(frames[:-1], frames[1:]):
        R = pair_fn(ref, cur) if H is not None else None
        H = None if R is None or H is None else H @ R
        out.append(H)
    return out


def corners_of(M: np.ndarray, w: int = 320, h: int = 240) -> np.ndarray:
    p = M @ np.array([[0, 0, 1], [w, 0, 1], [w, h, 1], [0, h, 1]], float).T
    return (p[:2] / p[2]).T


def up_to_one_homography(H: list[np.ndarray], G: list[np.ndarray]) -> list[np.ndarray]:
    """``H`` after the one homography that best maps all their corners onto the truth's: what is left once
    frame 0's own error (its attitude, which every placement is expressed in) is taken out."""
    fix, _ = cv2.findHomography(np.vstack([corners_of(a) for a in H]), np.vstack([corners_of(b) for b in G]), 0)
    return [fix @ a for a in H]


def stitch_placements(spec: str, sets: list[str]) -> tuple[list[np.ndarray | None], float]:
    """A stitch run's placements (frame pixels -> frame 0 pixels; None where it failed) and its wall time."""
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        subprocess.run([sys.executable, "-m", "pipeline.cli", "stitch", spec, "-o", tmp, "--record", "off", *sets],
                       check=True, cwd=ROOT, capture_output=True)
        wall = time.perf_counter() - t
        recs = [json.loads(line) for line in (Path(tmp) / "transforms.jsonl").read_text().splitlines()]
    H0 = np.linalg.inv(np.reshape(recs[0]["H"], (3, 3)))
    return [None if r["H"] is None else H0 @ np.reshape(r["H"], (3, 3)) for r in recs], wall


def stitch_errors(spec: str, sets: list[str], G: list[np.ndarray]) -> tuple[np.ndarray, float]:
    """Corner errors of a stitch run against ground truth, and its wall time."""
    H, wall = stitch_placements(spec, sets)
    return corner_errors(H, G), wall


def drift_rows(n: int, seeds: tuple[int, ...], smoke: bool = False) -> list[str]:
    gyro = ["--set", "register.model=attitude", "--set", "register.focal_px={focal}"]
    variants = [
        ("gyro rotation + keyframe refinement and graph (register.model=attitude; the default)", gyro, []),
        ("gyro rotation + canvas refinement (mosaic.refine=canvas)", gyro, ["--set", "mosaic.refine=canvas"]),
        ("gyro rotation, chained (mosaic.refine=none)", gyro, ["--set", "mosaic.refine=none"]),
        ("homography + keyframe refinement and graph (no gyro; the default)", [], []),
        ("homography + keyframe graph held to views of a plane (no gyro; mosaic.focal_px)",
         ["--set", "mosaic.focal_px={focal}"], []),
        ("homography + canvas refinement (no gyro)", [], ["--set", "mosaic.refine=canvas"]),
        ("homography, chained (no gyro)", [], ["--set", "mosaic.refine=none"]),
    ]
    variants = variants[:1] if smoke else variants
    head = "| method | " + " | ".join(f"seed {s}: median / end px" for s in seeds) + " | wall s (seed 1) |"
    rows = [head, "|---" * (len(seeds) + 2) + "|"]
    flights = {s: Flight(FlightConfig(frames=n, seed=s)) for s in seeds}
    truth = {s: [np.linalg.inv(f.frame_to_map(0)) @ f.frame_to_map(i) for i in range(n)] for s, f in flights.items()}
    for label, base, sets in variants:
        cells, wall1 = [], 0.0
        for s in seeds:
            args = [a.format(focal=f"{flights[s].K[0, 0]:.4f}") for a in base] + sets
            e, wall = stitch_errors(f"synthetic:frames={n},seed={s}", args, truth[s])
            wall1 = wall1 or wall
            failed = int(np.isnan(e).sum())
            cells.append(f"{np.nanmedian(e):.2f} / {e[-1]:.2f}" + (f" ({failed} failed)" if failed else ""))
            print(f"  {label}, seed {s}: {cells[-1]}", file=sys.stderr)
        rows.append(f"| {label} | " + " | ".join(cells) + f" | {wall1:.1f} |")
    frames = list(flights[seeds[0]].frames())
    grey = [cv2.cvtColor(t.image, cv2.COLOR_BGR2GRAY) for t in frames]
    for label, fn in (("chained cv2.findTransformECC (euclidean)", ecc), ("chained ORB + RANSAC homography", orb)):
        t = time.perf_counter()
        e = corner_errors(chained(fn, grey), truth[seeds[0]])
        wall = time.perf_counter() - t
        end = f"{e[-1]:.2f}" if np.isfinite(e[-1]) else "lost"
        cells = [f"{np.nanmedian(e):.2f} / {end} ({int(np.isnan(e).sum())} failed)"] + ["not run"] * (len(seeds) - 1)
        rows.append(f"| {label} | " + " | ".join(cells) + f" | {wall:.1f} |")
    return rows


def gyro_noise_rows(n: int, seed: int = 1, noises: tuple[float, ...] = (0.0, 0.05, 0.1, 0.3)) -> list[str]:
    """How the gyro's attitude errors carry into the mosaic: register.model=attitude against the homography,
    both with keyframe refinement, as the reported attitude gets white noise (the images stay the same).
    Errors in frame 0's pixels, in the level map plane (the placements seen through frame 0's rectifier:
    what ``mosaic.frame=level`` renders; the truth through frame 0's true one), and up to one homography."""
    rows = ["| attitude noise (deg, per axis) | gyro: frame 0 px | gyro: level plane px | gyro: up to one "
            "homography | homography: frame 0 px | homography: up to one homography |", "|---|---|---|---|---|---|"]
    homography = None  # the images are the same whatever the noise: the homography runs once
    for noise in noises:
        flight = Flight(FlightConfig(frames=n, seed=seed, gyro_noise_deg=noise))
        truth = [np.linalg.inv(flight.frame_to_map(0)) @ flight.frame_to_map(i) for i in range(n)]
        f = flight.K[0, 0]
        first = next(iter(flight.frames()))
        P_reported = rectifier(first.q, f, first.image.shape[:2])
        P_true = rectifier(quaternion(flight.pose(0.0)[1]), f, first.image.shape[:2])
        spec = f"synthetic:frames={n},seed={seed},gyro_noise_deg={noise}"
        H, _ = stitch_placements(spec, ["--set", "register.model=attitude", "--set", f"register.focal_px={f:.4f}"])
        metrics = [corner_errors(H, truth),
                   corner_errors([None if h is None else P_reported @ h for h in H], [P_true @ g for g in truth]),
                   corner_errors(up_to_one_homography(H, truth), truth)]
        if homography is None:
            Hh, _ = stitch_placements(spec, [])
            homography = [corner_errors(Hh, truth), corner_errors(up_to_one_homography(Hh, truth), truth)]
        cells = [f"{np.nanmedian(e):.2f} / {e[-1]:.2f}" for e in metrics + homography]
        rows.append(f"| {noise} | " + " | ".join(cells) + " |")
        print(f"  gyro noise {noise}: {cells}", file=sys.stderr)
    return rows


def live_placements(recording: Path) -> dict[int, dict[int, np.ndarray]]:
    """Per published seq, the latest placement of every frame a live viewer knew then (updates, revisions)."""
    from pipeline.recording import read
    from schemas import decode_any
    from schemas.messages import MosaicRevision
    events = []
    for m in read(recording).messages:
        if m.topic.endswith(("/mosaic/update", "/mosaic/revision")):
            msg = decode_any(m.data)
            events.append((msg.seq, isinstance(msg, MosaicRevision), msg))
    known: dict[int, np.ndarray] = {}
    out = {}
    for seq, revision, msg in sorted(events, key=lambda e: (e[0], e[1])):
        if revision:
            known.update({s: np.reshape(H, (3, 3)) for s, H in zip(msg.frames, msg.H)})
        elif msg.H is not None:
            known[seq] = np.reshape(msg.H, (3, 3))
        out[seq] = dict(known)
    return out


def racetrack_rows(lap: int = 200) -> list[str]:
    """Two laps (legs 300/180/300/180 at 90 deg/s: one lap is 200 frames, the wing beat in phase): the
    largest corner error of frame k + lap placed relative to frame k, k over the first 20 frames."""
    spec = f"synthetic:frames={2 * lap},seed=1,legs=300/180/300/180,turn_rate_deg=90"
    flight = Flight(FlightConfig(frames=2 * lap, seed=1, legs="300/180/300/180", turn_rate_deg=90.0))
    c = np.array([[0, 0, 1], [320, 0, 1], [320, 240, 1], [0, 240, 1]], float).T
    rows = ["| registration | live, 40 frames into lap 2: median / worst px | at the end: median / worst px "
            "| loop edges | revisions |", "|---|---|---|---|---|"]
    for label, sets in (("homography (no gyro)", []), ("gyro rotation (register.model=attitude)",
                        ["--set", "register.model=attitude", "--set", f"register.focal_px={flight.K[0, 0]:.4f}"])):
        with tempfile.TemporaryDirectory() as tmp:
            subprocess.run([sys.executable, "-m", "pipeline.cli", "stitch", spec, "-o", tmp, "--record", "lean",
                            *sets], check=True, cwd=ROOT, capture_output=True)
            timeline = live_placements(Path(tmp) / "recording.mcap")
            counters = json.loads((Path(tmp) / "summary.json").read_text())["stages"]["mosaic/0"]["counters"]
        cells = []
        for known in (timeline[lap + 40], timeline[max(timeline)]):
            e = []
            for k in range(20):
                a = np.linalg.inv(known[k]) @ known[k + lap]
                b = np.linalg.inv(flight.frame_to_map(k)) @ flight.frame_to_map(k + lap)
                pa, pb = a @ c, b @ c
                e.append(np.linalg.norm(pa[:2] / pa[2] - pb[:2] / pb[2], axis=0).max())
            cells.append(f"{np.median(e):.2f} / {np.max(e):.2f}")
        rows.append(f"| {label} | " + " | ".join(cells) + f" | {counters.get('loop_edges', 0)} | "
                    f"{counters.get('graph_solves', 0)} solves, {counters.get('revised_frames', 0)} frames moved |")
        print(f"  racetrack {label}: {cells}", file=sys.stderr)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300, help="frames of the synthetic flight (default 300)")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "mosaic.md"))
    ap.add_argument("--smoke", action="store_true", help="a few frames of each section (that the bench runs)")
    a = ap.parse_args()
    frames = 12 if a.smoke else a.frames
    cv2.setNumThreads(1)
    lines = ["# Mosaic and fusion benchmark", "", f"Machine: {machine()}", "", "## Time per frame (one core)", ""]
    lines += blend_rows(4 if a.smoke else 40)
    lines += ["", "## Fusion quality on registered real pairs (airplane01, 60 pairs)", ""]
    lines += fusion_rows(2 if a.smoke else 60)
    lines += ["", f"## Global corner error against ground truth, {a.frames}-frame synthetic flapping flights", "",
              "Largest corner error of every frame's placement relative to frame 0, in frame pixels (320x240): "
              "median over the flight and at its last frame. Targets: 1 px median, 3 px at the end.", ""]
    lines += drift_rows(frames, (1,) if a.smoke else (1, 2, 3, 4), a.smoke)
    lines += ["", "### Sensitivity to attitude errors (seed 1)", "",
              "The gyro model trusts the reported rotation; white noise on it (what a real AHRS adds, and "
              "what a few milliseconds of frame/attitude timing error cause during a wing beat) goes into "
              "the placements. In frame 0's pixels, frame 0's own attitude error distorts every placement "
              "projectively; the level plane (frame 0 seen through its gyro rectifier, what mosaic.png shows by "
              "default with the gyro: mosaic.frame=level) has no such lever. \"Up to one homography\" takes out "
              "the best single projective distortion: what remains is the mosaic's inconsistency.", ""]
    lines += gyro_noise_rows(frames, noises=(0.0,) if a.smoke else (0.0, 0.05, 0.1, 0.3))
    lines += ["", "## Loop closure live: a racetrack flown twice", "",
              "Two laps of one loop (300 px legs, 180 deg turns; 200 frames a lap). For the first 20 frames k: "
              "the largest corner error of frame k + 200 placed relative to frame k against the truth, as a live "
              "viewer knew it (the MosaicUpdate of each frame, then the MosaicRevisions the keyframe graph sent) "
              "40 frames into the second lap, and at the end. Target: within 1 px.", ""]
    lines += [] if a.smoke else racetrack_rows()  # two 200-frame laps: no smoke size
    report(lines, a.out)


if __name__ == "__main__":
    main()
