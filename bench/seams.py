"""Seams of a survey mosaic at the photos' full resolution: how far apart two overlapping photos put the same
ground, along a flight line (consecutive photos of one line), farther apart on one line, and across lines.

``flapstitch stitch`` places every photo (transforms.jsonl, in the pixels it worked at); for each pair of photos
whose placements overlap by at least ``--min-overlap`` of a photo, photo j is warped into photo i's full-resolution
pixels by the two placements, SIFT keypoints (Lowe 2004; detected at ``--scale`` of full resolution: at full
resolution forest yields few matches that pass the ratio test) are matched between i and the warped j inside their
overlap (Lowe's ratio test, then only matches within ``--radius`` px of each other: farther ones are wrong
matches, not the seam), and the seam is the median distance of the matched points (pairs with fewer than
``--min-matches`` are not measured: forest at full resolution). A photo whose step from
the one before turns more than 60 degrees from its line's first step starts a new flight line. Prints
markdown and writes bench/results/seams.md.

Usage: .venv/bin/python bench/seams.py [--images DIR] [--from OUT] [--scale S] [--out FILE]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
DATA = Path(os.environ.get("FLAPSTITCH_DATA", ROOT.parent / "shared" / "data"))

from stages.register import features  # noqa: E402
from stages.register.core import overlap_fraction  # noqa: E402


def placements(out: Path, files: list[Path]) -> dict[int, np.ndarray]:
    """Per placed photo: its placement from full-resolution pixels to the mosaic's."""
    summary = json.loads((out / "summary.json").read_text())
    worked = summary.get("reports", {}).get("resolution")
    k = worked["width"] / worked["source_width"] if worked else 1.0
    full = np.diag([k, k, 1.0])  # full-resolution pixels -> the pixels the pipeline worked at
    names = {p.name: n for n, p in enumerate(files)}
    out_H = {}
    for line in (out / "transforms.jsonl").read_text().splitlines():
        r = json.loads(line)
        if r["H"] is not None and r["source"] in names:
            out_H[names[r["source"]]] = np.reshape(r["H"], (3, 3)) @ full
    return out_H


def flight_lines(H: dict[int, np.ndarray], shape: tuple[int, int]) -> dict[int, int]:
    """Each photo's flight line (0, 1, ...): a photo whose step from the one before turns more than 60 degrees
    from its line's direction (the line's first step) starts a new line."""
    h, w = shape
    order = sorted(H)
    c = {n: (H[n] @ np.array([w / 2, h / 2, 1.0]))[:2] / (H[n] @ np.array([w / 2, h / 2, 1.0]))[2] for n in order}
    line, out, heading = 0, {order[0]: 0}, None
    for a, b in zip(order, order[1:]):
        step = c[b] - c[a]
        if heading is None:
            heading = step
        elif float(step @ heading) < 0.5 * np.linalg.norm(step) * np.linalg.norm(heading):
            line, heading = line + 1, None
        out[b] = line
    return out


