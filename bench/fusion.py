"""Multi-focus fusion benchmark: which rule recovers the all-in-focus image, and what it costs.

Pairs are made from real 640x480 images of ../shared/data (survey photos, harbour, newspaper, orthophotos and
video frames): each pair is the image blurred (Gaussian, sigma 2, 2.5 or 3) inside a known mask and sharp
outside it, and the other way round (masks: vertical and horizontal halves, a diagonal, an ellipse, smooth
random blobs), so the original is the ground truth. Every rule is scored by Q^AB/F (Xydeas & Petrovic
2000), spatial frequency, and RMSE against the original; its cost is CPU milliseconds per 640x480 pair (one
thread). Rules: plain averaging; the naive max-absolute DWT (db2, 3 levels: approximation averaged, each
detail coefficient the larger in magnitude); Li, Manjunath & Mitra 1995's DWT rule (activity = largest
magnitude in a 3x3 window, binary choice, 3x3 majority as consistency verification) over wavelets and
levels; Burt & Kolczynski 1993's Laplacian-pyramid rule (salience = local energy, match measure 0.75:
select below, weighted average above); the project's wavelet fusion (``fuse.method=wavelet``: its default
decimated transform, and the stationary one) over wavelets, levels and match thresholds, also with one source
shifted by a fraction of a pixel (a misregistration); and region fusion (``fuse.method=region``) over its
settings. Wavelet and pyramid rules fuse the luminance and average the chroma, as ``stages.fuse.core.wavelet`` does. Finally the fuse stage is timed inside the
pipeline on test3.mp4 (640x480, every frame fused with its predecessor).

Prints markdown and writes it as the "Multi-focus fusion" section of bench/results/mosaic.md (the rest of
that file is bench/mosaic.py's).

Usage: .venv/bin/python bench/fusion.py [--no-pipeline] [--out FILE]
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
from typing import Callable

import cv2
import numpy as np
import pywt

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
DATA = Path(os.environ.get("FLAPSTITCH_DATA", ROOT.parent / "shared" / "data"))

from stages.fuse import core  # noqa: E402

W, H = 640, 480
SECTION = "## Multi-focus fusion (bench/fusion.py)"
Rule = Callable[[np.ndarray, np.ndarray], np.ndarray]


# ---- test pairs --------------------------------------------------------------------------------------

def fit(img: np.ndarray, crop: tuple[int, int, int, int] | None = None) -> np.ndarray:
    """``img`` (optionally cropped to x, y, w, h) scaled to cover 640x480 and centre-cropped to it."""
    if crop:
        x, y, cw, ch = crop
        img = img[y:y + ch, x:x + cw]
    h, w = img.shape[:2]
    s = max(W / w, H / h)
    img = cv2.resize(img, (max(W, round(w * s)), max(H, round(h * s))), interpolation=cv2.INTER_AREA)
    h, w = img.shape[:2]
    return img[(h - H) // 2:(h - H) // 2 + H, (w - W) // 2:(w - W) // 2 + W]


def video_frame(path: Path, index: int) -> np.ndarray:
    cap = cv2.VideoCapture(str(path))
    for _ in range(index + 1):
        ok, img = cap.read()
    assert ok, f"{path} has no frame {index}"
    return fit(img)


def sources() -> list[tuple[str, np.ndarray]]:
    """20 real 640x480 images (names say where each comes from)."""
    out = []
    survey = sorted((DATA / "uav_brighton_beach" / "images").glob("*.JPG"))
    for p in survey[0:18:3]:
        out.append((p.name, fit(cv2.imread(str(p)), (1000, 400, 1600, 1200))))
    for n in ("boat1", "boat3", "boat5"):
        out.append((n, fit(cv2.imread(str(DATA / "panorama" / f"{n}.jpg")), (900, 600, 1600, 1200))))
    for n in ("newspaper1", "newspaper3"):
        out.append((n, fit(cv2.imread(str(DATA / "panorama" / f"{n}.jpg")), (0, 200, 818, 614))))
    out.append(("vienna ortho", fit(cv2.imread(str(DATA / "maps" / "vienna_schoenbrunn_ortho_30cm_1667px.tif")),
                                    (400, 400, 800, 600))))
    out.append(("aukerman ortho", fit(cv2.imread(str(DATA / "maps" / "odm_aukerman_orthophoto_preview_1053x810.png")))))
    for i in (40, 200, 400, 600):
        out.append((f"test3.mp4#{i}", video_frame(DATA / "video" / "test3.mp4", i)))
    for clip, i in (("shake", 30), ("rotate", 100), ("airplane01", 150)):
        out.append((f"{clip}.mjpeg#{i}", video_frame(DATA / "video" / f"{clip}.mjpeg", i)))
    return out


def focus_mask(kind: int, seed: int) -> np.ndarray:
    """The region (bool 480x640) where the first image of a pair is sharp."""
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    if kind == 0:
        return xx < W / 2
    if kind == 1:
        return yy < 0.45 * H
    if kind == 2:
        return xx / W + yy / H < 1.0
    if kind == 3:
        return ((xx - W / 2) / (0.3 * W)) ** 2 + ((yy - H / 2) / (0.3 * H)) ** 2 < 1
    blobs = np.random.default_rng(seed).standard_normal((6, 8)).astype(np.float32)
    return cv2.resize(blobs, (W, H), interpolation=cv2.INTER_CUBIC) > 0


def multifocus_pair(img: np.ndarray, kind: int, sigma: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Complementary blur of ``img``: A sharp inside the mask, B sharp outside it."""
    m = focus_mask(kind, seed)[..., None]
    soft = cv2.GaussianBlur(img, (0, 0), sigma)
    return np.where(m, img, soft), np.where(m, soft, img)


