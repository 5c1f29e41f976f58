"""A real nadir survey: the 18 Brighton beach photos (4000x2250, three flight lines over forest, a park and
the shore) stitched into one mosaic, checked against ORB correspondences of every overlapping pair,
including the pairs across flight lines that only the keyframe graph's loop edges compare."""
from __future__ import annotations

import json

import cv2
import numpy as np

from conftest import DATA, need, run_cli

IMAGES = DATA / "uav_brighton_beach" / "images"


def pair_errors(images: list[np.ndarray], H: list[np.ndarray]) -> dict[tuple[int, int], float]:
    """Median distance (pixels of ``images``) between ORB matches of every overlapping pair and where the
    mosaic placements ``H`` (image pixels -> mosaic pixels) put them. ORB, not the SIFT the pipeline
    registers and closes loops with: the check does not share the method it checks."""
    orb = cv2.ORB_create(6000)
    kd = [orb.detectAndCompute(img, None) for img in images]
    matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
    out = {}
    for a in range(len(images)):
        for b in range(a + 1, len(images)):
            (ka, da), (kb, db) = kd[a], kd[b]
            good = [m for m, n in matcher.knnMatch(db, da, k=2) if m.distance < 0.75 * n.distance]
            if len(good) < 15:
                continue
            src = np.float32([kb[m.queryIdx].pt for m in good])
            dst = np.float32([ka[m.trainIdx].pt for m in good])
            _, inl = cv2.findHomography(src, dst, cv2.USAC_MAGSAC, 3.0)
            inl = inl.ravel() > 0
            if inl.sum() < 15:
                continue
            mapped = cv2.perspectiveTransform(src[inl][None], np.linalg.inv(H[a]) @ H[b])[0]
            out[(a, b)] = float(np.median(np.linalg.norm(mapped - dst[inl], axis=1)))
    return out


def test_brighton_beach_survey_gives_one_coherent_mosaic(tmp_path):
    need(IMAGES)
    r = run_cli("stitch", str(IMAGES), "-o", str(tmp_path), "--record", "off")
    assert r.returncode == 0, r.stderr
    recs = [json.loads(line) for line in (tmp_path / "transforms.jsonl").read_text().splitlines()]
    assert len(recs) == 18 and all(rec["status"] == "ok" for rec in recs), [rec["reason"] for rec in recs]
    paths = sorted(IMAGES.glob("*.JPG"))
    images = [cv2.imread(str(p), cv2.IMREAD_REDUCED_GRAYSCALE_4) for p in paths]
    summary = json.loads((tmp_path / "summary.json").read_text())
    worked = summary["reports"]["resolution"]  # capture halved the photos to capture.max_side (2048)
    assert (worked["source_width"], worked["width"], worked["height"]) == (4000, 2000, 1125), worked
    k = images[0].shape[1] / worked["width"]  # transforms are in the pixels capture worked at
    H = [np.reshape(rec["H"], (3, 3)) @ np.diag([1 / k, 1 / k, 1.0]) for rec in recs]
    full = images[0].shape[1] / 4000
    errs = {pair: e / full for pair, e in pair_errors(images, H).items()}  # full-resolution pixels
    along = [e for (a, b), e in errs.items() if b - a == 1]
    across = [e for (a, b), e in errs.items() if b - a > 2]
    # measured with the keyframe graph's loop edges: 4.7 px median along the lines and 4.9 px across them
    # (the end-of-run adjustment it replaced: 4.7 and 4.7); without loop edges 4.2 px and 33 px
    assert len(along) >= 15 and len(across) >= 30
    assert np.median(along) < 8 and np.median(across) < 10, (np.median(along), np.median(across))
    counters = summary["stages"]["mosaic/0"]["counters"]
    assert counters["keyframes"] == 18 and counters["loop_edges"] >= 15, counters
    mosaic = cv2.imread(str(tmp_path / "mosaic.png"))
    assert mosaic is not None and max(mosaic.shape[:2]) > 1500
