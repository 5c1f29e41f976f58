"""Block-matching motion estimation: matching criteria and the classic search strategies.

All searches share one convention, the one of the comparisons in the literature: the current frame is cut
into non-overlapping ``block`` x ``block`` blocks; for each, candidate displacements ``d`` with
``|dx|, |dy| <= range`` (around an optional prediction) are compared with the reference frame; a candidate
that falls outside the reference frame is not evaluated; ``points`` counts the distinct candidates evaluated.
The vector ``(dy, dx)`` of a block at ``(y, x)`` says that ``cur[y:y+b, x:x+b]`` best matches
``ref[y+dy:y+dy+b, x+dx:x+dx+b]``.

Searches:
- ``full``: exhaustive search.
- ``tss``: three-step search, Koga et al. 1981.
- ``ntss``: new three-step search, Li, Zeng & Liou 1994 (centre-biased, half-way stop).
- ``4ss``: four-step search, Po & Ma 1996.
- ``diamond``: diamond search, Zhu & Ma 2000 (large then small diamond pattern).
- ``hexagon``: hexagon-based search, Zhu, Lin & Chau 2002.
- ``arps``: adaptive rood pattern search, Nie & Ma 2002 (left-neighbour vector predicts the arm length).
- ``hierarchical``: mean-pyramid search, Nam, Kim, Lee & Ko 1995 (full search at 1/4, ±1 refinement).

Criteria: ``sad`` (sum of absolute differences), ``mad`` (mean absolute difference), ``mse`` (mean squared
error) and ``ncc`` (zero-mean normalised cross-correlation, as the cost ``1 - ncc``).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit

CRITERIA = {"sad": 0, "mad": 1, "mse": 2, "ncc": 3}
SEARCHES = {"full": 0, "tss": 1, "ntss": 2, "4ss": 3, "diamond": 4, "hexagon": 5, "arps": 6, "hierarchical": 7}

_LDSP = np.array([[-2, 0], [-1, -1], [-1, 1], [0, -2], [0, 2], [1, -1], [1, 1], [2, 0]], np.int64)
_SDSP = np.array([[-1, 0], [0, -1], [0, 1], [1, 0]], np.int64)
_HEX = np.array([[-2, 0], [-1, -2], [-1, 2], [1, -2], [1, 2], [2, 0]], np.int64)
_RING = np.array([[-1, -1], [-1, 0], [-1, 1], [0, -1], [0, 1], [1, -1], [1, 0], [1, 1]], np.int64)


@dataclass(frozen=True)
class BlockMotion:
    """Per-block motion of a frame against its reference (arrays indexed by block row, column)."""

    block: int
    vectors: np.ndarray   # (rows, cols, 2) float64 dy, dx (sub-pixel when refined); NaN for skipped blocks
    costs: np.ndarray     # (rows, cols) float64 best cost; NaN for skipped blocks
    points: np.ndarray    # (rows, cols) int64 distinct candidates evaluated
    curvature: np.ndarray  # (rows, cols) float64 cost rise around the minimum (match distinctness)

    @property
    def evaluated(self) -> np.ndarray:
        return ~np.isnan(self.costs)

    @property
    def points_per_block(self) -> float:
        m = self.evaluated
        return float(self.points[m].mean()) if m.any() else 0.0


@njit(cache=True, nogil=True, fastmath=True)
def _ncc_cost(cf, rf, w, y, x, ry, rx, b):
    """1 - zero-mean normalised cross-correlation of two blocks (1 for a flat block)."""
    n = b * b
    sa = 0.0
    sb = 0.0
    saa = 0.0
    sbb = 0.0
    sab = 0.0
    for i in range(b):
        o1 = np.uint64((y + i) * w + x)
        o2 = np.uint64((ry + i) * w + rx)
        for j in range(np.uint64(b)):
            a = np.float64(cf[o1 + j])
            c = np.float64(rf[o2 + j])
            sa += a
            sb += c
            saa += a * a
            sbb += c * c
            sab += a * c
    va = saa - sa * sa / n
    vb = sbb - sb * sb / n
    if va <= 1e-9 or vb <= 1e-9:
        return 1.0
    return 1.0 - (sab - sa * sb / n) / np.sqrt(va * vb)


@njit(cache=True, nogil=True, fastmath=True, inline="always")
def _cost(cf, rf, w, h, y, x, ry, rx, b, crit):
    """Cost of matching the ``b`` x ``b`` block of ``cur`` at (y, x) with ``ref`` at (ry, rx).

    ``cf``, ``rf`` are the frames flattened (``h`` x ``w``): rows are addressed with unsigned offsets, so
    without negative-index handling LLVM vectorises the inner loop (SIMD absolute differences), several
    times faster than 2-D indexing. The difference criteria are inlined into the searches."""
    if crit == 3:
        return _ncc_cost(cf, rf, w, y, x, ry, rx, b)
    acc = np.int64(0)
    ub = np.uint64(b)
    for i in range(b):
        o1 = np.uint64((y + i) * w + x)
        o2 = np.uint64((ry + i) * w + rx)
        row = np.int32(0)
        if crit == 2:
            for j in range(ub):
                d = np.int32(cf[o1 + j]) - np.int32(rf[o2 + j])
                row += d * d
        else:
            for j in range(ub):
                row += np.int32(abs(np.int16(cf[o1 + j]) - np.int16(rf[o2 + j])))
        acc += row
    if crit == 0:
        return float(acc)
    return acc / (b * b)


@njit(cache=True, nogil=True, inline="always")
def _eval(cur, ref, w, h, y, x, py, px, dy, dx, b, p, crit, memo, cnt):
    """Cost of displacement (py+dy, px+dx) for the block at (y, x); memoised, inf when not allowed."""
    if dy < -p or dy > p or dx < -p or dx > p:
        return np.inf
    k = (dy + p) * (2 * p + 1) + dx + p
    if memo[k] >= -0.5:
        return memo[k]
    ry = y + py + dy
    rx = x + px + dx
    if ry < 0 or rx < 0 or ry + b > h or rx + b > w:
        memo[k] = np.inf
        return np.inf
    c = _cost(cur, ref, w, h, y, x, ry, rx, b, crit)
    memo[k] = c
    cnt[0] += 1
    return c


@njit(cache=True, nogil=True)
def _pattern(cur, ref, w, h, y, x, py, px, cy, cx, pat, step, b, p, crit, memo, cnt, best):
    """Evaluate ``pat * step`` around (cy, cx); return the best (cost, dy, dx) including ``best``."""
    bc, by, bx = best
    for k in range(pat.shape[0]):
        dy = cy + pat[k, 0] * step
        dx = cx + pat[k, 1] * step
        c = _eval(cur, ref, w, h, y, x, py, px, dy, dx, b, p, crit, memo, cnt)
        if c < bc:
            bc, by, bx = c, dy, dx
    return bc, by, bx


@njit(cache=True, nogil=True)
def _search_block(cur, ref, w, h, y, x, py, px, b, p, crit, search, memo, cnt, left_dy, left_dx, has_left):
    """One block's search; returns (cost, dy, dx) relative to the prediction (py, px)."""
    c0 = _eval(cur, ref, w, h, y, x, py, px, 0, 0, b, p, crit, memo, cnt)
    best = (c0, 0, 0)
    if search == 0:  # full
        for dy in range(-p, p + 1):
            for dx in range(-p, p + 1):
                c = _eval(cur, ref, w, h, y, x, py, px, dy, dx, b, p, crit, memo, cnt)
                if c < best[0]:
                    best = (c, dy, dx)
        return best
    step0 = 1
    while step0 * 2 <= p:
        step0 *= 2
    if search == 1:  # three-step
        step = step0
        while step >= 1:
            best = _pattern(cur, ref, w, h, y, x, py, px, best[1], best[2], _RING, step, b, p, crit, memo, cnt, best)
            step //= 2
        return best
    if search == 2:  # new three-step
        best = _pattern(cur, ref, w, h, y, x, py, px, 0, 0, _RING, step0, b, p, crit, memo, cnt, best)
        best = _pattern(cur, ref, w, h, y, x, py, px, 0, 0, _RING, 1, b, p, crit, memo, cnt, best)
        if best[1] == 0 and best[2] == 0:
            return best
        if abs(best[1]) <= 1 and abs(best[2]) <= 1:
            return _pattern(cur, ref, w, h, y, x, py, px, best[1], best[2], _RING, 1, b, p, crit, memo, cnt, best)
        step = step0 // 2
        while step >= 1:
            best = _pattern(cur, ref, w, h, y, x, py, px, best[1], best[2], _RING, step, b, p, crit, memo, cnt, best)
            step //= 2
        return best
    if search == 3:  # four-step
        cy, cx = 0, 0
        best = _pattern(cur, ref, w, h, y, x, py, px, cy, cx, _RING, 2, b, p, crit, memo, cnt, best)
        for _ in range(2):
            if best[1] == cy and best[2] == cx:
                break
            cy, cx = best[1], best[2]
            best = _pattern(cur, ref, w, h, y, x, py, px, cy, cx, _RING, 2, b, p, crit, memo, cnt, best)
        return _pattern(cur, ref, w, h, y, x, py, px, best[1], best[2], _RING, 1, b, p, crit, memo, cnt, best)
    if search == 4 or search == 5:  # diamond, hexagon
        large = _LDSP if search == 4 else _HEX
        cy, cx = 0, 0
        for _ in range(4 * p + 4):
            best = _pattern(cur, ref, w, h, y, x, py, px, cy, cx, large, 1, b, p, crit, memo, cnt, best)
            if best[1] == cy and best[2] == cx:
                break
            cy, cx = best[1], best[2]
        return _pattern(cur, ref, w, h, y, x, py, px, best[1], best[2], _SDSP, 1, b, p, crit, memo, cnt, best)
    if search == 6:  # adaptive rood pattern
        arm = 2
        if has_left:
            arm = max(abs(left_dy), abs(left_dx))
        if arm > 0:
            best = _pattern(cur, ref, w, h, y, x, py, px, 0, 0, _SDSP, arm, b, p, crit, memo, cnt, best)
        if has_left:
            c = _eval(cur, ref, w, h, y, x, py, px, left_dy, left_dx, b, p, crit, memo, cnt)
            if c < best[0]:
                best = (c, left_dy, left_dx)
        for _ in range(4 * p + 4):
            cy, cx = best[1], best[2]
            best = _pattern(cur, ref, w, h, y, x, py, px, cy, cx, _SDSP, 1, b, p, crit, memo, cnt, best)
            if best[1] == cy and best[2] == cx:
                break
        return best
    return best