def pairs() -> list[tuple[str, np.ndarray, np.ndarray, np.ndarray]]:
    """(name, truth, A, B) for every source: mask kind and blur cycle through the sources."""
    out = []
    for i, (name, img) in enumerate(sources()):
        a, b = multifocus_pair(img, i % 5, 2.0 + 0.5 * (i % 3), seed=i)
        out.append((name, img, a, b))
    return out


# ---- comparison rules --------------------------------------------------------------------------------

def on_luminance(a: np.ndarray, b: np.ndarray, fuse_y: Callable[[np.ndarray, np.ndarray], np.ndarray]) -> np.ndarray:
    ya, yb = (cv2.cvtColor(x.astype(np.float32), cv2.COLOR_BGR2YCrCb) for x in (a, b))
    f = (ya + yb) / 2
    f[..., 0] = fuse_y(ya[..., 0], yb[..., 0])[:H, :W]
    return np.clip(np.rint(cv2.cvtColor(f, cv2.COLOR_YCrCb2BGR)), 0, 255).astype(np.uint8)


def naive_dwt(a: np.ndarray, b: np.ndarray, wavelet: str = "db2", level: int = 3) -> np.ndarray:
    def fuse_y(x, y):
        cx, cy = pywt.wavedec2(x, wavelet, level=level), pywt.wavedec2(y, wavelet, level=level)
        out = [(cx[0] + cy[0]) / 2] + [tuple(np.where(np.abs(p) >= np.abs(q), p, q) for p, q in zip(dx, dy))
                                       for dx, dy in zip(cx[1:], cy[1:])]
        return pywt.waverec2(out, wavelet)
    return on_luminance(a, b, fuse_y)


def li_dwt(a: np.ndarray, b: np.ndarray, wavelet: str, level: int) -> np.ndarray:
    box = np.ones((3, 3), np.uint8)

    def fuse_y(x, y):
        cx, cy = pywt.wavedec2(x, wavelet, level=level), pywt.wavedec2(y, wavelet, level=level)
        out = [(cx[0] + cy[0]) / 2]
        for dx, dy in zip(cx[1:], cy[1:]):
            bands = []
            for p, q in zip(dx, dy):
                pick = cv2.dilate(np.abs(p).astype(np.float32), box) >= cv2.dilate(np.abs(q).astype(np.float32), box)
                pick = cv2.blur(pick.astype(np.float32), (3, 3)) > 0.5  # consistency verification
                bands.append(np.where(pick, p, q))
            out.append(tuple(bands))
        return pywt.waverec2(out, wavelet)
    return on_luminance(a, b, fuse_y)


