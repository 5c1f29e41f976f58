"""Drift of simulated flights without the gyro: where it enters, what the registration's model selection
(``stages.register.core.SELECT``, GRIC) and mosaic.focal_px take out.

Runs capture -> denoise -> register -> fuse in process once per flight (cached under --cache), then the
mosaic stage in process (``pipeline.testing.run_stage``) with and without ``mosaic.focal_px`` (the keyframe
graph held to calibrated views of one plane), and prints markdown:
1. largest corner error against the simulator's truth (median over the flight / at its last frame) on
   300-frame calm flights (roll, pitch and bob 0, 1 ms exposure), seeds 1-4, with the model selection off
   (the default: every pair a homography) and on; also with the path's turns half a frame
   later: the simulator banks instantly at a turn, and the default path's turns start exactly at frames
   150 and 250, whose 1 ms exposures then straddle a 1.7 deg step (a double image);
2. the same on the 300-frame flapping flights (roll 3 deg, 4 ms exposure), seeds 1-4, without and with the
   gyro (register.model=attitude), and with mosaic.focal_px;
3. bench/accuracy.py's calm and flapping flights over the procedural and shared maps and (unseen, never
   tuned on) two panorama photos as maps, beside chained ECC (Euclidean) on the calm ones;
4. where the error enters (seed 1): keyframe edges, frames placed on their keyframe, keyframe placements,
   by degree of freedom, and what is left up to one homography.

Usage: .venv/bin/python bench/drift.py [--smoke] [--cache DIR] [--out FILE]
"""
from __future__ import annotations

import argparse
import hashlib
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

from accuracy import chain, corner_errors, flight_spec  # noqa: E402
from pipeline.testing import run_stage  # noqa: E402
from register import DATA, ecc, machine  # noqa: E402
from stages.register import core  # noqa: E402
from schemas import FusedFrame  # noqa: E402
from stages.capture.simulate import Flight  # noqa: E402
from stages.capture.sources import synthetic  # noqa: E402
from stages.capture.stage import CaptureStage  # noqa: E402
from stages.denoise.stage import DenoiseStage  # noqa: E402
from stages.fuse.stage import FuseStage  # noqa: E402
from stages.mosaic.stage import MosaicStage  # noqa: E402
from stages.register.stage import RegisterStage  # noqa: E402


class Kept(MosaicStage):
    """The mosaic stage, kept after its run (its graph and placements are what this benchmark reads)."""
    last: "Kept | None" = None

    def __init__(self, *a, **k) -> None:
        super().__init__(*a, **k)
        Kept.last = self


def fused(spec: str, register: dict, cache: Path) -> list[FusedFrame]:
    """The mosaic stage's input for a simulated flight (cached by spec and register parameters)."""
    key = f"{spec}|{sorted(register.items())}|{core.SELECT}"
    path = cache / (hashlib.sha1(key.encode()).hexdigest()[:16] + ".msgpack")
    if path.exists():
        return msgspec.msgpack.decode(path.read_bytes(), type=list[FusedFrame])
    frames = run_stage(CaptureStage, {"source": spec}).of("frame")
    den = run_stage(DenoiseStage, {}, [("frame", f) for f in frames])
    out = run_stage(FuseStage, {}, den + run_stage(RegisterStage, register, den)).of("frame")
    path.write_bytes(msgspec.msgpack.encode(out))
    return out


def corner_error(A: np.ndarray, B: np.ndarray, shape: tuple[int, int]) -> float:
    h, w = shape
    c = np.array([[0, 0, 1], [w, 0, 1], [w, h, 1], [0, h, 1]], float).T
    a, b = A @ c, B @ c
    return float(np.linalg.norm(a[:2] / a[2] - b[:2] / b[2], axis=0).max())


def mosaic(frames: list[FusedFrame], params: dict) -> tuple[Kept, float]:
    t = time.process_time()
    run_stage(Kept, dict(params, preview_every=0), [("frame", f) for f in frames])
    assert Kept.last is not None
    return Kept.last, time.process_time() - t


def errors(st: Kept, truth: list[np.ndarray], shape: tuple[int, int]) -> np.ndarray:
    return np.array([np.nan if st.placed.get(i) is None else corner_error(st.placed[i], g, shape)
                     for i, g in enumerate(truth)])


def cell(e: np.ndarray) -> str:
    lost = int(np.isnan(e).sum())
    return f"{np.nanmedian(e):.2f} / {e[-1]:.2f}" + (f" ({lost} failed)" if lost else "")


def flight(spec: str) -> tuple[Flight, list[np.ndarray], tuple[int, int]]:
    cfg, map_img = synthetic(spec)
    fl = Flight(cfg, map_img)
    G0 = np.linalg.inv(fl.frame_to_map(0))
    return fl, [G0 @ fl.frame_to_map(i) for i in range(cfg.frames)], (cfg.height, cfg.width)


