"""Fusion and mosaicking: the pure cores on real pixels with known overlaps, every method through stitch,
the pair-fusion command, and drift correction on a synthetic flight against ground truth."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import pywt

from conftest import DATA, SAMPLE, need, run_cli
from stages.capture.simulate import Flight, FlightConfig
from stages.denoise import core as denoise
from stages.fuse import core as fusion
from stages.mosaic import blend
from stages.mosaic.canvas import TiledCanvas


@pytest.fixture(scope="module")
def colour_frame() -> np.ndarray:
    cap = cv2.VideoCapture(str(SAMPLE))
    for _ in range(40):
        ok, img = cap.read()
    assert ok
    return img


def complementary_blur(img: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two views of one real frame, each blurred on a different half (the multi-focus fusion setting)."""
    w = img.shape[1]
    soft = cv2.GaussianBlur(img, (0, 0), 2.5)
    a, b = img.copy(), img.copy()
    a[:, : w // 2] = soft[:, : w // 2]
    b[:, w // 2:] = soft[:, w // 2:]
    return a, b


def test_wavelet_fusion_recovers_clarity_better_than_averaging(colour_frame):
    a, b = complementary_blur(colour_frame)
    masks = [np.ones(a.shape[:2], bool)] * 2
    wav = fusion.fuse([a, b], masks, "wavelet", [1.0, 1.0])
    avg = fusion.fuse([a, b], masks, "average", [1.0, 1.0])
    err = lambda f: np.abs(f.astype(float) - colour_frame.astype(float)).mean()  # noqa: E731
    assert err(wav) < 0.75 * err(avg)
    assert fusion.qabf(a, b, wav) > fusion.qabf(a, b, avg)
    assert fusion.spatial_frequency(wav) > fusion.spatial_frequency(avg)
    assert fusion.fuse([a, b], masks, "none") is a


def naive_dwt(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The baseline to beat: db2, 3 levels, approximation averaged, each detail the larger in magnitude."""
    ya, yb = (cv2.cvtColor(x.astype(np.float32), cv2.COLOR_BGR2YCrCb) for x in (a, b))
    ca, cb = pywt.wavedec2(ya[..., 0], "db2", level=3), pywt.wavedec2(yb[..., 0], "db2", level=3)
    coefs = [(ca[0] + cb[0]) / 2] + [tuple(np.where(np.abs(p) >= np.abs(q), p, q) for p, q in zip(da, db))
                                     for da, db in zip(ca[1:], cb[1:])]
    f = (ya + yb) / 2
    f[..., 0] = pywt.waverec2(coefs, "db2")[:a.shape[0], :a.shape[1]]
    return np.clip(np.rint(cv2.cvtColor(f, cv2.COLOR_YCrCb2BGR)), 0, 255).astype(np.uint8)


def test_region_fusion_beats_averaging_and_the_naive_dwt_on_real_multifocus_pairs(colour_frame):
    """Complementary blur at known masks of two real images (the sample's 320x240 frame, a 640x480 crop of
    a harbour photo): region fusion must score a higher Q^AB/F than both baselines on each, and come closer
    to the all-in-focus original."""
    harbour = cv2.imread(str(need(DATA / "panorama" / "boat1.jpg")))[600:1080, 900:1540]
    yy, xx = np.mgrid[0:480, 0:640]
    ellipse = ((xx - 320) / 190.0) ** 2 + ((yy - 240) / 140.0) ** 2 < 1
    soft = cv2.GaussianBlur(harbour, (0, 0), 2.5)
    pairs = [(colour_frame, *complementary_blur(colour_frame)),
             (harbour, np.where(ellipse[..., None], harbour, soft), np.where(ellipse[..., None], soft, harbour))]
    for truth, a, b in pairs:
        masks = [np.ones(a.shape[:2], bool)] * 2
        region = fusion.fuse([a, b], masks, "region", [1.0, 1.0])
        average = fusion.fuse([a, b], masks, "average", [1.0, 1.0])
        naive = naive_dwt(a, b)
        q = {name: fusion.qabf(a, b, f) for name, f in (("region", region), ("average", average), ("naive", naive))}
        assert q["region"] > q["naive"] > q["average"], q
        assert q["region"] >= 0.70, q
        err = lambda f: np.abs(f.astype(float) - truth.astype(float)).mean()  # noqa: E731
        assert err(region) < 0.5 * err(naive), (err(region), err(naive))


def test_fusion_never_invents_content_outside_a_neighbour(colour_frame):
    a, b = complementary_blur(colour_frame)
    mask_b = np.zeros(a.shape[:2], bool)
    mask_b[:, :100] = True  # b only valid on the left
    for method in ("average", "region", "wavelet"):
        out = fusion.fuse([a, b], [np.ones_like(mask_b), mask_b], method, [1.0, 1.0])
        assert np.abs(out[:, 160:].astype(int) - a[:, 160:].astype(int)).max() <= 2


def test_quality_measures_behave():
    rng = np.random.default_rng(0)
    flat = np.full((64, 64), 128, np.uint8)
    busy = rng.integers(0, 255, (64, 64)).astype(np.uint8)
    assert fusion.entropy(flat) == 0 and fusion.entropy(busy) > 7
    assert fusion.spatial_frequency(flat) == 0 < fusion.spatial_frequency(busy)
    assert fusion.qabf(busy, busy, busy) > 0.95


@pytest.mark.parametrize("method", blend.METHODS)
def test_blends_of_two_crops_with_a_known_overlap_reproduce_the_image(colour_frame, method):
    """Two crops of one real frame pasted at their true offsets: inside the overlap every blend must give
    the original pixels back (the content agrees), and the union must be covered."""
    left, right = colour_frame[:, :200], colour_frame[:, 120:]
    canvas = TiledCanvas(3, tile=64)
    for img, dx in ((left, 0), (right, 120)):
        H = np.array([[1.0, 0, dx], [0, 1.0, 0], [0, 0, 1.0]])
        w = blend.weight_map(img.shape[:2], method)
        x0, y0, patch, wpatch = canvas.warp(img, w, H)
        if method == "multiband":
            base, wb = canvas.read((x0, y0, x0 + wpatch.shape[1], y0 + wpatch.shape[0]))
            painted, inside = wb > 0, wpatch > 0
            mask = np.where(inside, np.where(painted, wpatch / np.maximum(wpatch + wb, 1e-6), 1.0), 0.0)
            top = patch.astype(np.float32)
            base = np.where(painted[..., None], base, top)
            out = blend.multiband(base, np.where(inside[..., None], top, base), mask.astype(np.float32))
            canvas.write(x0, y0, out, np.maximum(wb, wpatch), inside)
        else:
            if method == "contrast":
                base, wb = canvas.read((x0, y0, x0 + wpatch.shape[1], y0 + wpatch.shape[0]))
                patch = patch.astype(np.float32) * blend.gain(patch, base, (wpatch > 0) & (wb > 0))
            canvas.add(x0, y0, patch, wpatch, overwrite=method == "overwrite")
    out = canvas.render()
    assert out.shape == colour_frame.shape
    inner = (slice(2, -2), slice(2, -2))
    diff = np.abs(out[inner].astype(int) - colour_frame[inner].astype(int))
    assert diff.mean() < 1.5 and np.percentile(diff, 99) <= 6, (method, diff.mean())


def test_gain_compensation_finds_a_known_exposure_change(colour_frame):
    darker = (colour_frame.astype(np.float32) * 0.8)
    g = blend.gain(darker, colour_frame.astype(np.float32), np.ones(colour_frame.shape[:2], bool))
    assert np.allclose(g, 1 / 0.8, atol=0.02)


def test_feather_and_hat_weights_fall_off_towards_the_border():
    for method in ("feather", "hat"):
        w = blend.weight_map((60, 80), method)
        assert w[30, 40] >= 0.95 * w.max() and w[0, 0] < 0.05 * w.max() and (w > 0).all()
    with pytest.raises(ValueError, match="methods are"):
        blend.weight_map((4, 4), "poisson")


def test_canvas_grows_in_every_direction_without_touching_old_tiles(colour_frame):
    canvas = TiledCanvas(3, tile=64)
    ones = np.ones(colour_frame.shape[:2], np.float32)
    for dx, dy in ((0, 0), (-500, 0), (0, -400), (700, 300)):
        H = np.array([[1.0, 0, dx], [0, 1.0, dy], [0, 0, 1.0]])
        canvas.add(*canvas.warp(colour_frame, ones, H))
    assert canvas.box == (-500, -400, 700 + 320, 300 + 240)
    assert canvas.tiles() < 4 * 6 * 5  # only tiles under frames exist
    img, _ = canvas.read((0, 0, 320, 240))
    assert np.abs(img - colour_frame).max() < 1e-3


def test_a_flight_down_the_map_gives_a_preview_bounded_in_height(colour_frame):
    """A straight flight down the map makes a canvas 30 times higher than wide: the thumbnail bounds its
    long side (it bounded the width only, so a 10,000-frame flight's preview broke the schema's 8192 px)."""
    from pipeline.testing import run_stage
    from schemas import FusedFrame, MosaicPreview, Registration, decode, encode
    from stages.imagemsg import from_array
    from stages.mosaic.stage import MosaicStage
    canvas = TiledCanvas(3, tile=64)
    ones = np.ones(colour_frame.shape[:2], np.float32)
    for i in range(60):
        canvas.add(*canvas.warp(colour_frame, ones, np.array([[1.0, 0, 0], [0, 1.0, 120.0 * i], [0, 0, 1.0]])))
    thumb, scale = canvas.thumbnail(100)
    assert max(thumb.shape[:2]) <= 200 and scale <= 1 / 32
    image = from_array(colour_frame)
    frames = [("frame", FusedFrame(seq=i, stamp_ns=i, source=f"f{i}", status="ok", image=image, registration=
               Registration(seq=i, stamp_ns=i, reference_seq=i - 1, model="homography", status="ok",
                            H=[1.0, 0, 0, 0, 1.0, 0.0 if i == 0 else -120.0, 0, 0, 1.0]))) for i in range(40)]
    out = run_stage(MosaicStage, {"refine": "none", "frame": "first", "preview_every": 39, "preview_width": 64},
                    frames)
    assert out.counters["placed"] == 40
    preview = out.of("preview")[-1]
    assert preview.image.width <= 64 and preview.image.height <= 128
    assert decode(encode(preview), MosaicPreview) == preview


def test_frozen_tiles_render_the_same_hold_less_and_thaw_on_a_revisit(colour_frame):
    w = blend.weight_map(colour_frame.shape[:2], "feather")
    path = [np.array([[1.0, 0, 37.0 * i], [0, 1.0, 11.0 * i], [0, 0, 1.0]]) for i in range(30)]
    plain, frozen = TiledCanvas(3, tile=64), TiledCanvas(3, tile=64, freeze_after=5)
    for H in path:
        for c in (plain, frozen):
            c.add(*c.warp(colour_frame, w, H))
    assert len(frozen.frozen) > 20 and frozen.tiles() == plain.tiles()
    assert frozen.memory_bytes() < 0.4 * plain.memory_bytes()
    assert np.array_equal(frozen.render(), plain.render())  # lossless for what was painted
    thumb, scale = frozen.thumbnail(200)
    assert scale < 1 and thumb.shape[1] <= 400 and abs(thumb.shape[1] - plain.render().shape[1] * scale) <= 1
    for c in (plain, frozen):  # fly back over the start: the frozen tiles there thaw
        c.add(*c.warp(colour_frame, w, path[0]))
    assert (0, 0) in frozen.acc
    diff = np.abs(frozen.render().astype(int) - plain.render().astype(int))
    assert diff.max() <= 1  # thawed tiles carry their 8-bit pixels: at most one grey level off


FUSIONS = {"average": ["fuse.method=average"], "wavelet": ["fuse.method=wavelet", "fuse.window=2"],
           "region": ["fuse.method=region", "fuse.sharper=0", "fuse.window=2"]}
BLENDS = [m for m in blend.METHODS if m != "feather"]  # the default: every other stitch runs it


def _combos() -> list:
    """Every denoise method, fusion and blend at least once, one of each to a run."""
    fusions = list(FUSIONS.items())
    n = max(len(denoise.METHODS), len(fusions), len(BLENDS))
    out = []
    for i in range(n):
        d, b = denoise.METHODS[i % len(denoise.METHODS)], BLENDS[i % len(BLENDS)]
        name, sets = fusions[i] if i < len(fusions) else ("nofuse", [])
        out.append(pytest.param(d, sets, b, id=f"{d}-{name}-{b}"))
    return out


def test_the_combinations_cover_every_fusion():
    assert set(FUSIONS) == set(fusion.METHODS) - {"none"}


@pytest.mark.parametrize("denoise_method,fusion_sets,blend_name", _combos())
def test_every_denoise_fusion_and_blend_runs_in_stitch(tmp_path, denoise_method, fusion_sets, blend_name):
    """Each denoise method, fusion and blend once, three to a run (a run is mostly its processes starting)."""
    out = tmp_path / "run"
    args = ["stitch", str(SAMPLE), "-o", str(out), "--record", "off", "--set", "capture.max_frames=12",
            "--set", f"denoise.method={denoise_method}", "--set", f"mosaic.blend={blend_name}"]
    for s in fusion_sets:
        args += ["--set", s]
    r = run_cli(*args)
    assert r.returncode == 0, r.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames_placed"] == 12
    if fusion_sets:
        assert summary["stages"]["fuse/0"]["counters"].get("fused", 0) >= 10


def test_fuse_command_fuses_a_registered_pair(tmp_path, colour_frame):
    y0, x0, h, w = 10, 4, 220, 300
    a, _ = complementary_blur(colour_frame[y0:y0 + h, x0:x0 + w])
    _, b = complementary_blur(colour_frame[y0 - 3:y0 - 3 + h, x0 + 6:x0 + 6 + w])  # b(x) = a(x + (6, -3))
    cv2.imwrite(str(tmp_path / "a.png"), a)
    cv2.imwrite(str(tmp_path / "b.png"), b)
    r = run_cli("fuse", str(tmp_path / "a.png"), str(tmp_path / "b.png"), "-o", str(tmp_path / "f.png"),
                "--set", "fuse.method=wavelet")
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout)
    H = np.reshape(report["H"], (3, 3))
    # b's pixels map 6 right, 3 up into a; matching sharp blocks against blurred ones costs accuracy
    assert abs(H[0, 2] - 6) < 1.0 and abs(H[1, 2] + 3) < 1.0
    assert abs(H[0, 0] - 1) < 0.02 and abs(H[1, 1] - 1) < 0.02
    assert report["fused"]["qabf"] > report["average"]["qabf"]
    assert cv2.imread(str(tmp_path / "f.png")).shape == a.shape


def global_errors(out, flight: Flight) -> np.ndarray:
    recs = [json.loads(line) for line in (out / "transforms.jsonl").read_text().splitlines()]
    c = np.array([[0, 0, 1], [320, 0, 1], [320, 240, 1], [0, 240, 1]], float).T
    H0, G0 = np.reshape(recs[0]["H"], (3, 3)), flight.frame_to_map(0)
    errs = []
    for rec in recs:
        a = np.linalg.inv(H0) @ np.reshape(rec["H"], (3, 3))
        b = np.linalg.inv(G0) @ flight.frame_to_map(rec["seq"])
        pa, pb = a @ c, b @ c
        errs.append(np.linalg.norm(pa[:2] / pa[2] - pb[:2] / pb[2], axis=0).max())
    return np.array(errs)


def test_drift_correction_keeps_a_300_frame_flight_within_the_target(tmp_path):
    """The issue's target: at most 1 px median and 3 px at the end of a 300-frame flapping flight, with the
    gyro's rotation (register.model=attitude) and keyframe refinement; chaining the same pairs drifts more."""
    spec = "synthetic:frames=300,seed=1"
    flight = Flight(FlightConfig(frames=300, seed=1))
    gyro = ["--set", "register.model=attitude", "--set", f"register.focal_px={flight.K[0, 0]:.4f}"]
    runs = {}
    for refine in ("none", "keyframe"):
        out = tmp_path / refine
        r = run_cli("stitch", spec, "-o", str(out), "--record", "off", *gyro, "--set", f"mosaic.refine={refine}")
        assert r.returncode == 0, r.stderr
        runs[refine] = global_errors(out, flight)
    chained, refined = runs["none"], runs["keyframe"]
    # measured here: refined 0.23 px median, 0.32 px at the end; chained 3.8 px and 7.8 px
    assert np.median(refined) < 1.0 and refined[-1] < 3.0, (np.median(refined), refined[-1])
    assert refined[-1] < chained[-1] and np.median(refined) < np.median(chained)


def test_photometric_refinement_holds_a_blurred_flapping_flight_the_blocks_lose(tmp_path):
    """Without the gyro, a flapping flight blurred along a new direction each frame (3 deg roll, 8 ms
    exposures): the frames refined photometrically against their keyframe (mosaic.refine_fit=ecc, the default)
    stay within the issue's 3 px median and 10 px at the end, where block refinement drifts off."""
    spec = "synthetic:frames=120,seed=1,altitude=672,speed=288,legs=672/90/672/90,roll_deg=3,exposure_s=0.008"
    flight = Flight(FlightConfig(frames=120, seed=1, altitude=672, speed=288, legs="672/90/672/90", roll_deg=3,
                                 exposure_s=0.008))
    runs = {}
    for fit in ("ecc", "blocks"):
        out = tmp_path / fit
        r = run_cli("stitch", spec, "-o", str(out), "--record", "off", "--set", f"mosaic.refine_fit={fit}")
        assert r.returncode == 0, r.stderr
        runs[fit] = global_errors(out, flight)
        assert len(runs[fit]) == 120
    ecc, blocks = runs["ecc"], runs["blocks"]
    # measured here: ecc 2.2 px median, 7.2 at the end; blocks 8.6 and 11.5
    assert np.median(ecc) < 3.0 and ecc[-1] < 10.0, (np.median(ecc), ecc[-1])
    assert np.median(ecc) < 0.5 * np.median(blocks), (np.median(ecc), np.median(blocks))


def residual_to_similarity(A: list[np.ndarray], B: list[np.ndarray]) -> float:
    """Median corner distance between ``A`` and ``B`` after the best scale + translation applied to ``B``."""
    c = np.array([[0, 0, 1], [320, 0, 1], [320, 240, 1], [0, 240, 1]], float).T
    pa = np.vstack([(a @ c)[:2].T / (a @ c)[2][:, None] for a in A])
    pb = np.vstack([(b @ c)[:2].T / (b @ c)[2][:, None] for b in B])
    M = np.zeros((2 * len(pb), 3))  # unknowns: scale, tx, ty
    M[0::2, 0], M[0::2, 1], M[1::2, 0], M[1::2, 2] = pb[:, 0], 1, pb[:, 1], 1
    sol = np.linalg.lstsq(M, pa.ravel(), rcond=None)[0]
    return float(np.median(np.linalg.norm((M @ sol - pa.ravel()).reshape(-1, 2), axis=1)))


def test_with_the_gyro_the_mosaic_is_a_level_map_not_frame_0s_view(tmp_path):
    """mosaic.frame=level (the default with register.model=attitude) renders the ground as a level camera
    with the world's heading would see it: every placement in mosaic.png is the truth's placement in frame 0's
    level view up to one scale and shift. mosaic.frame=first keeps frame 0's tilted, turned view."""
    from stages.capture.simulate import quaternion
    from stages.register.core import rectifier
    flight = Flight(FlightConfig(frames=40, seed=2))
    P_true = rectifier(quaternion(flight.pose(0.0)[1]), flight.K[0, 0], (240, 320))
    level_truth = [P_true @ np.linalg.inv(flight.frame_to_map(0)) @ flight.frame_to_map(i) for i in range(40)]
    gyro = ["--set", "register.model=attitude", "--set", f"register.focal_px={flight.K[0, 0]:.4f}"]
    residual = {}
    for frame in ("level", "first"):
        out = tmp_path / frame
        r = run_cli("stitch", "synthetic:frames=40,seed=2", "-o", str(out), "--record", "off", *gyro,
                    "--set", f"mosaic.frame={frame}")
        assert r.returncode == 0, r.stderr
        H = [np.reshape(json.loads(line)["H"], (3, 3)) for line in (out / "transforms.jsonl").read_text().splitlines()]
        residual[frame] = residual_to_similarity(H, level_truth)
    # measured: level 0.05 px, first 203 px (frame 0 banks and pitches with the wing beat)
    assert residual["level"] < 1.0 and residual["first"] > 3 * residual["level"], residual
