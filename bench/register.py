"""Registration benchmark: every search x criterion against full search and the OpenCV baselines.

Prints markdown tables (and writes them to bench/results/register.md with the machine they ran on):
1. block matching with the classic conventions (16x16 blocks, p = 7, all blocks, no prediction): mean
   distinct search points per block and PSNR loss of motion compensation against full search, on real
   video (airplane01) and on a low-motion synthetic clip (the regime of the published comparisons);
2. the register stage's pair registration to a homography with each search x criterion: ms per pair at
   320x240 and 640x480 (one core) and median corner error against ground truth on a synthetic flapping
   flight, beside cv2.phaseCorrelate, cv2.findTransformECC (euclidean) and ORB + RANSAC homography.

Usage: .venv/bin/python bench/register.py [--pairs N] [--out FILE]
"""
from __future__ import annotations

import argparse
import datetime
import os
import platform
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from stages.capture.simulate import Flight, FlightConfig  # noqa: E402
from stages.denoise.core import denoise  # noqa: E402
from stages.register.blockmatch import CRITERIA, SEARCHES, block_motion, compensate, psnr  # noqa: E402
from stages.register.core import RegisterConfig, register_pair  # noqa: E402

DATA = Path(os.environ.get("FLAPSTITCH_DATA", ROOT.parent / "shared" / "data"))
PUBLISHED = {"full": "~207", "tss": "23.7 / 1.6", "ntss": "23.1 / 0.8", "4ss": "19.7 / 0.24",
             "diamond": "18.4 / 0.26", "arps": "10.0 / 0.35"}


def video_frames(path: Path, n: int) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(path))
    out = []
    while len(out) < n:
        ok, img = cap.read()
        if not ok:
            break
        out.append(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY))
    return out