CALM = ",roll_deg=0,pitch_deg=0,bob=0,exposure_s=0.001"
LATE_TURNS = ",legs=903/90/300/90/900"  # the default path's turns half a frame later (150 px/s at 25 fps)


def selected(select: str) -> None:
    core.SELECT = select


def calm_rows(frames: int, seeds: tuple[int, ...], cache: Path, smoke: bool) -> list[str]:
    rows = ["| path | register model selection | " + " | ".join(f"seed {s}: median / end px" for s in seeds)
            + " |", "|---" * (len(seeds) + 2) + "|"]
    paths = [("default (turns start at frames 150, 250)", ""), ("turns half a frame later", LATE_TURNS)]
    for path, extra in paths[:1] if smoke else paths:
        for label, select in (("off (the default: every pair a homography)", "off"), ("GRIC", "gric")):
            selected(select)
            cells = []
            for s in seeds:
                spec = f"synthetic:frames={frames},seed={s}" + CALM + extra
                fl, truth, shape = flight(spec)
                cells.append(cell(errors(mosaic(fused(spec, {}, cache), {})[0], truth, shape)))
                print(f"  calm {path} {label} seed {s}: {cells[-1]}", file=sys.stderr, flush=True)
            rows.append(f"| {path} | {label} | " + " | ".join(cells) + " |")
    selected("off")
    return rows


def seed_rows(frames: int, seeds: tuple[int, ...], cache: Path) -> list[str]:
    rows = ["| registration | mosaic | " + " | ".join(f"seed {s}: median / end px" for s in seeds)
            + " | mosaic CPU s (seed 1) |", "|---" * (len(seeds) + 3) + "|"]
    variants = [("homography (no gyro)", False, "off", "keyframe graph (the default)", False),
                ("homography (no gyro)", False, "gric", "+ GRIC model selection", False),
                ("homography (no gyro)", False, "off", "+ mosaic.focal_px", True),
                ("gyro rotation (register.model=attitude)", True, "off", "keyframe graph (the default)", False),
                ("gyro rotation (register.model=attitude)", True, "gric", "+ GRIC model selection", False)]
    for label, gyro, select, name, plane in variants:
        selected(select)
        cells, cpu = [], None
        for s in seeds:
            fl, truth, shape = flight(f"synthetic:frames={frames},seed={s}")
            f = round(float(fl.K[0, 0]), 4)
            reg = {"model": "attitude", "focal_px": f} if gyro else {}
            st, t = mosaic(fused(f"synthetic:frames={frames},seed={s}", reg, cache), {"focal_px": f} if plane else {})
            cpu = t if cpu is None else cpu
            cells.append(cell(errors(st, truth, shape)))
            print(f"  {label} {name} seed {s}: {cells[-1]}", file=sys.stderr, flush=True)
        rows.append(f"| {label} | {name} | " + " | ".join(cells) + f" | {cpu:.1f} |")
    selected("off")
    return rows


def map_rows(frames: int, cache: Path, smoke: bool) -> list[str]:
    maps = [("procedural", "")] + [(p.name, str(p)) for p in sorted((DATA / "maps").glob("*"))
                                   if p.suffix.lower() in (".png", ".tif", ".jpg")]
    maps += [(f"{name} (unseen)", str(DATA / "panorama" / name)) for name in ("boat1.jpg", "newspaper1.jpg")
             if (DATA / "panorama" / name).exists()]
    rows = ["| map | flight | default: median / end px | + GRIC model selection | + mosaic.focal_px "
            "| chained ECC |", "|---|---|---|---|---|---|"]
    for name, path in maps[:1] if smoke else maps:
        for kind in ("calm",) if smoke else ("calm", "flapping"):
            spec = flight_spec(path, frames, 1, kind == "calm")
            fl, truth, shape = flight(spec)
            cells = []
            for select, p in (("off", {}), ("gric", {}), ("off", {"focal_px": float(fl.K[0, 0])})):
                selected(select)
                cells.append(cell(errors(mosaic(fused(spec, {}, cache), p)[0], truth, shape)))
            grey = [cv2.cvtColor(f.image, cv2.COLOR_BGR2GRAY) for f in fl.frames()] if kind == "calm" else []
            cells.append(cell(corner_errors(chain(ecc, grey), truth, shape)) if grey else "")
            rows.append(f"| {name} | {kind} | " + " | ".join(cells) + " |")
            selected("off")
            print("  " + rows[-1], file=sys.stderr, flush=True)
    return rows


