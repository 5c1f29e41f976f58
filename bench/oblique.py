"""Oblique flights with a horizon, a take-off climb and a glinting lake, beside a chained ORB + RANSAC
baseline on the same frames. Prints markdown and writes bench/results/oblique.md.

A proxy of a footage kind the project was never tuned on (a real DJI flight: oblique, horizon, lake water,
glint, take-off climb), built by the simulator (``tilt_deg``, ``climb``, ``water``) over both shared maps:
photos a second apart while the altitude triples,
and real survey photos (Brighton, nadir) made oblique honestly: a camera rotated about its centre sees a
plane through exactly the homography K R K^-1, so each photo is re-viewed tilted and what the rotated camera
would see beyond the photo is filled with a smooth sky. For every run: frames placed, and the mean NCC of
neighbours 1 apart over the overlap their placements claim (``bench/accuracy.py``'s ``agreement``), and the
reasons the pipeline gave for the frames it did not place (transforms.jsonl). The simulated flights are also
stitched with the gyro (``register.model=attitude`` and the simulator's focal length: the gyro's level map),
and their placements measured against the simulator's truth on each frame's nearest ground (``ground_errors``).

Usage: .venv/bin/python bench/oblique.py [--smoke] [--out FILE]
"""
from __future__ import annotations

import argparse
import collections
import json
import re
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

from accuracy import agreement, chain, mean_of  # noqa: E402
from register import DATA, machine, orb, report  # noqa: E402
from stages.capture.simulate import Flight  # noqa: E402
from stages.capture.sources import synthetic  # noqa: E402


def stitch(source: str, sets: list[str]) -> tuple[list, collections.Counter]:
    """A ``flapstitch stitch`` run's placements and the count of its failure reasons (numbers stripped)."""
    with tempfile.TemporaryDirectory() as tmp:
        args = [sys.executable, "-m", "pipeline.cli", "stitch", source, "-o", tmp, "--record", "off"]
        for s in sets:
            args += ["--set", s]
        subprocess.run(args, check=True, cwd=ROOT, capture_output=True)
        recs = [json.loads(line) for line in (Path(tmp) / "transforms.jsonl").read_text().splitlines()]
    why = collections.Counter(re.sub(r"[\d.]+", "N", re.sub(r"^registration failed:? \(?(vs \d+: )?", "",
                                                             r.get("reason", ""))).split(" (")[0].split(";")[0][:70]
                              for r in recs if r["H"] is None)
    return [None if r["H"] is None else np.reshape(r["H"], (3, 3)) for r in recs], why


def flights(smoke: bool) -> list[tuple[str, str]]:
    """(label, synthetic spec): oblique survey photos (one a second) of a take-off climb over a lake, over
    each shared map: straight, and with a 60 degree turn."""
    maps = sorted(p for p in (DATA / "maps").glob("*") if p.suffix.lower() in (".png", ".tif", ".jpg"))
    out = []
    for path in maps[:1] if smoke else maps:
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        side = min(img.shape[:2])
        alt, speed = 0.2 * side, 0.09 * side
        base = (f"synthetic:map={path},frames={8 if smoke else 30},fps=1,altitude={alt:.0f},speed={speed:.0f},"
                "fov_deg=70,roll_deg=2,pitch_deg=2,exposure_s=0.002,water=0.12,climb=2")
        variants = [(70, "straight", f"legs={20 * side:.0f}")] if smoke else \
            [(55, "straight", f"legs={20 * side:.0f}"), (70, "straight", f"legs={20 * side:.0f}"),
             (65, "60 deg turn", f"legs={0.6 * side:.0f}/60/{0.6 * side:.0f}/60")]
        for tilt, path_label, legs in variants:
            out.append((f"{path.name[:18]} tilt {tilt}, {path_label}", base + f",tilt_deg={tilt},{legs},seed={tilt}"))
    return out


