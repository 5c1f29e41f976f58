"""Capture and denoise throughput: frames per second of each source and each denoise method at 320x240 and
640x480 (one core). Prints a markdown table and writes bench/results/capture_denoise.md.

Usage: .venv/bin/python bench/capture_denoise.py [--frames N]
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from register import DATA, machine, report  # noqa: E402
from stages.capture import sources  # noqa: E402
from stages.denoise.core import METHODS, denoise, sharpness  # noqa: E402
from stages.imagemsg import from_array  # noqa: E402


def rate(it, n: int) -> float:
    t = time.perf_counter()
    k = 0
    for _ in it:
        k += 1
        if k >= n:
            break
    return k / (time.perf_counter() - t)


def source_rows(n: int, tmp: Path) -> list[str]:
    rows = ["| source | 320x240 fps | 640x480 fps |", "|---|---|---|"]
    clips = {}
    for size in ((320, 240), (640, 480)):
        w, h = size
        folder = tmp / f"png_{w}"
        folder.mkdir()
        video = tmp / f"clip_{w}.mjpeg"
        writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 25.0, (w, h))
        src = cv2.VideoCapture(str(DATA / "video" / "test3.mp4")) if (DATA / "video" / "test3.mp4").exists() else None
        for i in range(n):
            ok, img = src.read() if src is not None else (False, None)
            img = cv2.resize(img, size) if ok else np.random.default_rng(i).integers(0, 255, (h, w, 3), np.uint8)
            cv2.imwrite(str(folder / f"{i:05d}.png"), img)
            writer.write(img)
        writer.release()
        clips[size] = (folder, video)
    spec = {"image folder (PNG)": lambda s: sources.frames(str(clips[s][0]), 25.0),
            "video file (MJPEG)": lambda s: sources.frames(str(clips[s][1]), 25.0),
            "synthetic flight": lambda s: sources.frames(f"synthetic:frames={n},width={s[0]},height={s[1]}", 25.0)}
    for name, make in spec.items():
        cells = [f"{rate(make(size), n):.1f}" for size in ((320, 240), (640, 480))]
        rows.append(f"| {name} | " + " | ".join(cells) + " |")
    for enc in ("bgr8", "jpeg"):
        cells = []
        for size in ((320, 240), (640, 480)):
            img = cv2.resize(cv2.imread(str(next(clips[size][0].iterdir()))), size)
            cells.append(f"{rate((from_array(img, enc, 90) for _ in iter(int, 1)), n):.1f}")
        rows.append(f"| encode frame message as {enc} | " + " | ".join(cells) + " |")
    return rows


def denoise_rows(n: int) -> list[str]:
    rows = ["| denoise method | 320x240 fps | 640x480 fps | sharpness after (320x240) |", "|---|---|---|---|"]
    rng = np.random.default_rng(0)
    base = {}
    for size in ((320, 240), (640, 480)):
        w, h = size
        cap = cv2.VideoCapture(str(DATA / "video" / "test3.mp4"))
        ok, img = cap.read()
        img = cv2.resize(img, size) if ok else rng.integers(0, 255, (h, w, 3), np.uint8)
        base[size] = np.clip(img + rng.normal(0, 8, img.shape), 0, 255).astype(np.uint8)
    for method in METHODS:
        cells = []
        for size, img in base.items():
            k = max(3, n // (20 if method == "nlmeans" else 1))
            cells.append(f"{rate((denoise(img, method) for _ in iter(int, 1)), k):.1f}")
        rows.append(f"| {method} | " + " | ".join(cells) + f" | {sharpness(denoise(base[(320, 240)], method)):.0f} |")
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "capture_denoise.md"))
    a = ap.parse_args()
    cv2.setNumThreads(1)
    lines = ["# Capture and denoise throughput", "", f"Machine: {machine()}", "", "## Sources", ""]
    with tempfile.TemporaryDirectory() as tmp:
        lines += source_rows(a.frames, Path(tmp))
    lines += ["", "## Denoise (colour frames with sensor noise)", ""]
    lines += denoise_rows(a.frames)
    report(lines, a.out)


if __name__ == "__main__":
    main()