@njit(cache=True, nogil=True)
def _subpixel(cm, c0, cp):
    den = cm - 2.0 * c0 + cp
    if not (den > 1e-12) or not np.isfinite(cm) or not np.isfinite(cp):
        return 0.0, 0.0
    off = 0.5 * (cm - cp) / den
    return min(0.5, max(-0.5, off)), den


@njit(cache=True, nogil=True)
def _match(cur, ref, b, p, crit, search, mask, py, px, refine, vec, cost, pts, curv):
    h, w = cur.shape
    cf = cur.reshape(-1)
    rf = ref.reshape(-1)
    rows, cols = mask.shape
    memo = np.empty((2 * p + 1) * (2 * p + 1), np.float64)
    cnt = np.zeros(1, np.int64)
    for r in range(rows):
        has_left = False
        ldy, ldx = 0, 0
        for c in range(cols):
            if not mask[r, c]:
                has_left = False
                continue
            y, x = r * b, c * b
            memo[:] = -1.0
            cnt[0] = 0
            bc, dy, dx = _search_block(cf, rf, w, h, y, x, py[r, c], px[r, c], b, p, crit, search, memo, cnt,
                                       ldy, ldx, has_left)
            pts[r, c] = cnt[0]
            has_left, ldy, ldx = True, dy, dx
            if not np.isfinite(bc):
                continue
            cost[r, c] = bc
            fy, fx, ky, kx = 0.0, 0.0, 0.0, 0.0
            if refine:
                fy, ky = _subpixel(_eval(cf, rf, w, h, y, x, py[r, c], px[r, c], dy - 1, dx, b, p, crit, memo, cnt),
                                   bc,
                                   _eval(cf, rf, w, h, y, x, py[r, c], px[r, c], dy + 1, dx, b, p, crit, memo, cnt))
                fx, kx = _subpixel(_eval(cf, rf, w, h, y, x, py[r, c], px[r, c], dy, dx - 1, b, p, crit, memo, cnt),
                                   bc,
                                   _eval(cf, rf, w, h, y, x, py[r, c], px[r, c], dy, dx + 1, b, p, crit, memo, cnt))
            vec[r, c, 0] = py[r, c] + dy + fy
            vec[r, c, 1] = px[r, c] + dx + fx
            curv[r, c] = min(ky, kx)