def tilted(img: np.ndarray, tilt_deg: float, fov_deg: float = 70.0) -> np.ndarray:
    """``img`` as a camera at the same place rotated ``tilt_deg`` towards its top sees it (exact for a
    planar scene); pixels beyond the photo get a smooth sky, brighter upwards."""
    h, w = img.shape[:2]
    f = (w / 2) / np.tan(np.radians(fov_deg) / 2)
    K = np.array([[f, 0, w / 2], [0, f, h / 2], [0, 0, 1.0]])
    a = np.radians(tilt_deg)
    R = np.array([[1, 0, 0], [0, np.cos(a), np.sin(a)], [0, -np.sin(a), np.cos(a)]])
    H = K @ R.T @ np.linalg.inv(K)  # new view's pixels -> photo pixels
    view = cv2.warpPerspective(img, H, (w, h), flags=cv2.INTER_AREA | cv2.WARP_INVERSE_MAP,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    inside = cv2.warpPerspective(np.full((h, w), 255, np.uint8), H, (w, h),
                                 flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP) > 0
    sky = np.linspace(235, 200, h)[:, None, None] * np.array([1.0, 0.95, 0.85])
    return np.where(inside[..., None], view, np.broadcast_to(sky, view.shape)).astype(np.uint8)


def ground_errors(H: list, flight: Flight) -> np.ndarray:
    """Per frame (NaN: not placed), the largest distance on the map between where its placement relative to
    frame 0 and the truth put six points of its nearest ground (the bottom quarter's corners and middles), in
    frame pixels there (the map's pixels per frame pixel at the bottom row's middle): an oblique frame's far
    rows and sky have no meaningful error, and frame 0's pixels stretch grazing ground without bound."""
    h, w = flight.cfg.height, flight.cfg.width
    pts = np.array([[x, y, 1.0] for x in (0, w / 2, w) for y in (0.75 * h, h)]).T
    near = np.array([[w / 2, h, 1.0], [w / 2 + 1, h, 1.0]]).T
    if H[0] is None:
        return np.full(len(H), np.nan)
    F0, inv0 = flight.frame_to_map(0), np.linalg.inv(H[0])
    out = []
    for k, Hk in enumerate(H):
        if Hk is None:
            out.append(np.nan)
            continue
        F = flight.frame_to_map(k)
        true, got, step = F @ pts, F0 @ inv0 @ Hk @ pts, F @ near
        px = np.linalg.norm(step[:2, 1] / step[2, 1] - step[:2, 0] / step[2, 0])
        out.append(float(np.linalg.norm(true[:2] / true[2] - got[:2] / got[2], axis=0).max() / px))
    return np.array(out)


def rows(smoke: bool, tmp: Path) -> list[str]:
    out = ["| flight | method | placed | NCC 1 apart (pairs) | ground error px median / max | why frames were not placed "
           "| s |", "|---|---|---|---|---|---|---|"]
    runs = [(label, spec, None) for label, spec in flights(smoke)]
    survey = DATA / "uav_brighton_beach" / "images"
    if survey.exists():
        files = sorted(survey.glob("*.JPG"))[: 4 if smoke else None]
        for tilt in (35,) if smoke else (35, 50):
            folder = tmp / f"brighton_{tilt}"
            folder.mkdir()
            for p in files:
                cv2.imwrite(str(folder / (p.stem + ".png")), tilted(cv2.imread(str(p), cv2.IMREAD_REDUCED_COLOR_4), tilt))
            runs.append((f"Brighton x{len(files)} tilted {tilt}", str(folder), None))
    for label, source, _ in runs:
        flight = None
        if source.startswith("synthetic:"):
            flight = Flight(*synthetic(source))
            grey = [cv2.cvtColor(f.image, cv2.COLOR_BGR2GRAY) for f in flight.frames()]
        else:
            grey = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in sorted(Path(source).glob("*.png"))]
        variants = [("flapstitch", [])]
        if flight is not None:
            focal = flight.cfg.width / 2 / np.tan(np.radians(flight.cfg.fov_deg) / 2)
            variants.append(("flapstitch + gyro", ["register.model=attitude", f"register.focal_px={focal:.4f}"]))
        results = []
        for method, sets in variants:
            t = time.perf_counter()
            H, why = stitch(source, sets)
            results.append((method, H, time.perf_counter() - t, why))
        t = time.perf_counter()
        results.append(("chained ORB + RANSAC", chain(orb, grey), time.perf_counter() - t, None))
        for method, H, secs, reasons in results:
            vals, skipped = agreement(H, grey, 1)
            m, pairs = mean_of(vals), len(vals)
            n_ok = sum(h is not None for h in H)
            text = "; ".join(f"{n}x {r}" for r, n in reasons.most_common(3)) if reasons else ""
            e = ground_errors(H, flight) if flight is not None else np.full(1, np.nan)
            err = f"{np.nanmedian(e):.2f} / {np.nanmax(e):.2f}" if np.isfinite(e).any() else "-"
            out.append(f"| {label} | {method} | {n_ok}/{len(H)} | {m:.3f} ({pairs}"
                       + (f", {skipped} left out" if skipped else "") + f") | {err} | {text} | {secs:.1f} |")
            print(out[-1], file=sys.stderr, flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--smoke", action="store_true", help="one short flight and four photos (that it runs)")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "oblique.md"))
    args = ap.parse_args()
    cv2.setNumThreads(1)
    t = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        table = rows(args.smoke, Path(tmp))
    lines = ["# Oblique flights: horizon, take-off climb, glinting lake", "", f"Machine: {machine()}", "",
             f"Run: `bench/oblique.py{' --smoke' if args.smoke else ''}`, {time.perf_counter() - t:.0f} s "
             "(wall times on a shared machine: 2 cores, other engineers' runs beside it).", "",
             "placed: frames with a placement; NCC: zero-mean NCC of the band-passed overlap of neighbours as "
             "their placements put them (1 = identical; pairs claiming < 15 % overlap left out); ground error: "
             "against the simulator's truth, the largest distance of six points of each frame's nearest ground "
             "(its bottom quarter) relative to frame 0, in frame pixels there (`ground_errors`); s: the "
             "pipeline's wall time (all stages), the baseline's compute time.", "", *table]
    report(lines, args.out)


if __name__ == "__main__":
    main()