def dof(E: np.ndarray, shape: tuple[int, int]) -> tuple[float, float, float]:
    """An error homography (frame pixels -> frame pixels) as translation (px), scale (%) and the corner
    shift (px) of its perspective part, in the frame's centred pixels."""
    h, w = shape
    C = np.array([[1, 0, -w / 2], [0, 1, -h / 2], [0, 0, 1.0]])
    M = C @ (E / E[2, 2]) @ np.linalg.inv(C)
    P = np.eye(3)
    P[2, :2] = M[2, :2]
    return (float(np.hypot(M[0, 2], M[1, 2])), float((np.sqrt(abs(np.linalg.det(M[:2, :2]))) - 1) * 100),
            corner_error(np.linalg.inv(C) @ P @ C, np.eye(3), shape))


def spread(v: list[float]) -> str:
    return f"{np.median(v):.2f} / {np.max(v):.2f}" if v else "none"


def where_rows(frames: int, cache: Path) -> list[str]:
    """Seed 1 without the gyro: each error source's size, default and with mosaic.focal_px."""
    spec = f"synthetic:frames={frames},seed=1"
    fl, truth, shape = flight(spec)
    rows = ["| mosaic | keyframes | keyframe edges: corner px median / max | frames on their keyframe: median / max "
            "| keyframe placements: median / max px | their scale error at worst % | their perspective part at "
            "worst px | placements up to one homography: median / end px |", "|---|---|---|---|---|---|---|---|"]
    for name, select, p in (("default", "off", {}), ("+ GRIC model selection", "gric", {}),
                            ("+ mosaic.focal_px", "off", {"focal_px": float(fl.K[0, 0])})):
        selected(select)
        st, _ = mosaic(fused(spec, {}, cache), p)
        selected("off")
        g = st.graph
        assert g is not None
        edge_err = []
        for ed in g.edges:
            if ed.kind != "next":
                continue
            T = np.linalg.inv(truth[st.key_seq[ed.i]]) @ truth[st.key_seq[ed.j]]
            M, _ = cv2.findHomography(ed.p_j.astype(np.float64), ed.p_i.astype(np.float64), 0)
            edge_err.append(corner_error(M, T, shape))
        member = [corner_error(st.relative[s][1], np.linalg.inv(truth[st.key_seq[k]]) @ truth[s], shape)
                  for k, seqs in st.members.items() for s in seqs if s != st.key_seq[k]]
        key = [corner_error(g.H[k], truth[s], shape) for k, s in enumerate(st.key_seq)]
        parts = [dof(np.linalg.inv(truth[s]) @ g.H[k], shape) for k, s in enumerate(st.key_seq)]
        H = [st.placed[i] for i in range(len(truth))]
        corners = lambda M: cv2.perspectiveTransform(  # noqa: E731
            np.array([[[0, 0], [shape[1], 0], [shape[1], shape[0]], [0, shape[0]]]], np.float64), M)[0]
        fix, _ = cv2.findHomography(np.vstack([corners(a) for a in H]), np.vstack([corners(b) for b in truth]), 0)
        up = np.array([corner_error(fix @ a, b, shape) for a, b in zip(H, truth)])
        rows.append(f"| {name} | {len(key)} | {spread(edge_err)} | {spread(member)} | {spread(key)} | "
                    f"{max(abs(q[1]) for q in parts):.2f} | {max(q[2] for q in parts):.2f} | {cell(up)} |")
        print("  " + rows[-1], file=sys.stderr, flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--smoke", action="store_true", help="a 12-frame flight of each section (that the bench runs)")
    ap.add_argument("--cache", default="", help="a folder to keep the fused frames in between runs (default: none)")
    ap.add_argument("--out", default="", help="also write the tables to this file")
    ap.add_argument("--sections", default="calm,flapping,maps,where",
                    help="which tables, comma-separated (default: all four; the whole run is ~40 registrations of "
                         "300 frames)")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        cache = Path(a.cache or tmp)
        cache.mkdir(parents=True, exist_ok=True)
        run(a, cache)


def run(a: argparse.Namespace, cache: Path) -> None:
    cv2.setNumThreads(1)
    n = 12 if a.smoke else 300
    seeds = (1,) if a.smoke else (1, 2, 3, 4)
    want = set(a.sections.split(","))
    lines = [f"Machine: {machine()}"]
    if "calm" in want:
        lines += ["", "### 300-frame calm flights (roll, pitch, bob 0; 1 ms exposure)", "", *calm_rows(n, seeds, cache, a.smoke)]
    if "flapping" in want:
        lines += ["", "### 300-frame flapping flights (roll 3 deg, 4 ms exposure)", "", *seed_rows(n, seeds, cache)]
    if "maps" in want:
        lines += ["", "### bench/accuracy.py's flights (120 frames, seed 1)", "",
                  *map_rows(12 if a.smoke else 120, cache, a.smoke)]
    if "where" in want:
        lines += ["", "### Where the error enters (seed 1, no gyro)", "", *where_rows(n, cache)]
    print("\n".join(lines))
    if a.out:
        Path(a.out).write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