def laplacian_pyramid(a: np.ndarray, b: np.ndarray, levels: int = 4, match: float = 0.75) -> np.ndarray:
    def fuse_y(x, y):
        gx, gy = [x], [y]
        for _ in range(levels):
            gx.append(cv2.pyrDown(gx[-1]))
            gy.append(cv2.pyrDown(gy[-1]))
        f = (gx[-1] + gy[-1]) / 2
        for i in range(levels - 1, -1, -1):
            size = gx[i].shape[::-1]
            lx, ly = gx[i] - cv2.pyrUp(gx[i + 1], dstsize=size), gy[i] - cv2.pyrUp(gy[i + 1], dstsize=size)
            ex, ey = cv2.blur(lx * lx, (3, 3)), cv2.blur(ly * ly, (3, 3))
            m = 2 * cv2.blur(lx * ly, (3, 3)) / np.maximum(ex + ey, 1e-9)
            w_min = 0.5 - 0.5 * (1 - m) / (1 - match)
            wx = np.where(m > match, np.where(ex >= ey, 1 - w_min, w_min), (ex >= ey).astype(np.float32))
            f = cv2.pyrUp(f, dstsize=size) + wx * lx + (1 - wx) * ly
        return f
    return on_luminance(a, b, fuse_y)


def project(method: str, **kw) -> Rule:
    def rule(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        m = np.ones(a.shape[:2], bool)
        return core.fuse([a, b], [m, m], method, [1.0, 1.0], **kw)
    return rule


CHOSEN = "region (fuse.method=region)"
HEADLINE: dict[str, Rule] = {
    "average": project("average"),
    "naive max-abs DWT (db2, 3 levels)": naive_dwt,
    "Li et al. DWT (sym4, 5 levels)": lambda a, b: li_dwt(a, b, "sym4", 5),
    "Laplacian pyramid, Burt & Kolczynski (4 levels)": laplacian_pyramid,
    "wavelet (fuse.method=wavelet: DWT db2, 4 levels, match 0.75)": project("wavelet"),
    "stationary wavelet (fuse.method=wavelet fuse.transform=swt fuse.wavelet=haar fuse.level=3 fuse.match=0)":
        project("wavelet", transform="swt", wavelet_name="haar", level=3, match=0.0),
    CHOSEN: project("region"),
}


# ---- measurement -------------------------------------------------------------------------------------

def score(rule: Rule, data: list) -> dict[str, np.ndarray]:
    q, sf, rmse, cpu = [], [], [], []
    for _, truth, a, b in data:
        t = time.thread_time()
        f = rule(a, b)
        cpu.append(time.thread_time() - t)
        q.append(core.qabf(a, b, f))
        sf.append(core.spatial_frequency(f))
        rmse.append(float(np.sqrt(np.mean((f.astype(np.float64) - truth) ** 2))))
    return {"q": np.array(q), "sf": np.array(sf), "rmse": np.array(rmse), "ms": 1000 * np.median(cpu)}


def summary_rows(results: dict[str, dict], truth: dict) -> list[str]:
    avg, naive = results["average"]["q"], results["naive max-abs DWT (db2, 3 levels)"]["q"]
    rows = ["| rule | mean Q^AB/F | min Q^AB/F | beats averaging | beats naive DWT | spatial frequency | "
            "RMSE vs original | CPU ms per 640x480 pair |", "|---|---|---|---|---|---|---|---|"]
    n = len(avg)
    for name, r in results.items():
        rows.append(f"| {name} | {r['q'].mean():.4f} | {r['q'].min():.4f} | {int((r['q'] > avg).sum())}/{n} | "
                    f"{int((r['q'] > naive).sum())}/{n} | {r['sf'].mean():.2f} | {r['rmse'].mean():.2f} | "
                    f"{r['ms']:.1f} |")
    rows.append(f"| (the all-in-focus original) | {truth['q'].mean():.4f} | {truth['q'].min():.4f} | | | "
                f"{truth['sf'].mean():.2f} | 0 | |")
    return rows


def per_pair_rows(names: list[str], results: dict[str, dict], truth: dict) -> list[str]:
    short = ["average", "naive DWT", "Li DWT", "Laplacian", "wavelet", "SWT", "region", "original"]
    rows = ["| pair | " + " | ".join(short) + " |", "|---" * (len(short) + 1) + "|"]
    cols = [r["q"] for r in results.values()] + [truth["q"]]
    for i, name in enumerate(names):
        rows.append(f"| {name} | " + " | ".join(f"{c[i]:.4f}" for c in cols) + " |")
    return rows


def sweep_rows(data: list) -> list[str]:
    rows = ["| rule | setting | mean Q^AB/F | min | RMSE | CPU ms |", "|---|---|---|---|---|---|"]
    for wavelet in ("haar", "db2", "sym4"):
        for level in (3, 4, 5):
            r = score(lambda a, b, w=wavelet, lv=level: li_dwt(a, b, w, lv), data)
            rows.append(f"| Li et al. DWT | {wavelet}, {level} levels | {r['q'].mean():.4f} | {r['q'].min():.4f} | "
                        f"{r['rmse'].mean():.2f} | {r['ms']:.1f} |")
            print(rows[-1], file=sys.stderr)
    for wavelet in ("haar", "db2", "sym4"):
        for level in (3, 4, 5):
            for match in (0.0, 0.75):
                r = score(project("wavelet", transform="dwt", wavelet_name=wavelet, level=level, match=match), data)
                rows.append(f"| fuse.method=wavelet (DWT) | {wavelet}, {level} levels, match {match:g} | "
                            f"{r['q'].mean():.4f} | {r['q'].min():.4f} | {r['rmse'].mean():.2f} | {r['ms']:.1f} |")
                print(rows[-1], file=sys.stderr)
    for levels in (3, 4, 5):
        r = score(lambda a, b, lv=levels: laplacian_pyramid(a, b, lv), data)
        rows.append(f"| Laplacian pyramid | {levels} levels | {r['q'].mean():.4f} | {r['q'].min():.4f} | "
                    f"{r['rmse'].mean():.2f} | {r['ms']:.1f} |")
    for activity, consistency, feather in ((3, 15, 1.0), (5, 1, 1.0), (5, 15, 0.0), (5, 15, 1.0), (5, 15, 3.0),
                                           (5, 31, 1.0), (9, 15, 1.0), (9, 31, 1.0), (15, 31, 1.0)):
        r = score(project("region", window=activity, consistency=consistency, feather=feather), data)
        rows.append(f"| region | activity {activity}, consistency {consistency}, feather {feather:g} | "
                    f"{r['q'].mean():.4f} | {r['q'].min():.4f} | {r['rmse'].mean():.2f} | {r['ms']:.1f} |")
        print(rows[-1], file=sys.stderr)
    return rows


def shifted_rows(data: list, shifts: tuple[float, ...] = (0.35, 0.7)) -> list[str]:
    """The headline rules when the second source is misregistered by a sub-pixel shift (x by ``shift``, y by
    half of it), as neighbouring video frames are: the rules that select coefficients may alias."""
    rows = ["| rule | shift px | mean Q^AB/F | min | beats averaging | beats naive DWT | RMSE vs original |",
            "|---|---|---|---|---|---|---|"]
    for shift in shifts:
        M = np.float32([[1, 0, shift], [0, 1, shift / 2]])
        moved = [(n, t, a, cv2.warpAffine(b, M, b.shape[1::-1], flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT))
                 for n, t, a, b in data]
        res = {name: score(rule, moved) for name, rule in HEADLINE.items() if not name.startswith("Li et al.")}
        avg, naive = res["average"]["q"], res["naive max-abs DWT (db2, 3 levels)"]["q"]
        for name, r in res.items():
            rows.append(f"| {name} | {shift:g} | {r['q'].mean():.4f} | {r['q'].min():.4f} | "
                        f"{int((r['q'] > avg).sum())}/{len(avg)} | {int((r['q'] > naive).sum())}/{len(avg)} | "
                        f"{r['rmse'].mean():.2f} |")
            print(rows[-1], file=sys.stderr)
    return rows


def stage_rows(frames: int = 60) -> list[str]:
    """The fuse stage's own work per frame (its ``process``: decode, warp of the neighbour, fusion, encode)
    on test3.mp4's first frames with their real registrations, in CPU ms of one thread: what the stage
    costs where it has a core to itself, whatever the load of the machine."""
    from schemas import Frame, Registration
    from stages.denoise.core import sharpness
    from stages.fuse.stage import FuseParams, FuseStage
    from stages.imagemsg import from_array
    from stages.register.core import RegisterConfig, register_pair

    class Quiet:
        def log(self, text: str) -> None:
            print(text, file=sys.stderr)

    cap, msgs, prev = cv2.VideoCapture(str(DATA / "video" / "test3.mp4")), [], None
    for seq in range(frames):
        ok, img = cap.read()
        grey = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        if prev is None:
            reg = Registration(seq=0, stamp_ns=0, reference_seq=-1, model="identity", H=list(np.eye(3).ravel()),
                               status="ok")
        else:
            r = register_pair(prev, grey, RegisterConfig(), seed=seq)
            reg = Registration(seq=seq, stamp_ns=seq, reference_seq=seq - 1, model="homography",
                               H=[float(v) for v in r.H.ravel()], status=r.status)
        msgs.append({"frame": Frame(stream="denoise", seq=seq, stamp_ns=seq, source=f"test3.mp4#{seq}",
                                    image=from_array(img), sharpness=sharpness(img)), "registration": reg})
        prev = grey
    rows = ["| fuse settings | frames fused | CPU ms per frame p50 | p95 | fps on one core (1000 / p50) |",
            "|---|---|---|---|---|"]
    for label, params in (("fuse.method=region", FuseParams(method="region")),
                          ("fuse.method=region fuse.sharper=0", FuseParams(method="region", sharper=0)),
                          ("fuse.method=average", FuseParams(method="average")),
                          ("fuse.method=wavelet", FuseParams(method="wavelet")),
                          ("fuse.method=wavelet fuse.transform=swt", FuseParams(method="wavelet", transform="swt"))):
        stage, cpu, fused = FuseStage(params, Quiet()), [], 0
        for seq, m in enumerate(msgs):
            t = time.thread_time()
            out = list(stage.process(seq, m))
            cpu.append(1000 * (time.thread_time() - t))
            fused += len(out[0][1].fused_with) > 1
        p50, p95 = np.percentile(cpu[1:], [50, 95])
        rows.append(f"| {label} | {fused} of {len(msgs)} | {p50:.1f} | {p95:.1f} | {1000 / p50:.0f} |")
        print(rows[-1], file=sys.stderr)
    return rows


def pipeline_rows(frames: int = 200) -> list[str]:
    """The fuse stage inside ``flapstitch stitch`` on test3.mp4's first ``frames`` (640x480), recording on."""
    clip = DATA / "video" / "test3.mp4"
    rows = ["| fuse settings | frames fused | fuse ms p50 | fuse ms p95 | fuse stage fps (1000 / p50) | "
            "pipeline fps | stream fps |", "|---|---|---|---|---|---|---|"]
    for sets in (["fuse.method=none"], ["fuse.method=region"], ["fuse.method=region", "fuse.sharper=0"],
                 ["fuse.method=wavelet"]):
        with tempfile.TemporaryDirectory() as tmp:
            cmd = [sys.executable, "-m", "pipeline.cli", "stitch", str(clip), "-o", tmp, "--force",
                   "--set", f"capture.max_frames={frames}"]
            for s in sets:
                cmd += ["--set", s]
            run = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
            if run.returncode != 0:
                rows.append(f"| {' '.join(sets)} | failed: {(run.stderr.strip().splitlines() or ['?'])[-1]} |")
                continue
            s = json.loads((Path(tmp) / "summary.json").read_text())
        f = s["stages"]["fuse/0"]
        rows.append(f"| {' '.join(sets)} | {f['counters'].get('fused', 0)} of {s['frames_in']} | {f['ms_p50']:.2f} | "
                    f"{f['ms_p95']:.2f} | {1000 / max(f['ms_p50'], 1e-3):.0f} | {s['fps']:.1f} | "
                    f"{s.get('stream_fps', 0):.1f} |")
        print(rows[-1], file=sys.stderr)
    return rows


def write_section(path: Path, lines: list[str]) -> None:
    """Replace (or append) this benchmark's section of ``path``."""
    text = path.read_text() if path.exists() else "# Mosaic and fusion benchmark\n"
    start = text.find(SECTION)
    if start >= 0:
        nxt = text.find("\n## ", start + len(SECTION))
        text = text[:start].rstrip("\n") + ("\n\n" + text[nxt + 1:] if nxt >= 0 else "")
    path.write_text(text.rstrip("\n") + "\n\n" + "\n".join(lines) + "\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--no-pipeline", action="store_true", help="skip the timing inside the pipeline")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "mosaic.md"))
    ap.add_argument("--smoke", action="store_true", help="that it runs: 2 pairs, no sweep, no pipeline")
    a = ap.parse_args()
    a.no_pipeline = a.no_pipeline or a.smoke
    if not (DATA / "video" / "test3.mp4").exists():
        sys.exit(f"bench/fusion.py needs the real images of {DATA}")
    cv2.setNumThreads(1)
    data = pairs()[:2] if a.smoke else pairs()
    truth = {"q": np.array([core.qabf(a, b, t) for _, t, a, b in data]),
             "sf": np.array([core.spatial_frequency(t) for _, t, _, _ in data])}
    results = {}
    for name, rule in HEADLINE.items():
        results[name] = score(rule, data)
        print(f"{name}: {results[name]['q'].mean():.4f}", file=sys.stderr)
    load = os.getloadavg()[0]
    lines = [SECTION, "",
             f"{len(data)} multi-focus pairs at 640x480 made from real images (complementary Gaussian blur, sigma "
             "2-3, in known masks: halves, diagonal, ellipse, random blobs), so the original is the ground truth. "
             f"CPU milliseconds (one thread; 1-minute load average {load:.1f} on 2 cores while measuring).", "",
             "### Every rule on every pair", ""]
    lines += summary_rows(results, truth)
    lines += ["", "### Q^AB/F per pair", ""]
    lines += per_pair_rows([d[0] for d in data], results, truth)
    lines += ["", "### Wavelet, level and window", ""]
    lines += [] if a.smoke else sweep_rows(data)
    lines += ["", "### One source misregistered by a fraction of a pixel", ""]
    lines += shifted_rows(data, (0.35,) if a.smoke else (0.35, 0.7))
    lines += ["", "### The fuse stage's work per 640x480 frame (test3.mp4, 60 frames, real registrations)", ""]
    lines += stage_rows(4 if a.smoke else 60)
    if not a.no_pipeline:
        lines += ["", "### Inside the pipeline (test3.mp4, its first 200 frames of 640x480, recording on)", "",
                  "`fuse.method=region` fuses a frame with its predecessor only when that one is sharper "
                  "(`fuse.sharper=1`); `fuse.sharper=0` fuses every frame (the worst case). Pipeline fps is "
                  f"the whole run's (other stages are the bottleneck). Load average {os.getloadavg()[0]:.1f}.", ""]
        lines += pipeline_rows()
    print("\n".join(lines))
    write_section(Path(a.out), lines)


if __name__ == "__main__":
    main()