def _grid(shape: tuple[int, int], block: int) -> tuple[int, int]:
    return shape[0] // block, shape[1] // block


def block_motion(ref: np.ndarray, cur: np.ndarray, *, block: int = 16, search_range: int = 7,
                 criterion: str = "sad", search: str = "full", mask: np.ndarray | None = None,
                 prediction: np.ndarray | None = None, subpixel: bool = False) -> BlockMotion:
    """Motion of each block of ``cur`` (grey uint8) in ``ref`` (same size).

    ``mask`` (rows x cols bool) selects blocks; ``prediction`` (rows x cols x 2 int, or a single (dy, dx))
    centres each block's search window; ``subpixel`` adds a parabola fit on the cost around the minimum.
    """
    if criterion not in CRITERIA:
        raise ValueError(f"unknown criterion {criterion!r}; criteria are {', '.join(CRITERIA)}")
    if search not in SEARCHES:
        raise ValueError(f"unknown search {search!r}; searches are {', '.join(SEARCHES)}")
    if ref.shape != cur.shape or ref.ndim != 2:
        raise ValueError("ref and cur must be grey images of the same size")
    if block < 2 or search_range < 1:
        raise ValueError("block must be >= 2 and range >= 1")
    ref = np.ascontiguousarray(ref, np.uint8)
    cur = np.ascontiguousarray(cur, np.uint8)
    rows, cols = _grid(cur.shape, block)
    mask = np.ones((rows, cols), bool) if mask is None else np.ascontiguousarray(mask, bool)
    pred = np.zeros((rows, cols, 2), np.int64)
    if prediction is not None:
        pred[...] = np.rint(np.asarray(prediction)).astype(np.int64)
    if search == "hierarchical":
        return _hierarchical(ref, cur, block, search_range, criterion, mask, pred, subpixel)
    vec = np.full((rows, cols, 2), np.nan)
    cost = np.full((rows, cols), np.nan)
    pts = np.zeros((rows, cols), np.int64)
    curv = np.zeros((rows, cols))
    _match(cur, ref, block, search_range, CRITERIA[criterion], SEARCHES[search], mask,
           np.ascontiguousarray(pred[..., 0]), np.ascontiguousarray(pred[..., 1]), subpixel, vec, cost, pts, curv)
    return BlockMotion(block, vec, cost, pts, curv)