def seam(img_i: np.ndarray, img_j: np.ndarray, M: np.ndarray, radius: float) -> tuple[float, int]:
    """Median distance (px) between SIFT matches of grey ``img_i`` and grey ``img_j`` warped into i by ``M``
    (j pixels -> i pixels), inside their overlap; and the number of matches it is taken over."""
    h, w = img_i.shape
    warped = cv2.warpPerspective(img_j, M, (w, h), flags=cv2.INTER_LINEAR)
    valid = cv2.warpPerspective(np.full(img_j.shape, 255, np.uint8), M, (w, h), flags=cv2.INTER_NEAREST)
    valid = cv2.erode(valid, np.ones((15, 15), np.uint8)) > 0
    ys, xs = np.nonzero(valid)
    if not len(ys):
        return float("nan"), 0
    y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1  # the overlap's box: detect there only
    a = features.detect(img_i[y0:y1, x0:x1], valid[y0:y1, x0:x1], max_features=4000)
    b = features.detect(warped[y0:y1, x0:x1], valid[y0:y1, x0:x1], max_features=4000)
    src, dst = features.match(a, b)
    d = np.linalg.norm(src - dst, axis=1)
    d = d[d < radius]
    return (float(np.median(d)) if len(d) else float("nan")), int(len(d))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", help="the survey's photos (default: ../shared/data's Brighton survey)")
    ap.add_argument("--from", dest="from_", help="an earlier `flapstitch stitch` output folder of these photos")
    ap.add_argument("--scale", type=float, default=0.5,
                    help="detect keypoints at this fraction of full resolution (seams are given in full-resolution px)")
    ap.add_argument("--min-overlap", type=float, default=0.15)
    ap.add_argument("--radius", type=float, default=40.0, help="full-resolution px: farther matches are wrong")
    ap.add_argument("--min-matches", type=int, default=10, help="a pair with fewer matches is not measured")
    ap.add_argument("--limit", type=int, default=0, help="only the first N photos (a smoke run)")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "seams.md"))
    a = ap.parse_args()
    images = Path(a.images or DATA / "uav_brighton_beach" / "images")
    if not images.is_dir() and not a.images:
        print(f"| seams | (no survey photos at {images}) |")
        return
    if not images.is_dir():
        sys.exit(f"seams: {images} is not a folder of photos (pass --images DIR)")
    files = sorted(p for p in images.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))[: a.limit or None]
    with tempfile.TemporaryDirectory() as tmp:
        if a.from_:
            out = Path(a.from_)
        else:
            src = Path(tmp) / "photos"
            src.mkdir()
            for p in files:
                (src / p.name).symlink_to(p.resolve())
            out = Path(tmp) / "out"
            t = time.perf_counter()
            subprocess.run([sys.executable, "-m", "pipeline.cli", "stitch", str(src), "-o", str(out), "--record",
                            "off"], check=True, cwd=ROOT, capture_output=True)
            print(f"stitched {len(files)} photos in {time.perf_counter() - t:.1f} s", file=sys.stderr)
        H = placements(out, files)
    s = a.scale
    S = np.diag([s, s, 1.0])
    grey = {n: cv2.resize(cv2.imread(str(files[n]), cv2.IMREAD_GRAYSCALE), None, fx=s, fy=s,
                          interpolation=cv2.INTER_AREA) if s != 1 else cv2.imread(str(files[n]), cv2.IMREAD_GRAYSCALE)
            for n in H}
    shape = next(iter(grey.values())).shape
    lines = flight_lines({n: H[n] @ np.linalg.inv(S) for n in H}, shape)
    rows = []
    for i in sorted(H):
        for j in sorted(H):
            if j <= i:
                continue
            M = S @ np.linalg.inv(H[i]) @ H[j] @ np.linalg.inv(S)
            M = M / M[2, 2]
            if overlap_fraction(M, shape) < a.min_overlap:
                continue
            d, n = seam(grey[i], grey[j], M, a.radius * s)
            kind = "across" if lines[i] != lines[j] else ("along" if j == i + 1 else "same line")
            rows.append((i, j, kind, d / s, n))
            print(f"{files[i].name} {files[j].name} {kind}: {d / s:.2f} px ({n} matches)", file=sys.stderr)
    table = ["| photos | kind | seam px (full resolution) | matches |", "|---|---|---|---|"]
    table += [f"| {files[i].name} / {files[j].name} | {k} | {d:.2f} | {n} |" for i, j, k, d, n in rows]
    summary = ["| seams | pairs measured | median px | worst px | pairs with too few matches |", "|---|---|---|---|---|"]
    for kind in ("along", "same line", "across"):
        v = np.array([d for _, _, k, d, n in rows if k == kind and n >= a.min_matches])
        few = sum(1 for _, _, k, _, n in rows if k == kind and n < a.min_matches)
        if len(v) or few:
            summary.append(f"| {kind} | {len(v)} | {np.median(v) if len(v) else float('nan'):.2f} | "
                           f"{v.max() if len(v) else float('nan'):.2f} | {few} |")
    text = "\n".join(summary + [""] + table)
    print(text)
    head = (f"# Survey seams at full resolution (bench/seams.py)\n\n{len(H)} of {len(files)} photos placed "
            f"({images.name}); flight lines: {max(lines.values()) + 1}; measured at {s:g} of full resolution; "
            f"pairs overlapping >= {a.min_overlap:.0%}.\n\n")
    Path(a.out).write_text(head + text + "\n")


if __name__ == "__main__":
    main()