def flight(n: int, size: tuple[int, int], **kw) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Grey frames (denoised as the pipeline does) and ground-truth frame->map homographies."""
    w, h = size
    cfg = FlightConfig(frames=n, width=w, height=h, altitude=300.0 * w / 320, seed=11, **kw)
    frames, gts = [], []
    for f in Flight(cfg).frames():
        frames.append(cv2.cvtColor(denoise(f.image, "gaussian", sigma=0.8), cv2.COLOR_BGR2GRAY))
        gts.append(f.H)
    return frames, gts


def corner_error(H: np.ndarray, G: np.ndarray, shape: tuple[int, int]) -> float:
    h, w = shape
    c = np.array([[0, 0, 1], [w, 0, 1], [w, h, 1], [0, h, 1]], float).T
    a, b = H @ c, G @ c
    return float(np.linalg.norm(a[:2] / a[2] - b[:2] / b[2], axis=0).max())


def block_table(clips: dict[str, list[np.ndarray]]) -> list[str]:
    rows = ["| search | criterion | " + " | ".join(f"{c}: points / PSNR loss dB" for c in clips) +
            " | published (points / loss) |", "|---|---|" + "---|" * (len(clips) + 1)]
    for crit in CRITERIA:
        full_psnr = {}
        for search in SEARCHES:
            cells = []
            for name, frames in clips.items():
                pts, ps = [], []
                for k in range(1, len(frames)):
                    m = block_motion(frames[k - 1], frames[k], criterion=crit, search=search)
                    pred, cov = compensate(frames[k - 1], m)
                    pts.append(m.points_per_block)
                    ps.append(psnr(pred, frames[k], cov))
                if search == "full":
                    full_psnr[name] = np.mean(ps)
                cells.append(f"{np.mean(pts):.1f} / {full_psnr[name] - np.mean(ps):.2f}")
            pub = PUBLISHED.get(search, "") if crit == "mad" else ""
            rows.append(f"| {search} | {crit} | " + " | ".join(cells) + f" | {pub} |")
    return rows


def timed(fn, pairs, repeat: int = 2) -> tuple[float, list]:
    """Median ms per pair (best of ``repeat`` passes) and the results of the last pass."""
    best, results = np.inf, []
    for _ in range(repeat):
        ts, results = [], []
        for ref, cur in pairs:
            t = time.perf_counter()
            results.append(fn(ref, cur))
            ts.append(time.perf_counter() - t)
        best = min(best, float(np.median(ts)) * 1000)
    return best, results


def errors(results: list[np.ndarray | None], truth: list[np.ndarray], shape) -> tuple[float, int]:
    e = [corner_error(H, G, shape) for H, G in zip(results, truth) if H is not None]
    return (float(np.median(e)) if e else float("nan")), sum(H is None for H in results)


def ours(search: str, crit: str):
    cfg = RegisterConfig(search=search, criterion=crit)

    def fn(ref, cur):
        r = register_pair(ref, cur, cfg, seed=1)
        return r.H if r.status == "ok" else None
    return fn


def phase(ref, cur):
    (dx, dy), _ = cv2.phaseCorrelate(cur.astype(np.float32), ref.astype(np.float32))
    return np.array([[1.0, 0, dx], [0, 1.0, dy], [0, 0, 1.0]])


def ecc(ref, cur):
    warp = np.eye(2, 3, dtype=np.float32)
    try:
        _, warp = cv2.findTransformECC(ref, cur, warp, cv2.MOTION_EUCLIDEAN,
                                       (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-5), None, 5)
    except cv2.error:
        return None
    W = np.vstack([warp, [0, 0, 1]]).astype(float)  # ref pixel -> cur pixel
    return np.linalg.inv(W)


_ORB = cv2.ORB_create(1000)
_BF = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True)


def orb(ref, cur):
    ka, da = _ORB.detectAndCompute(ref, None)
    kb, db = _ORB.detectAndCompute(cur, None)
    if da is None or db is None:
        return None
    m = _BF.match(db, da)
    if len(m) < 8:
        return None
    src = np.float32([kb[x.queryIdx].pt for x in m])
    dst = np.float32([ka[x.trainIdx].pt for x in m])
    H, _ = cv2.findHomography(src, dst, cv2.RANSAC, 3.0)
    return H


def pair_table(n: int) -> list[str]:
    cv2.setNumThreads(1)
    sizes = {"320x240": (320, 240), "640x480": (640, 480)}
    data = {}
    for label, size in sizes.items():
        frames, gts = flight(n + 1, size)
        pairs = list(zip(frames[:-1], frames[1:]))
        truth = [np.linalg.inv(gts[k - 1]) @ gts[k] for k in range(1, len(gts))]
        data[label] = (pairs, truth, frames[0].shape)
    rows = ["| method | " + " | ".join(f"{s} ms/pair | {s} corner err px (failed)" for s in sizes) + " |",
            "|---|" + "---|---|" * len(sizes)]
    methods = [(f"block matching {s}/{c}", ours(s, c)) for c in CRITERIA for s in SEARCHES]
    methods += [("cv2.phaseCorrelate (translation)", phase), ("cv2.findTransformECC (euclidean)", ecc),
                ("ORB + RANSAC homography", orb)]
    for name, fn in methods:
        cells = []
        for label in sizes:
            pairs, truth, shape = data[label]
            fn(*pairs[0])  # warm-up (numba cache load, OpenCV init)
            ms, res = timed(fn, pairs)
            med, failed = errors(res, truth, shape)
            cells += [f"{ms:.2f}", f"{med:.3f} ({failed})"]
        rows.append(f"| {name} | " + " | ".join(cells) + " |")
    return rows


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        cpu = next(line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo") if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return (f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, numpy {np.__version__}, "
            f"OpenCV {cv2.__version__}; {datetime.date.today().isoformat()}")


class StderrContext:
    """The context a stage core is given outside a pipeline: its log lines go to stderr."""

    def log(self, text: str) -> None:
        print(text, file=sys.stderr)


def report(lines: list[str], out: str) -> None:
    """Print a markdown report and write it to ``out`` (bench/results/...)."""
    text = "\n".join(lines) + "\n"
    print(text)
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    Path(out).write_text(text)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=40, help="frame pairs per clip (default 40)")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "register.md"))
    a = ap.parse_args()
    clips = {}
    if (DATA / "video" / "airplane01.mjpeg").exists():
        clips["airplane01"] = video_frames(DATA / "video" / "airplane01.mjpeg", a.pairs + 1)
    slow, _ = flight(a.pairs + 1, (320, 240), speed=20.0, roll_deg=0.3, pitch_deg=0.3, bob=0.002, exposure_s=0.002)
    clips["low-motion synthetic"] = slow
    lines = ["# Registration benchmark", "", f"Machine: {machine()}", "",
             f"## Block matching, classic conventions (16x16, p = 7, every block), {a.pairs} pairs per clip", ""]
    lines += block_table(clips)
    lines += ["", f"## Pair registration to a homography vs OpenCV baselines: synthetic flapping flight "
              f"(12 Hz wing beat, roll 3 deg, pitch 2 deg, blur, noise, vignetting, flicker), {a.pairs} pairs", "",
              "Corner error: largest distance of the four frame corners mapped by the estimate and by the "
              "ground truth (median over pairs; failed pairs are counted, not included).", ""]
    lines += pair_table(a.pairs)
    report(lines, a.out)


if __name__ == "__main__":
    main()