def _mean_pyramid(img: np.ndarray, levels: int) -> list[np.ndarray]:
    pyr = [img]
    for _ in range(levels - 1):
        h, w = pyr[-1].shape
        pyr.append(cv2.resize(pyr[-1], (w // 2, h // 2), interpolation=cv2.INTER_AREA))
    return pyr


def _hierarchical(ref, cur, block, p, criterion, mask, pred, subpixel) -> BlockMotion:
    """Mean pyramid (Nam et al. 1995): full search at 1/4 with range p/4, then ±1 at 1/2 and at full size."""
    levels = 3 if block % 4 == 0 else (2 if block % 2 == 0 else 1)
    pr, pc = _mean_pyramid(ref, levels), _mean_pyramid(cur, levels)
    rows, cols = mask.shape
    total = np.zeros((rows, cols), np.int64)
    scale = 2 ** (levels - 1)
    coarse = block_motion(pr[-1], pc[-1], block=block // scale, search_range=max(1, -(-p // scale)),
                          criterion=criterion, search="full", mask=_fit(mask, pc[-1], block // scale),
                          prediction=_fit(pred, pc[-1], block // scale) // scale)
    total[: coarse.points.shape[0], : coarse.points.shape[1]] += coarse.points[:rows, :cols]
    vec = coarse.vectors
    for level in range(levels - 2, -1, -1):
        s = 2 ** level
        m = _fit(mask, pc[level], block // s)
        guess = np.where(np.isnan(vec), 0, vec * 2)
        guess = _fit(guess, pc[level], block // s)
        fine = block_motion(pr[level], pc[level], block=block // s, search_range=1, criterion=criterion,
                            search="full", mask=m, prediction=guess, subpixel=subpixel and level == 0)
        r, c = min(rows, fine.points.shape[0]), min(cols, fine.points.shape[1])
        total[:r, :c] += fine.points[:r, :c]
        vec = fine.vectors
        last = fine
    out_vec = np.full((rows, cols, 2), np.nan)
    out_cost = np.full((rows, cols), np.nan)
    out_curv = np.zeros((rows, cols))
    r, c = min(rows, vec.shape[0]), min(cols, vec.shape[1])
    out_vec[:r, :c], out_cost[:r, :c], out_curv[:r, :c] = vec[:r, :c], last.costs[:r, :c], last.curvature[:r, :c]
    total[~mask] = 0
    return BlockMotion(block, out_vec, out_cost, total, out_curv)


def _fit(a: np.ndarray, img: np.ndarray, block: int) -> np.ndarray:
    """``a`` (per block, first two axes) cut or padded to the block grid of ``img``."""
    rows, cols = _grid(img.shape, block)
    out = np.zeros((rows, cols) + a.shape[2:], a.dtype)
    r, c = min(rows, a.shape[0]), min(cols, a.shape[1])
    out[:r, :c] = a[:r, :c]
    return out


def compensate(ref: np.ndarray, motion: BlockMotion) -> tuple[np.ndarray, np.ndarray]:
    """Predict the current frame from ``ref`` by moving each block by its (rounded) vector.

    Returns the prediction and the mask of pixels it covers (blocks that were evaluated)."""
    b = motion.block
    rows, cols = motion.costs.shape
    pred = np.zeros((rows * b, cols * b), ref.dtype)
    covered = np.zeros_like(pred, bool)
    for r, c in zip(*np.nonzero(motion.evaluated)):
        dy, dx = np.rint(motion.vectors[r, c]).astype(int)
        y, x = r * b + dy, c * b + dx
        pred[r * b:(r + 1) * b, c * b:(c + 1) * b] = ref[y:y + b, x:x + b]
        covered[r * b:(r + 1) * b, c * b:(c + 1) * b] = True
    return pred, covered


def psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None, peak: float = 255.0) -> float:
    """Peak signal-to-noise ratio in dB over ``mask`` (all pixels by default)."""
    d = a.astype(np.float64) - b.astype(np.float64)
    mse = float(np.mean(d[mask] ** 2 if mask is not None else d ** 2))
    return float("inf") if mse == 0 else 10.0 * np.log10(peak * peak / mse)


@njit(cache=True, nogil=True)
def _integral(img):
    """Summed-area tables (one row and column of zeros first) of ``img`` and of its square, in int64."""
    h, w = img.shape
    s = np.zeros((h + 1, w + 1), np.int64)
    q = np.zeros((h + 1, w + 1), np.int64)
    for y in range(h):
        rs = 0
        rq = 0
        for x in range(w):
            v = np.int64(img[y, x])
            rs += v
            rq += v * v
            s[y + 1, x + 1] = s[y, x + 1] + rs
            q[y + 1, x + 1] = q[y, x + 1] + rq
    return s, q


@njit(cache=True, nogil=True, fastmath=True)
def _global_ncc(ref, cur, cross, max_dy, max_dx, min_overlap):
    """Best zero-mean NCC over whole-frame shifts. The sums are of integers (uint8 pixels and their
    products), exact in int64: the overlap's sums and sums of squares come from summed-area tables and the
    cross term from ``cross`` (``_cross_sums``), so the result is that of summing all five pixel by pixel."""
    h, w = cur.shape
    ch, cw = cross.shape
    sc, qc = _integral(cur)
    sr, qr = _integral(ref)
    best, by, bx = -2.0, 0, 0
    for dy in range(-max_dy, max_dy + 1):
        for dx in range(-max_dx, max_dx + 1):
            y0, y1 = max(0, -dy), min(h, h - dy)
            x0, x1 = max(0, -dx), min(w, w - dx)
            n = (y1 - y0) * (x1 - x0)
            if n < min_overlap * h * w:
                continue
            sa = np.float64(sc[y1, x1] - sc[y0, x1] - sc[y1, x0] + sc[y0, x0])
            saa = np.float64(qc[y1, x1] - qc[y0, x1] - qc[y1, x0] + qc[y0, x0])
            sb = np.float64(sr[y1 + dy, x1 + dx] - sr[y0 + dy, x1 + dx] - sr[y1 + dy, x0 + dx] + sr[y0 + dy, x0 + dx])
            sbb = np.float64(qr[y1 + dy, x1 + dx] - qr[y0 + dy, x1 + dx] - qr[y1 + dy, x0 + dx] + qr[y0 + dy, x0 + dx])
            sab = np.float64(cross[dy % ch, dx % cw])
            va = saa - sa * sa / n
            vb = sbb - sb * sb / n
            if va <= 1e-9 or vb <= 1e-9:
                continue
            c = (sab - sa * sb / n) / np.sqrt(va * vb)
            if c > best:
                best, by, bx = c, dy, dx
    return best, by, bx


def _cross_sums(ref: np.ndarray, cur: np.ndarray) -> np.ndarray:
    """Every whole-frame shift's cross term at once: ``out[dy, dx]`` (indices modulo its shape, 2h x 2w) is
    the sum of ``cur[y, x] * ref[y + dy, x + dx]`` over the overlap, by the correlation theorem (zero-padded
    FFTs). Exact: the sums are integers far below 2^53 and the FFT's rounding error (~1e-16 of their scale)
    far below 0.5, so rounding gives the integer that summing pixel by pixel does."""
    shape = (2 * cur.shape[0], 2 * cur.shape[1])
    spectrum = np.fft.rfft2(ref.astype(np.float64), shape) * np.conj(np.fft.rfft2(cur.astype(np.float64), shape))
    return np.rint(np.fft.irfft2(spectrum, shape)).astype(np.int64)


def global_shift(ref: np.ndarray, cur: np.ndarray, max_fraction: float = 0.6, min_overlap: float = 0.3
                 ) -> tuple[int, int, float]:
    """Exhaustive search of the single translation (dy, dx) of the whole of ``cur`` in ``ref`` (grey, same
    size, meant for a small pyramid level), scored by zero-mean NCC over the overlap, which must cover
    ``min_overlap`` of the frame: full search with one frame-sized block. Returns (dy, dx, ncc)."""
    h, w = cur.shape
    ref, cur = np.ascontiguousarray(ref, np.uint8), np.ascontiguousarray(cur, np.uint8)
    c, dy, dx = _global_ncc(ref, cur, _cross_sums(ref, cur), int(h * max_fraction), int(w * max_fraction),
                            min_overlap)
    return int(dy), int(dx), float(c)


def compile_kernels() -> None:
    """Compile (or load from numba's on-disk cache) every kernel once, on tiny frames: `make` runs it at
    install so no stage pays the compile on its first frame."""
    a = np.zeros((48, 48), np.uint8)
    a[::3] = 200
    for criterion in CRITERIA:
        for search in SEARCHES:
            block_motion(a, a, block=16, search_range=7, criterion=criterion, search=search, subpixel=True)
    global_shift(a, a)


if __name__ == "__main__":
    compile_kernels()
