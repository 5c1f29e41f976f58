"""Pairwise registration by block matching: textured blocks, a coarse-to-fine search, sub-pixel block
vectors, and a robust global model, with checks that refuse a confident wrong answer.

After the block-matching stitching method for micro flapping-wing robots (block motion vectors, then a
global Euclidean transform), extended with the models up to a homography.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, field, replace
from typing import Callable, Literal

import cv2
import numpy as np

from stages.geometry import frame_corners, intrinsics, local_scale
from stages.register import features, globalmotion, horizon
from stages.register.blockmatch import block_motion, global_shift


Search = Literal["full", "tss", "ntss", "4ss", "diamond", "hexagon", "arps", "hierarchical"]
Criterion = Literal["sad", "mad", "mse", "ncc"]
Model = Literal["translation", "euclidean", "similarity", "affine", "homography"]


@dataclass(frozen=True)
class RegisterConfig:
    """The registration's options and their defaults, defined here once: the register stage's parameters
    are these fields (but the judge's thresholds, ``JUDGE``) with these types and defaults."""

    search: Search = "diamond"
    criterion: Criterion = "sad"
    block: int = 16
    range: int = 7
    model: Model = "homography"
    threshold: float = 1.0
    iterations: int = 200
    texture: float = 4.0
    min_blocks: int = 8
    min_inlier_ratio: float = 0.35
    min_overlap: float = 0.15
    coarse_range: int = 6
    work_width: int = 480
    max_blocks: int = 128
    normalise: bool = True
    features: bool = True
    # photometric agreement of the band-passed overlap (``overlap_ncc``; measured on every real clip in
    # ../shared/data: right placements 0.85-0.96 on video, 0.09-0.7 on a forest survey, random wrong ones
    # < 0.16): at least ``min_ncc``, or at least ``min_ncc_peak`` and no clear photometric peak elsewhere
    min_ncc: float = 0.3
    min_ncc_peak: float = 0.04
    max_area: float = 4.0           # area change bound either way (x1/4 .. x4: 2x zoom in or out)
    max_anisotropy: float = 1.6     # ratio of the singular values of the Jacobian at the frame centre
    max_perspective: float = 3.0    # ratio of the largest to the smallest area change over the frame


# the core's own thresholds, not stage parameters (a parameter is part of the RANSAC seed: adding one would
# change every recorded result)
JUDGE = ("min_ncc", "min_ncc_peak", "max_area", "max_anisotropy", "max_perspective")


# "gric": a homography's fit gives way to the simplest model its blocks cannot tell from it
# (``globalmotion.select``). Off by default: on calm flights it takes the median corner error from 2.3-11 px to
# 0.25-0.5 px (300 frames) but the error after a turn grows more than without it (bench/results/mosaic.md,
# 2026-12-18), and airplane01's neighbours 30 apart agree 0.739 instead of 0.750. bench/drift.py switches it.
SELECT = "off"


# why a pair failed, in words a counter can carry (``rejected_<kind>``)
KINDS = ("size", "texture", "ambiguous", "mirror", "scale", "shear", "perspective", "overlap", "photometric")


@dataclass(frozen=True)
class PairResult:
    """``H`` maps pixels of the current frame into the reference frame (full-resolution pixels)."""

    H: np.ndarray
    status: str
    reason: str = ""
    inliers: int = 0
    blocks: int = 0
    residual: float = 0.0
    confidence: float = 0.0
    search_points: float = 0.0
    method: str = "blocks"          # or "features": the blocks disagreed, the SIFT fit was used
    kind: str = ""                  # for a failed pair, one of KINDS
    ncc: float = 0.0                # photometric agreement of the placed overlap (see ``overlap_ncc``)


def block_std(img: np.ndarray, block: int) -> np.ndarray:
    """Grey-level standard deviation of each ``block`` x ``block`` block (rows x cols)."""
    rows, cols = img.shape[0] // block, img.shape[1] // block
    a = img[: rows * block, : cols * block].astype(np.float32)
    mean = cv2.resize(a, (cols, rows), interpolation=cv2.INTER_AREA)  # exact block means (whole blocks)
    sq = cv2.resize(a * a, (cols, rows), interpolation=cv2.INTER_AREA)
    return np.sqrt(np.maximum(sq - mean * mean, 0.0))


def textured_blocks(img: np.ndarray, block: int, min_std: float) -> np.ndarray:
    """Blocks whose grey-level standard deviation reaches ``min_std`` (flat blocks match anywhere)."""
    return block_std(img, block) >= min_std


def select_blocks(std: np.ndarray, min_std: float, max_blocks: int) -> np.ndarray:
    """Textured blocks, thinned to at most ``max_blocks`` while staying spread over the frame: first a
    checkerboard, then the most textured. A homography needs tens of good vectors, not hundreds."""
    mask = std >= min_std
    if max_blocks and mask.sum() > max_blocks:
        rr, cc = np.indices(std.shape)
        thinned = mask & ((rr + cc) % 2 == 0)
        mask = thinned if thinned.sum() >= max_blocks else mask
        if mask.sum() > max_blocks:
            order = np.argsort(-np.where(mask, std, -1.0), axis=None, kind="stable")[:max_blocks]
            mask = np.zeros_like(mask)
            mask.flat[order] = True
    return mask


def _level(img: np.ndarray, factor: int, band_pass: bool = False) -> np.ndarray:
    """A mean-pyramid level (area average); ``band_pass`` removes the shading below ~8 pixels of that
    level, so vignetting and exposure flicker, identical in both frames, cannot pull matches to zero."""
    small = cv2.resize(img, (img.shape[1] // factor, img.shape[0] // factor), interpolation=cv2.INTER_AREA)
    if not band_pass:
        return small
    f = small.astype(np.float32)
    return np.clip(f - cv2.GaussianBlur(f, (0, 0), 4.0) + 128.0, 0, 255).astype(np.uint8)


def _phase_translation(ref: np.ndarray, cur: np.ndarray) -> tuple[np.ndarray, float]:
    """(dy, dx) of ``cur`` in ``ref`` by phase correlation at 1/2 scale (Kuglin & Hines 1975), and its peak
    response (near 0 when there is no clear single translation)."""
    r, c = _level(ref, 2).astype(np.float32), _level(cur, 2).astype(np.float32)
    window = cv2.createHanningWindow(r.shape[::-1], cv2.CV_32F)
    (dx, dy), response = cv2.phaseCorrelate(c, r, window)
    return np.array([dy, dx]) * 2.0, float(response)


def _quarter_fit(r4: np.ndarray, c4: np.ndarray, guess: np.ndarray, min_std: float, seed: int,
                 search_range: int = 4) -> tuple[float, np.ndarray]:
    """Block vectors at 1/4 scale around ``guess`` (full-scale dy, dx) fitted by a similarity: (fraction
    of the blocks that agree, cur -> ref at 1/4 scale); a translation by the median vector where no
    similarity holds."""
    mask = textured_blocks(c4, 8, min_std / 2)
    if mask.sum() < 3:
        return 0.0, np.array([[1.0, 0, guess[1] / 4], [0, 1.0, guess[0] / 4], [0, 0, 1.0]])
    m = block_motion(r4, c4, block=8, search_range=search_range, criterion="sad", search="full", mask=mask,
                     prediction=np.rint(guess / 4))
    ok = m.evaluated
    v = m.vectors[ok]
    med = np.median(v, axis=0)
    H = np.array([[1.0, 0, med[1]], [0, 1.0, med[0]], [0, 0, 1.0]])
    if len(v) < 6:
        return 0.0, H
    rr, cc = np.nonzero(ok)
    src = np.column_stack([cc * 8 + 3.5, rr * 8 + 3.5])
    fit = globalmotion.ransac("similarity", src, src + v[:, ::-1], threshold=1.0, iterations=64, seed=seed)
    if fit is None:
        return 0.0, H
    agree = float(fit.inliers.mean())
    return agree, (fit.H if agree >= 0.35 else H)


def coarse_motion(ref: np.ndarray, cur: np.ndarray, search_range: int, min_std: float, seed: int,
                  prior: np.ndarray | None = None) -> np.ndarray:
    """Coarse motion (3x3, cur -> ref pixels at full scale) of a pair, for motion well beyond the fine
    search range (the wing beat throws the view by tens of pixels between frames).

    Translation hypotheses come from full-search block matching on a 1/8 mean-pyramid level
    (``search_range`` there, 8x that at full scale), from phase correlation, and from ``prior``; each is
    refined by block vectors at 1/4 scale fitted with a similarity (zoom and roll), and the one most blocks
    agree with wins. It predicts each full-scale block's displacement for the fine search."""
    h, w = cur.shape
    base = np.zeros(2) if prior is None else np.asarray(prior, float)
    hypotheses = [base] + ([base] if prior is not None else [])
    r8, c8 = _level(ref, 8, True), _level(cur, 8, True)
    mask = textured_blocks(c8, 8, min_std / 2)
    if mask.sum() >= 3:
        m = block_motion(r8, c8, block=8, search_range=search_range, criterion="sad", search="full", mask=mask,
                         prediction=np.rint(base / 8))
        if m.evaluated.any():
            hypotheses[0] = np.median(m.vectors[m.evaluated], axis=0) * 8
    r4, c4 = _level(ref, 4, True), _level(cur, 4, True)
    best_n, best_H = -1.0, np.eye(3)
    for i, guess in enumerate(hypotheses):  # a given prior may be rough (rotation, scale): search wider
        n, H4 = _quarter_fit(r4, c4, guess, min_std, seed, 8 if prior is not None and i == 1 else 4)
        if n > best_n:
            best_n, best_H = n, H4
    if best_n < 0.6:  # no clear consensus yet: ask phase correlation for a second opinion
        t_pc, response = _phase_translation(ref, cur)
        if response > 0.05 and all(np.abs(t_pc - g).max() > 4.0 for g in hypotheses):
            n, H4 = _quarter_fit(r4, c4, t_pc, min_std, seed)
            if n > best_n:
                best_n, best_H = n, H4
    S = np.diag([r4.shape[1] / w, r4.shape[0] / h, 1.0])
    return np.linalg.inv(S) @ best_H @ S


def global_motion_search(ref: np.ndarray, cur: np.ndarray, angles: np.ndarray) -> tuple[np.ndarray, float]:
    """Exhaustive rotation x translation search of the whole frame at 1/8 scale (each rotation of ``cur``
    about its centre, then :func:`global_shift`), refined at 1/4 scale: (H cur -> ref at full scale, NCC)."""
    h, w = cur.shape
    best = (-2.0, 0.0, 0, 0)
    r8, c8 = _level(ref, 8), _level(cur, 8)
    centre8 = (c8.shape[1] / 2, c8.shape[0] / 2)
    for a in angles:
        rot = cv2.warpAffine(c8, cv2.getRotationMatrix2D(centre8, float(a), 1.0), c8.shape[::-1],
                             flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        dy, dx, score = global_shift(r8, rot)
        if score > best[0]:
            best = (score, float(a), dy, dx)
    score, angle, dy, dx = best
    M = cv2.getRotationMatrix2D((w / 2, h / 2), angle, 1.0)  # rotate cur about its centre, then shift
    M[:, 2] += (dx * w / c8.shape[1], dy * h / c8.shape[0])
    return np.vstack([M, [0, 0, 1]]), score


def block_predictions(H: np.ndarray, shape: tuple[int, int], block: int) -> np.ndarray:
    """Integer (dy, dx) that ``H`` predicts for each block centre (rows x cols x 2)."""
    rows, cols = shape[0] // block, shape[1] // block
    rr, cc = np.indices((rows, cols))
    centres = np.column_stack([cc.ravel() * block + (block - 1) / 2.0, rr.ravel() * block + (block - 1) / 2.0])
    d = globalmotion.apply(H, centres) - centres
    return np.rint(d[:, ::-1]).reshape(rows, cols, 2)


def overlap_fraction(H: np.ndarray, shape: tuple[int, int], top: float = 0.0) -> float:
    """Fraction of the current frame's area (its ground part: rows from ``top`` down) that lands inside the
    reference frame under ``H``."""
    h, w = shape
    frame = np.array([[0, 0], [w, 0], [w, h], [0, h]], np.float32)
    ground = np.array([[0, top], [w, top], [w, h], [0, h]], float)
    warped = globalmotion.apply(H, ground).astype(np.float32)
    area, _ = cv2.intersectConvexConvex(warped, frame)
    return float(area) / float(w * (h - top))


def jacobian_dets(H: np.ndarray, shape: tuple[int, int], top: float = 0.0) -> np.ndarray:
    """Local area change of ``H`` (det of its Jacobian) at the four corners and the centre of a frame's
    ground part (rows from ``top`` down: above it an oblique view shows sky, ``horizon.ground_top``);
    negative or infinite where the map folds the frame over or sends part of it beyond the horizon."""
    h, w = shape
    pts = np.array([[0, top], [w, top], [w, h], [0, h], [w / 2, (top + h) / 2]], float)
    den = pts @ H[2, :2] + H[2, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(den > 0, np.linalg.det(H) / den ** 3, -np.inf)


def plausible(H: np.ndarray, shape: tuple[int, int], cfg: RegisterConfig, top: float = 0.0) -> tuple[str, str]:
    """("", "") if ``H`` is a plausible frame-to-frame motion of a frame of ``shape``, else (kind, why):
    orientation kept everywhere over the frame (a mirror or a fold is never a camera motion), the area
    change within ``max_area`` either way, the Jacobian at the centre no more anisotropic than
    ``max_anisotropy`` (shear), and the area change varying over the frame by at most ``max_perspective``;
    all over the frame's ground part (rows from ``top`` down)."""
    if not np.isfinite(H).all():
        return "mirror", "transform is not finite"
    dets = jacobian_dets(H, shape, top)
    if not (dets > 0).all():
        return "mirror", "transform mirrors or folds the frame (orientation not preserved)"
    area = float(dets[4])
    if not 1 / cfg.max_area <= area <= cfg.max_area:
        return "scale", f"implausible scale change (area x{area:.2f}, limit x{cfg.max_area:g} either way)"
    h, w = shape
    c = np.array([w / 2, (top + h) / 2])
    eps = 1.0
    J = np.column_stack([globalmotion.apply(H, (c + d)[None])[0] - globalmotion.apply(H, (c - d)[None])[0]
                         for d in (np.array([eps, 0]), np.array([0, eps]))]) / (2 * eps)
    sv = np.linalg.svd(J, compute_uv=False)
    if sv[0] > cfg.max_anisotropy * sv[1]:
        return "shear", f"implausible shear (axes stretched {sv[0] / sv[1]:.2f}:1, limit {cfg.max_anisotropy:g})"
    spread = float(dets[:4].max() / dets[:4].min())
    if spread > cfg.max_perspective:
        return "perspective", f"implausible perspective change (area varies {spread:.1f}x over the frame, " \
                              f"limit {cfg.max_perspective:g})"
    return "", ""


def placement_problem(H: np.ndarray, shape: tuple[int, int], max_perspective: float = 8.0, top: float = 0.0) -> str:
    """Empty if ``H`` (a frame's pixels -> a map's pixels, e.g. a mosaic placement chained from many pairs)
    is a placement a flat map can show, else why not: a map cannot hold a mirrored or folded frame, nor one
    whose area varies more than ``max_perspective`` times across it (a rotating camera looking past the
    map plane: after a wide pan the chained perspective grows without bound); over the frame's ground part
    (rows from ``top`` down)."""
    if not np.isfinite(H).all():
        return "placement is not finite"
    dets = jacobian_dets(H, shape, top)
    if not (dets > 0).all():
        return "placement mirrors or folds the frame (it looks beyond the map's plane)"
    spread = float(dets.max() / dets.min())
    if spread > max_perspective:
        return f"placement is degenerate: the frame's area varies {spread:.1f}x across it " \
               f"(limit {max_perspective:g}; the view turned too far from the map's plane)"
    return ""


def held_top(H: np.ndarray, shape: tuple[int, int], max_perspective: float = 8.0, top: float = 0.0,
             min_rows: float = 0.25) -> float:
    """The first row from which a map can hold placement ``H`` of a frame (rows from ``top`` down, its
    ground): an oblique view's far ground is stretched without bound as it nears the horizon, so the rows
    where :func:`placement_problem` holds are kept, from the bottom (the nearest ground) up, in steps of
    1/24 of the frame; ``top`` itself when the whole ground part is held, and -1 when less than
    ``min_rows`` of the frame would be or when the stretch runs across the frame rather than up it."""
    h = shape[0]
    if not placement_problem(H, shape, max_perspective, top):
        return top
    if abs(H[2, 0]) * shape[1] >= abs(H[2, 1]) * h:
        return -1.0  # the stretch runs across the columns (a pan), not up towards a horizon: no rows hold it
    step = h / 24
    y = top + step
    while y <= h * (1 - min_rows):
        if not placement_problem(H, shape, max_perspective, y):
            return y
        y += step
    return -1.0


def corner_step(H_from: np.ndarray, H_to: np.ndarray, shape: tuple[int, int]) -> float:
    """How far a frame moved between two placements (its pixels -> a map's): the largest distance of its
    corners under ``H_to`` from where ``H_from`` puts them, in the pixels of the frame placed by ``H_from``
    (so the map's own scale does not count)."""
    corners = frame_corners(shape)
    M = np.linalg.solve(H_from, H_to)
    return float(np.linalg.norm(globalmotion.apply(M, corners) - corners, axis=1).max())


def motion_problem(H: np.ndarray, recent: list[np.ndarray], shape: tuple[int, int], *, factor: float = 4.0,
                   floor: float = 0.2, history: int = 3) -> str:
    """Empty if placement ``H`` of a frame continues the flight so far, else why not. ``recent`` are the
    last placements, oldest first (the last is the frame placed just before). A camera has inertia, and a
    wing beat or a hand shakes it within bounds, so its step (``corner_step`` from the last placement)
    grows smoothly; a step over ``factor`` times the largest of the recent ones *and* over ``floor`` of the
    frame's diagonal is a pair that looked right but is not (repeated texture, a glitched frame). Judged
    once ``history`` steps are known; lenient on purpose (survey photos turn between flight lines, a
    zoom starts from rest): on the clips of ../shared/data no placed frame comes near it."""
    if len(recent) < history + 1:
        return ""
    steps = [corner_step(a, b, shape) for a, b in zip(recent[:-1], recent[1:])]
    step = corner_step(recent[-1], H, shape)
    limit = max(factor * max(steps), floor * float(np.hypot(*shape)))
    if step <= limit:
        return ""
    return f"implausible jump: the corners moved {step:.0f} px from the frame before, the flight so far at " \
           f"most {max(steps):.0f} px (limit {limit:.0f} px)"


def overlap_ncc(ref: np.ndarray, cur: np.ndarray, H: np.ndarray, ref_valid: np.ndarray | None = None,
                width: int = 240, shift: int = 0) -> tuple[float, float]:
    """Photometric agreement of a placement: zero-mean normalised cross-correlation of ``ref`` and ``cur``
    warped by ``H`` (cur -> ref pixels) over their common part, at most ``width`` pixels wide; and, with
    ``shift``, its contrast: how far it exceeds the best NCC of the same overlap moved by ``shift`` pixels (of
    that width) in each of eight directions (a right placement agrees better than its surroundings; a wrong
    one agrees no better than anywhere else). Meant for band-passed frames (``normalise_pair``), where
    shading cannot make two different views agree."""
    f = min(1.0, width / ref.shape[1])
    size = (max(1, round(ref.shape[1] * f)), max(1, round(ref.shape[0] * f)))
    F = np.diag([size[0] / ref.shape[1], size[1] / ref.shape[0], 1.0])
    r = cv2.resize(ref, size, interpolation=cv2.INTER_AREA).astype(np.float32)
    c = cv2.resize(cur, size, interpolation=cv2.INTER_AREA).astype(np.float32)
    Hf = F @ H @ np.linalg.inv(F)
    warped = cv2.warpPerspective(c, Hf, size, flags=cv2.INTER_LINEAR)
    cover = cv2.warpPerspective(np.ones(c.shape, np.uint8), Hf, size, flags=cv2.INTER_NEAREST)
    cover = cv2.erode(cover, np.ones((5, 5), np.uint8), borderValue=0) > 0
    valid = np.ones(cover.shape, bool) if ref_valid is None else \
        cv2.resize(ref_valid.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0
    h, w = r.shape

    def ncc(dy: int, dx: int) -> float:
        """NCC of ``warped`` against ``ref`` moved by (dy, dx), where both hold image."""
        src = (slice(max(0, -dy), h - max(0, dy)), slice(max(0, -dx), w - max(0, dx)))
        dst = (slice(max(0, dy), h + min(0, dy)), slice(max(0, dx), w + min(0, dx)))
        keep = cover[src] & valid[dst]
        n = int(keep.sum())
        if n < 64:
            return 0.0
        a, b = r[dst][keep], warped[src][keep]
        a = a - a.mean(dtype=np.float64)
        b = b - b.mean(dtype=np.float64)
        den = float(np.sqrt((a * a).sum() * (b * b).sum()))  # not np.dot: BLAS threads, summation order
        return float((a * b).sum()) / den if den > 0 else 0.0

    centre = ncc(0, 0)
    if not shift:
        return centre, 0.0
    around = max(ncc(dy, dx) for dy in (-shift, 0, shift) for dx in (-shift, 0, shift) if dy or dx)
    return centre, centre - around


def min_side(cfg: RegisterConfig) -> int:
    """The smallest frame side (working-resolution pixels) the configuration can register: the 1/8 pyramid
    level of the coarse search needs 8-pixel blocks, and the frame ``min_blocks`` blocks."""
    return max(64, cfg.block * int(np.ceil(np.sqrt(cfg.min_blocks))))


def _block_vectors(ref: np.ndarray, cur: np.ndarray, cfg: RegisterConfig, guess: np.ndarray,
                   valid: np.ndarray | None = None):
    """Sub-pixel block vectors of the textured blocks of ``cur``: (src, dst, points per block, textured)."""
    b = cfg.block
    mask = select_blocks(block_std(cur, b) if valid is None else np.where(valid, block_std(cur, b), 0.0),
                         cfg.texture, cfg.max_blocks)
    motion = block_motion(ref, cur, block=b, search_range=cfg.range, criterion=cfg.criterion,
                          search=cfg.search, mask=mask, prediction=np.rint(guess), subpixel=True)
    ok = motion.evaluated & (motion.curvature > 0)
    rr, cc = np.nonzero(ok)
    src = np.column_stack([cc * b + (b - 1) / 2.0, rr * b + (b - 1) / 2.0])
    dst = src + motion.vectors[rr, cc][:, ::-1]
    return src, dst, motion.points_per_block, int(mask.sum())


def _covered_blocks(H: np.ndarray, shape: tuple[int, int], block: int) -> np.ndarray:
    """Blocks of ``cur`` warped by ``H`` that lie wholly inside the warped frame (no black border)."""
    h, w = shape
    cover = cv2.warpPerspective(np.ones((h, w), np.uint8), H, (w, h), flags=cv2.INTER_NEAREST)
    rows, cols = h // block, w // block
    return cover[: rows * block, : cols * block].reshape(rows, block, cols, block).min(axis=(1, 3)) > 0


def _detail(img: np.ndarray, scale: int = 16) -> np.ndarray:
    """``img`` (float32) less its shading slower than ``scale`` pixels (an area-average pyramid level,
    upsampled): one frame's half of :func:`normalise_pair`."""
    f = img.astype(np.float32)
    low = cv2.resize(cv2.resize(f, (max(1, f.shape[1] // scale), max(1, f.shape[0] // scale)),
                                interpolation=cv2.INTER_AREA), f.shape[::-1], interpolation=cv2.INTER_LINEAR)
    return f - low


def _banded(ref_detail: np.ndarray, cur_detail: np.ndarray, ref_spread: float | None = None,
            cur_spread: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The two details (``_detail``; their ``std`` if known) with ``cur``'s contrast scaled to ``ref``'s,
    as uint8 around 128."""
    ref_spread = float(ref_detail.std()) if ref_spread is None else ref_spread
    cur_spread = float(cur_detail.std()) if cur_spread is None else cur_spread
    gain = ref_spread / max(cur_spread, 1e-6)
    return (np.clip(ref_detail * 2.0 + 128.0, 0, 255).astype(np.uint8),
            np.clip((cur_detail * gain) * 2.0 + 128.0, 0, 255).astype(np.uint8))


def normalise_pair(ref: np.ndarray, cur: np.ndarray, scale: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """Remove what differs photometrically between two frames but is not motion: shading slower than
    ``scale`` pixels (vignetting, uneven light; the low-pass is an area-average pyramid level, upsampled)
    is subtracted, and ``cur``'s contrast is scaled to ``ref``'s (exposure flicker). Both come back as
    uint8 around 128."""
    return _banded(_detail(ref, scale), _detail(cur, scale))


@dataclass(frozen=True, eq=False)
class Prepared:
    """A grey frame's share of :func:`register_pair` that does not depend on the other frame: the frame at
    the working scale, the first row of its ground (``horizon.ground_top``) and its detail (``_detail``)
    with its spread. The register stage prepares each frame once, though it is registered twice (as the
    current frame, then as the reference); the results are those of the unprepared frames, bit for bit."""

    grey: np.ndarray                # as given (full resolution)
    scale: float                    # working pixels per full-resolution pixel
    work: np.ndarray | None         # at the working scale; None: too small to register (``min_side``)
    top: int = 0
    detail: np.ndarray | None = None
    spread: float = 0.0
    found: dict = field(default_factory=dict, repr=False)  # (detector, mask bytes) -> keypoints (``keypoints``)

    def keypoints(self, detect: Callable[..., features.Keypoints], valid: np.ndarray | None) -> features.Keypoints:
        """``detect``'s keypoints of the working-scale frame where ``valid`` (detected once per mask: a
        frame that fails against the same reference again and again, as a lost flight does against the
        canvas, finds the same keypoints)."""
        key = (detect.__name__, None if valid is None else valid.tobytes())
        if key not in self.found:
            self.found[key] = detect(self.work, valid)
        return self.found[key]


def prepare(grey: np.ndarray | Prepared, cfg: RegisterConfig, size: tuple[int, int] | None = None) -> Prepared:
    """``grey`` made ready for :func:`register_pair` with ``cfg`` (see ``Prepared``); ``size``: the working
    size (rows, cols) of its partner, when that differs from its own (a reference is resized to the current
    frame's)."""
    if isinstance(grey, Prepared):
        if size is None or grey.work is None or grey.work.shape == size:
            return grey
        grey = grey.grey
    s = min(1.0, cfg.work_width / grey.shape[1]) if cfg.work_width else 1.0
    if size is None:
        size = (round(grey.shape[0] * s), round(grey.shape[1] * s))
        if min(size) < min_side(cfg):
            return Prepared(grey, s, None)
    work = cv2.resize(grey, size[::-1], interpolation=cv2.INTER_AREA) if size != grey.shape else grey
    detail = _detail(work)
    return Prepared(grey, s, work, horizon.ground_top(work), detail, float(detail.std()))


def _loose_model(model: str) -> str:
    """The model of the loose first estimate: at most a similarity, which a 3x threshold cannot bend
    into a wrong perspective."""
    return model if model in ("translation", "euclidean", "similarity") else "similarity"


def valid_blocks(valid: np.ndarray, block: int, margin: int) -> np.ndarray:
    """Blocks whose pixels, and ``margin`` pixels around them, are all valid (rows x cols bool)."""
    k = 2 * margin + 1
    inner = cv2.erode(valid.astype(np.uint8), np.ones((k, k), np.uint8), borderValue=0)
    rows, cols = valid.shape[0] // block, valid.shape[1] // block
    return inner[: rows * block, : cols * block].reshape(rows, block, cols, block).min(axis=(1, 3)) > 0


def quaternion_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion (w, x, y, z)."""
    w, x, y, z = np.asarray(q, float) / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def rotation_quaternion(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z), w >= 0, of a rotation matrix (Shepperd 1978: the largest component
    first, for accuracy)."""
    t = np.trace(R)
    cands = [t, R[0, 0], R[1, 1], R[2, 2]]
    i = int(np.argmax(cands))
    if i == 0:
        r = np.sqrt(1 + t)
        q = np.array([r / 2, R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / np.array([1, 2 * r, 2 * r,
                                                                                                  2 * r])
    else:
        a, b, c = (i - 1, i % 3, (i + 1) % 3)
        r = np.sqrt(max(1 + R[a, a] - R[b, b] - R[c, c], 1e-12))
        v = np.zeros(3)
        v[a] = r / 2
        v[b] = (R[b, a] + R[a, b]) / (2 * r)
        v[c] = (R[c, a] + R[a, c]) / (2 * r)
        q = np.array([(R[c, b] - R[b, c]) / (2 * r), *v])
    q = q / np.linalg.norm(q)
    return -q if q[0] < 0 else q


def parse_rotation(text: str) -> np.ndarray:
    """A rotation given as a quaternion ``w,x,y,z`` or as an axis map such as ``x=y,y=x,z=-z`` (each
    camera axis as a signed IMU axis); ValueError saying what is wrong."""
    items = [t.strip() for t in text.split(",") if t.strip()]
    if all("=" in t for t in items) and len(items) == 3:
        R = np.zeros((3, 3))
        for t in items:
            lhs, rhs = (v.strip().lower() for v in t.split("=", 1))
            sign = -1.0 if rhs.startswith("-") else 1.0
            rhs = rhs.lstrip("+-")
            if lhs not in "xyz" or rhs not in "xyz" or len(lhs) != 1 or len(rhs) != 1:
                raise ValueError(f"axis map {text!r}: each item is a camera axis = a signed IMU axis, "
                                 "e.g. x=y,y=x,z=-z")
            R["xyz".index(lhs), "xyz".index(rhs)] = sign
        if not np.allclose(R @ R.T, np.eye(3)) or np.linalg.det(R) < 0:
            raise ValueError(f"axis map {text!r} is not a rotation (each axis once, right-handed)")
        return R
    try:
        q = np.array([float(t) for t in items])
    except ValueError:
        q = np.zeros(0)
    if q.shape != (4,) or not np.isfinite(q).all() or np.linalg.norm(q) < 1e-9:
        raise ValueError(f"rotation {text!r}: give a quaternion w,x,y,z or an axis map like x=y,y=x,z=-z")
    return quaternion_matrix(q)


def attitude_prior(q_ref: np.ndarray, q_cur: np.ndarray, focal_px: float, shape: tuple[int, int],
                   world_to_camera: bool = True) -> np.ndarray:
    """(dy, dx) of the frame centre predicted by the camera rotation between two attitudes: the
    homography K R_ref R_cur^T K^-1 of a pure rotation (the wing beat's roll and pitch dominate the
    frame-to-frame motion of a flapping-wing camera)."""
    h, w = shape
    K = intrinsics(focal_px, shape)
    Rr, Rc = quaternion_matrix(q_ref), quaternion_matrix(q_cur)
    if not world_to_camera:
        Rr, Rc = Rr.T, Rc.T
    H = K @ Rr @ Rc.T @ np.linalg.inv(K)
    c = np.array([w / 2, h / 2, 1.0])
    p = H @ c
    return np.array([p[1] / p[2] - c[1], p[0] / p[2] - c[0]])


def rectifier(q: np.ndarray, focal_px: float, shape: tuple[int, int], world_to_camera: bool = True) -> np.ndarray:
    """Homography K R^T K^-1 taking a frame's pixels to the view of a camera at the same place with the
    world's orientation (looking straight down for a nadir world frame). Between two such views of flat
    ground only scale and translation remain."""
    K = intrinsics(focal_px, shape)
    R = quaternion_matrix(q)
    return K @ (R.T if world_to_camera else R) @ np.linalg.inv(K)


def source_seed(source: str, salt: bytes = b"") -> int:
    """A 32-bit RANSAC seed from a frame's source identity (its file name, or ``video#index`` as capture
    names it) and ``salt`` (e.g. the encoded configuration): never from the seq, which a bad file sorted
    before a good frame shifts. A replay sees the same names, so it draws the same samples."""
    return int(hashlib.sha256(salt + b"\0" + source.encode()).hexdigest()[:8], 16)


def warm_up(cfg: RegisterConfig) -> None:
    """Register one small synthetic pair with ``cfg``, so the kernels it needs are loaded from numba's cache
    while the pipeline starts rather than on its first frame."""
    rng = np.random.default_rng(0)
    ref = cv2.GaussianBlur((rng.random((120, 160)) * 255).astype(np.uint8), (0, 0), 1.5)
    register_pair(ref, np.roll(ref, 2, axis=1), cfg, seed=0)


def register_pair(ref: np.ndarray | Prepared, cur: np.ndarray | Prepared, cfg: RegisterConfig, seed: int,
                  prior: np.ndarray | None = None, ref_valid: np.ndarray | None = None,
                  rectify: tuple[np.ndarray, np.ndarray] | None = None, base: np.ndarray | None = None) -> PairResult:
    """Register grey ``cur`` against grey ``ref`` (same size; either may come ``prepare``d); ``prior`` is an
    optional (dy, dx) guess and ``ref_valid`` marks the pixels of ``ref`` that hold image (a view of a partly
    painted canvas): blocks near anything else are not used.

    ``rectify`` = (P_ref, P_cur), homographies (full-resolution pixels) that remove each frame's rotation
    (``rectifier`` of its gyro attitude): the blocks then fit only scale and translation between the
    rectified views, ``H = P_ref^-1 A P_cur``, so the rotation, tilt and perspective come from the gyro and
    cannot drift.

    ``base``: when ``ref`` is a view warped by it (``ref`` pixels -> another frame's pixels), the fitted
    homography is judged as part of ``base @ H``: it is replaced by the correction that makes that whole relation
    a similarity or affine map wherever the blocks cannot tell it from a homography (``globalmotion.select``).
    Without it, the pair's own relation is judged so.

    When the blocks disagree at ``threshold`` but agree at three times it (a zoom or rotation that one
    block translation per block cannot follow), ``cur`` is warped by that loose estimate and matched again:
    the second pass must pass every check on its own. Every answer is checked (``plausible``: orientation,
    scale, shear, perspective, overlap; ``overlap_ncc``: the warped overlap must agree photometrically).
    When the blocks fail, the whole-frame translation is searched exhaustively at 1/8 scale (survey photos
    with half-frame steps; repetitive texture where phase correlation has no single peak) and the blocks
    matched around it; when no answer agrees clearly yet (NCC ``cfg.min_ncc``) and ``cfg.features`` is set,
    SIFT keypoints fitted by MAGSAC++ (Barath et al. 2020) give further candidates (larger steps and
    rotations; the blocks are matched around them too). Of the candidates that pass every check the one whose
    overlap agrees best wins; the pair fails only when none passes."""
    cur_p = prepare(cur, cfg)
    s = cur_p.scale
    if cur_p.work is None:
        shape = cur_p.grey.shape
        return PairResult(np.eye(3), "failed", f"frame {shape[1]}x{shape[0]} is too small to register "
                          f"with register.block={cfg.block}: each side needs at least {min_side(cfg)} pixels"
                          + (f" at the working width {cfg.work_width}" if s < 1.0 else ""), kind="size")
    ref_p = prepare(ref, cfg, cur_p.work.shape)
    ref, cur = ref_p.work, cur_p.work
    if s < 1.0 and ref_valid is not None:
        ref_valid = cv2.resize(ref_valid.astype(np.uint8), cur.shape[::-1], interpolation=cv2.INTER_NEAREST) > 0
    top_r, top_c = ref_p.top, cur_p.top  # oblique views: only the ground counts
    if top_r:
        ref_valid = (np.ones(ref.shape, bool) if ref_valid is None else ref_valid.copy())
        ref_valid[:top_r] = False
    usable = None if ref_valid is None else valid_blocks(ref_valid, cfg.block, cfg.range + 16)
    if top_c:
        usable = (np.ones((cur.shape[0] // cfg.block, cur.shape[1] // cfg.block), bool) if usable is None
                  else usable.copy())
        usable[: -(-top_c // cfg.block)] = False
    top = top_c / s  # full-resolution rows
    raw = (ref, cur)
    banded = _banded(ref_p.detail, cur_p.detail, ref_p.spread, cur_p.spread)
    if cfg.normalise:
        ref, cur = banded
    textured = textured_blocks(cur, cfg.block, cfg.texture)
    nblocks = int((textured if usable is None else textured & usable).sum())
    if nblocks < cfg.min_blocks:
        return PairResult(np.eye(3), "failed", f"too little texture: {nblocks} textured blocks, "
                                               f"need {cfg.min_blocks}", blocks=nblocks, kind="texture")

    def judged(res: PairResult) -> PairResult:
        return _judge(res, banded, s, cfg, ref_valid)

    prior_s = None if prior is None else np.asarray(prior, float) * s
    res = judged(_register_prepared(ref, cur, cfg, seed, s, prior_s, usable, rectify, top, base))
    if res.status == "ok" and res.ncc >= cfg.min_ncc:
        return res
    candidates = [res]
    if prior is None and cfg.coarse_range > 0 and res.status == "failed":
        G, score = global_motion_search(raw[0], raw[1], np.arange(-10.0, 10.5, 2.5))  # shading is signal here
        if score > 0.5:
            # a rough whole-frame estimate: a wider fine search around what it predicts, no coarse step
            wide_cfg = replace(cfg, range=max(cfg.range, 12), coarse_range=0)
            candidates.append(judged(_register_prepared(ref, cur, wide_cfg, seed, s,
                                                        block_predictions(G, cur.shape, cfg.block), usable,
                                                        rectify, top, base)))
    if cfg.features and not any(c.status == "ok" and c.ncc >= cfg.min_ncc for c in candidates):
        candidates += [judged(c) for c in _feature_pair(ref_p, cur_p, (ref, cur), cfg, seed, s, rectify, ref_valid,
                                                         usable, top, base)]
    good = [c for c in candidates if c.status == "ok"]
    if not good:  # an oblique view's turn or climb changes scale and perspective beyond the bounds: measure
        good = [c for c in map(lambda c: _beyond_bounds(c, banded, s, cfg, ref_valid), candidates) if c.status == "ok"]
    if good:
        return max(good, key=lambda c: c.ncc)
    keypoints = [c.reason for c in candidates if c.method == "features"]
    return replace(res, reason=res.reason + (f"; keypoints: {keypoints[0]}" if keypoints else ""))


def _judge(res: PairResult, banded: tuple[np.ndarray, np.ndarray], s: float, cfg: RegisterConfig,
           ref_valid: np.ndarray | None) -> PairResult:
    """``res`` with the photometric agreement of its overlap (band-passed working-scale frames); failed
    (kind ``photometric``) when the overlap agrees less than ``cfg.min_ncc`` and either less than
    ``cfg.min_ncc_peak`` or clearly worse (by 0.05) than the overlap moved by a tenth of the frame in some
    direction: forest and blur agree only weakly, but not worse than a displaced placement."""
    if res.status != "ok":
        return res
    S = np.diag([s, s, 1.0])
    Hs = S @ res.H @ np.linalg.inv(S)
    ncc, _ = overlap_ncc(banded[0], banded[1], Hs, ref_valid)
    if ncc < cfg.min_ncc:
        ncc, contrast = overlap_ncc(banded[0], banded[1], Hs, ref_valid, shift=24)
        if ncc < cfg.min_ncc_peak or contrast < -0.05:
            return replace(res, status="failed", kind="photometric", ncc=round(ncc, 4),
                           reason=f"the placed overlap does not agree photometrically (NCC {ncc:.2f}, need "
                                  f"{cfg.min_ncc:g}, or {cfg.min_ncc_peak:g} where no displaced placement "
                                  "agrees better)")
    return replace(res, ncc=round(ncc, 4))


def _beyond_bounds(res: PairResult, banded: tuple[np.ndarray, np.ndarray], s: float, cfg: RegisterConfig,
                   ref_valid: np.ndarray | None) -> PairResult:
    """A candidate that failed only the scale, shear or perspective bound, kept when its overlap agrees
    clearly (NCC at least ``cfg.min_ncc``, where wrong placements stay below 0.16): near an oblique view's
    horizon the area change between two views varies a hundredfold in a turn, and a take-off climbs by tens
    of percent between photos, so the bounds alone do not make a pair fail. Anything else: unchanged."""
    if res.status == "ok" or res.kind not in ("scale", "shear", "perspective") or not np.isfinite(res.H).all():
        return res
    S = np.diag([s, s, 1.0])
    ncc, _ = overlap_ncc(banded[0], banded[1], S @ res.H @ np.linalg.inv(S), ref_valid)
    if ncc < cfg.min_ncc:
        return res
    return replace(res, status="ok", ncc=round(ncc, 4), reason=f"{res.reason}: kept, the overlap agrees (NCC "
                                                               f"{ncc:.2f})")


def _feature_pair(ref_p: Prepared, cur_p: Prepared, prepared: tuple[np.ndarray, np.ndarray],
                  cfg: RegisterConfig, seed: int, s: float, rectify: tuple[np.ndarray, np.ndarray] | None,
                  ref_valid: np.ndarray | None, usable: np.ndarray | None, top: float = 0.0,
                  base: np.ndarray | None = None) -> list[PairResult]:
    """Candidates from SIFT keypoints, else ORB's (working scale ``s``): the blocks matched around the keypoint fit,
    and the keypoint fit itself; empty if the keypoints give no consistent motion. The current frame's keypoints
    are kept with it (``Prepared.keypoints``): the next pair, where it is the reference, needs them again."""
    fit = None
    raw = (ref_p.work, cur_p.work)
    for detect, match in ((features.detect, features.match), (features.orb_detect, features.orb_match)):
        src, dst = match(ref_p.keypoints(detect, ref_valid), cur_p.keypoints(detect, None))  # ORB: where SIFT fails
        fit = _feature_fit(cfg, src, dst, seed, s, rectify) if len(src) >= 2 * cfg.min_blocks else None
        if fit is not None and fit.inliers.sum() >= 2 * cfg.min_blocks and \
                fit.inliers.mean() >= cfg.min_inlier_ratio / 2:
            break
        fit = None
    if fit is None:
        return []
    wide_cfg = replace(cfg, range=max(cfg.range, 12), coarse_range=0)
    wide = _register_prepared(*prepared, wide_cfg, seed, s, block_predictions(fit.H, raw[1].shape, cfg.block),
                              usable, rectify, top, base)
    S = np.diag([s, s, 1.0])
    H = np.linalg.inv(S) @ fit.H @ S
    H = H / H[2, 2]
    n_in = int(fit.inliers.sum())
    common = dict(inliers=n_in, blocks=len(src), residual=round(fit.residual / s, 4), method="features",
                  confidence=round(float(fit.inliers.mean() * np.exp(-fit.residual / (2 * cfg.threshold))), 4))
    shape = (raw[0].shape[0] / s, raw[0].shape[1] / s)
    kind, why = plausible(H, shape, cfg, top)
    ov = overlap_fraction(H, shape, top)
    if not why and ov < cfg.min_overlap:
        kind, why = "overlap", f"overlap {ov:.0%} is below {cfg.min_overlap:.0%}"
    return [wide, PairResult(H, "failed" if why else "ok", why, kind=kind, **common)]


def _feature_fit(cfg: RegisterConfig, src: np.ndarray, dst: np.ndarray, seed: int, s: float,
                 rectify: tuple[np.ndarray, np.ndarray] | None) -> globalmotion.Fit | None:
    """The global model fitted to keypoint matches (threshold twice the blocks': keypoints are good to
    ~1 px): a homography by OpenCV's MAGSAC++ with its RNG seeded for this call, other models and the
    gyro-constrained fit by the seeded RANSAC of ``globalmotion``."""
    loose = replace(cfg, threshold=2 * cfg.threshold)
    if cfg.model != "homography" or rectify is not None:
        return _fit(loose, src, dst, seed, s, rectify)
    cv2.setRNGSeed(seed & 0x7FFFFFFF)
    H, mask = cv2.findHomography(src, dst, cv2.USAC_MAGSAC, 2 * cfg.threshold, maxIters=2000,
                                 confidence=0.999)
    if H is None or mask is None:
        return None
    inl = mask.ravel() > 0
    e = np.linalg.norm(globalmotion.apply(H, src) - dst, axis=1)
    return globalmotion.Fit(H / H[2, 2], inl, float(np.sqrt(np.mean(e[inl] ** 2))) if inl.any() else np.inf)


def _fit(cfg: RegisterConfig, src: np.ndarray, dst: np.ndarray, seed: int, s: float,
         rectify: tuple[np.ndarray, np.ndarray] | None, base: np.ndarray | None = None) -> globalmotion.Fit | None:
    """RANSAC fit of the global model to block vectors at working scale ``s``: ``cfg.model``, or with
    ``rectify`` scale and translation between the rectified views (threshold in full-resolution pixels)."""
    if rectify is None:
        fit = globalmotion.ransac(cfg.model, src, dst, threshold=cfg.threshold, iterations=cfg.iterations,
                                  seed=seed)
        if fit is None or cfg.model != "homography" or SELECT == "off":
            return fit
        S = np.diag([s, s, 1.0])
        return globalmotion.select(fit, src, dst, threshold=cfg.threshold,
                                   base=None if base is None else S @ base @ np.linalg.inv(S))
    unscale = np.diag([1 / s, 1 / s, 1.0])
    Wr, Wc = rectify[0] @ unscale, rectify[1] @ unscale
    # the threshold and the refit's residuals count in the frame's pixels: in the level view a point is
    # magnified by the view's local scale there, which grows without bound towards an oblique view's horizon
    magnified = local_scale(Wr, dst)
    fit = globalmotion.ransac("scale_translation", globalmotion.apply(Wc, src), globalmotion.apply(Wr, dst),
                              threshold=cfg.threshold * magnified, iterations=cfg.iterations, seed=seed,
                              fit_weights=1.0 / magnified ** 2)
    if fit is None:
        return None
    H = np.linalg.inv(Wr) @ fit.H @ Wc
    return globalmotion.Fit(H / H[2, 2], fit.inliers, fit.residual * s)


def _register_prepared(ref: np.ndarray, cur: np.ndarray, cfg: RegisterConfig, seed: int, s: float,
                       prior_s: np.ndarray | None, usable: np.ndarray | None,
                       rectify: tuple[np.ndarray, np.ndarray] | None = None, top: float = 0.0,
                       base: np.ndarray | None = None) -> PairResult:
    """register_pair on frames already at working scale ``s`` and normalised; ``top``: the first row of
    ``cur``'s ground (full resolution), where the checks start."""
    if cfg.coarse_range > 0:
        guess = block_predictions(coarse_motion(ref, cur, cfg.coarse_range, cfg.texture, seed, prior_s),
                                  cur.shape, cfg.block)
    else:  # a translation, or per-block predictions (rows x cols x 2)
        guess = np.zeros(2) if prior_s is None else prior_s
    src, dst, points, _ = _block_vectors(ref, cur, cfg, guess, usable)
    if len(src) < cfg.min_blocks:
        return PairResult(np.eye(3), "failed", f"only {len(src)} blocks matched distinctly", blocks=len(src),
                          search_points=points, kind="ambiguous")
    fit = _fit(cfg, src, dst, seed, s, rectify, base)
    pre = np.eye(3)
    if fit is None or fit.inliers.sum() < cfg.min_inlier_ratio * len(src):
        loose = globalmotion.ransac(_loose_model(cfg.model), src, dst, threshold=3 * cfg.threshold,
                                    iterations=cfg.iterations, seed=seed)
        if loose is not None and loose.inliers.sum() >= cfg.min_inlier_ratio * len(src):
            pre = loose.H
            warped = cv2.warpPerspective(cur, pre, cur.shape[::-1], flags=cv2.INTER_LINEAR)
            covered = _covered_blocks(pre, cur.shape, cfg.block)
            src2, dst2, points2, _ = _block_vectors(ref, warped, cfg, np.zeros(2),
                                                    covered if usable is None else covered & usable)
            if rectify is not None:  # the constrained fit needs the blocks where they are in ``cur``
                src2 = globalmotion.apply(np.linalg.inv(pre), src2)
            fit2 = _fit(cfg, src2, dst2, seed, s, rectify, base) if len(src2) >= cfg.min_blocks else None
            if fit2 is not None:
                fit, src, points = fit2, src2, points + points2
            if fit2 is None or rectify is not None:
                pre = np.eye(3)
    if fit is None:
        return PairResult(np.eye(3), "failed", "no consistent motion among the blocks", blocks=len(src),
                          search_points=points, kind="ambiguous")
    n_in = int(fit.inliers.sum())
    ratio = n_in / len(src)
    S = np.diag([s, s, 1.0])
    H = np.linalg.inv(S) @ fit.H @ pre @ S
    H = H / H[2, 2]
    conf = float(np.clip(ratio * np.exp(-fit.residual / max(cfg.threshold, 1e-6)), 0.0, 1.0))
    common = dict(inliers=n_in, blocks=len(src), residual=round(fit.residual / s, 4), confidence=round(conf, 4),
                  search_points=points)
    if n_in < cfg.min_blocks or ratio < cfg.min_inlier_ratio:
        return PairResult(H, "failed", f"ambiguous match: {n_in} of {len(src)} blocks agree "
                                       f"({ratio:.0%}, need {cfg.min_inlier_ratio:.0%})", kind="ambiguous",
                          **common)
    shape = (ref.shape[0] / s, ref.shape[1] / s)
    kind, why = plausible(H, shape, cfg, top)
    if why:
        return PairResult(H, "failed", why, kind=kind, **common)
    ov = overlap_fraction(H, shape, top)
    if ov < cfg.min_overlap:
        return PairResult(H, "failed", f"overlap {ov:.0%} is below {cfg.min_overlap:.0%}", kind="overlap",
                          **common)
    return PairResult(H, "ok", **common)
