"""A tiled canvas that grows in any direction: frames are warped into their footprint only and
accumulated (weighted sum and weight) into fixed-size tiles created on demand.

Memory stays bounded on long flights: a tile no paste has touched for ``freeze_after`` pastes is frozen,
kept as its blended 8-bit pixels and float16 weights (at most 60000), both compressed losslessly (about a twelfth of
the float32 working tile). Rendering a frozen tile gives exactly what it gave before; a revisit thaws it."""
from __future__ import annotations

import functools
import math

import cv2
import numpy as np
import zstandard
from numba import njit

from stages.geometry import frame_corners

Key = tuple[int, int]


def pack_pixels(a: np.ndarray) -> bytes:
    """uint8 pixels (rows first), losslessly: each row's differences left to right (mod 256, PNG's Sub filter)
    in zstd at level 1. On real 256 x 256 colour tiles 3.8x at 0.9 CPU ms each way, where PNG at level 1 takes
    4.1 ms to encode and 1.8 to decode for 3.1x; each new keyframe freezes a submap and a repaint reads them."""
    d = a.copy()
    d[:, 1:] -= a[:, :-1]
    return _compressed(d.tobytes())


def unpack_pixels(b: bytes, shape: tuple[int, ...]) -> np.ndarray:
    return _running_sums(np.frombuffer(zstandard.ZstdDecompressor().decompress(b), np.uint8).reshape(shape))


@njit(cache=True, nogil=True)
def _running_sums(d: np.ndarray) -> np.ndarray:
    """``np.cumsum(d, axis=1, dtype=np.uint8)`` (the Sub filter undone) of rows x cols x channels uint8, in one
    pass in memory order: a 256 x 256 colour tile unpacks in 0.28 CPU ms instead of 0.6 (numpy's accumulate
    along the middle axis)."""
    h, w, c = d.shape
    out = np.empty((h, w, c), np.uint8)
    for y in range(h):
        for k in range(c):
            out[y, 0, k] = d[y, 0, k]
        for x in range(1, w):
            for k in range(c):
                out[y, x, k] = out[y, x - 1, k] + d[y, x, k]
    return out


def _accumulate_loops(acc: np.ndarray, ws: np.ndarray, p: np.ndarray, w: np.ndarray) -> None:
    """``acc += p * w[..., None]; ws += w`` (pixels in float32 times their weight, then added: the same
    roundings, so the same sums) in one pass instead of numpy's four with their temporaries: a frame's
    part of a 256 x 256 colour tile in 0.2 CPU ms instead of 1.3 (compiled by ``_accumulate``)."""
    h, wd, c = acc.shape
    for y in range(h):
        for x in range(wd):
            wt = w[y, x]
            for k in range(c):
                acc[y, x, k] += np.float32(p[y, x, k]) * wt
            ws[y, x] += wt


@functools.cache
def _accumulate():
    """``_accumulate_loops`` compiled for both pixel types (uint8 frames, float32 submaps; any strides), or
    loaded from numba's on-disk cache, at the first use and not at import: a process that only reads the
    stage's parameters (the orchestrator loading the graph) is spared numba's start, 0.35 s."""
    return njit(["void(float32[:, :, :], float32[:, :], uint8[:, :, :], float32[:, :])",
                 "void(float32[:, :, :], float32[:, :], float32[:, :, :], float32[:, :])"],
                cache=True, nogil=True)(_accumulate_loops)


def warm_up() -> None:
    """Compile (or load from numba's on-disk cache) the tile kernels now, not at the first paste."""
    unpack_pixels(pack_pixels(np.zeros((2, 2, 1), np.uint8)), (2, 2, 1))
    _accumulate()


def pack_weights(w: np.ndarray) -> bytes:
    """float16 weights, losslessly (zstd level 1: smooth ramps, ~130x)."""
    return _compressed(w.astype(np.float16).tobytes())


def _compressed(data: bytes) -> bytes:
    """zstd at level 1, in a bytes object of its own length. python-zstandard (0.26, C backend) returns the
    compressed frame in a buffer sized for the worst case (``ZSTD_compressBound``: the input's size) and only
    shortens its length: a frozen 256 x 256 tile kept about 320 KB whatever it compressed to, so freezing
    saved no memory (measured: 197 KB traced per 30-byte result; a copy holds 71 bytes)."""
    return memoryview(zstandard.ZstdCompressor(level=1).compress(data)).tobytes()


def unpack_weights(b: bytes, shape: tuple[int, ...]) -> np.ndarray:
    return np.frombuffer(zstandard.ZstdDecompressor().decompress(b), np.float16).reshape(shape).astype(np.float32)


MAX_PATCH_PX = 1 << 27  # one warp's output: 128 Mpx (float32 colour and weight: 2 GiB)


class OversizePatch(ValueError):
    """A warp whose output box exceeds ``MAX_PATCH_PX``: a placement that stretches an image beyond any map
    (near its horizon line), refused before it is allocated."""


class TiledCanvas:
    """Weighted-average compositing onto ``tile`` x ``tile`` float32 tiles keyed by tile index."""

    def __init__(self, channels: int = 3, tile: int = 256, freeze_after: int = 0) -> None:
        self.channels = channels
        self.tile = tile
        self.freeze_after = freeze_after             # 0: never freeze
        self.acc: dict[Key, np.ndarray] = {}         # active tiles: weighted sums ...
        self.wsum: dict[Key, np.ndarray] = {}        # ... and weights
        self.frozen: dict[Key, tuple[bytes, bytes]] = {}
        self.touched: dict[Key, int] = {}            # active tile -> paste count when last changed
        self.thumbs: dict[Key, tuple[int, np.ndarray]] = {}  # tile -> (reduction, rendered thumbnail)
        self.pastes = 0
        self.version = 0                             # changes whenever what ``read`` returns may change
        self.box: tuple[int, int, int, int] | None = None  # x0, y0, x1, y1 (exclusive)

    def footprint(self, H: np.ndarray, shape: tuple[int, int]) -> tuple[int, int, int, int]:
        c = cv2.perspectiveTransform(frame_corners(shape)[None], H)[0]
        x0, y0 = np.floor(c.min(0)).astype(int)
        x1, y1 = np.ceil(c.max(0)).astype(int)
        return int(x0), int(y0), int(x1), int(y1)

    def patch_box(self, H: np.ndarray, shape: tuple[int, int], only: set[Key] | None = None
                  ) -> tuple[int, int, int, int] | None:
        """The canvas box that ``warp`` fills with an image of ``shape`` through ``H`` (cut to the tiles ``only``,
        if given; None when it misses them), and that ``add`` then grows the painted box by."""
        x0, y0, x1, y1 = self.footprint(H, shape)
        if only is not None:
            t = self.tile
            keys = self.tile_keys((x0, y0, x1, y1)) & only
            if not keys:
                return None
            x0, y0 = max(x0, min(k[1] for k in keys) * t), max(y0, min(k[0] for k in keys) * t)
            x1, y1 = min(x1, (max(k[1] for k in keys) + 1) * t), min(y1, (max(k[0] for k in keys) + 1) * t)
        return x0, y0, x1, y1

    def check(self, H: np.ndarray, shape: tuple[int, int], only: set[Key] | None = None
              ) -> tuple[int, int, int, int] | None:
        """The box ``warp`` would fill with an image of ``shape`` through ``H`` (``patch_box``), or
        ``OversizePatch`` if that warp is refused: before anything is allocated, so a paste made later (on
        another thread) is known now to succeed."""
        den = frame_corners(shape) @ H[2, :2] + H[2, 2]
        if not (np.all(den > 0) or np.all(den < 0)):
            raise OversizePatch("it reaches the map's horizon line (its footprint is unbounded)")
        box = self.patch_box(H, shape, only)
        if box is not None and (box[2] - box[0]) * (box[3] - box[1]) > MAX_PATCH_PX:
            raise OversizePatch(f"its footprint is {(box[2] - box[0]) * (box[3] - box[1]) / 1e6:.0f} Mpx on the "
                                f"map (limit {MAX_PATCH_PX / 1e6:.0f})")
        return box

    def warp(self, img: np.ndarray, weight: np.ndarray, H: np.ndarray, only: set[Key] | None = None):
        """Warp an image and its weight map into their canvas bounding box (cut to the tiles ``only``, if
        given, or None when it misses them): (x0, y0, patch, wpatch); ``OversizePatch`` if that box is
        larger than ``MAX_PATCH_PX`` (``check``)."""
        box = self.check(H, img.shape[:2], only)
        if box is None:
            return None
        x0, y0, x1, y1 = box
        T = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1]], np.float64) @ H
        size = (x1 - x0, y1 - y0)
        patch = cv2.warpPerspective(img, T, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        wpatch = cv2.warpPerspective(weight, T, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        return x0, y0, patch, wpatch

    def add(self, x0: int, y0: int, patch: np.ndarray, wpatch: np.ndarray, overwrite: bool = False,
            only: set[Key] | None = None, weighted: bool = False, grow: bool = True) -> None:
        """Accumulate a warped patch at canvas position (x0, y0) (into the tiles ``only``, if given);
        ``weighted``: the patch is pixels times weight already (float32, a submap's); ``grow=False``: the
        painted box was grown for it already (``grow``), by the thread that owns the box."""
        if patch.ndim == 2:
            patch = patch[..., None]
        ph, pw = wpatch.shape
        for key, ts, rs in self._spans(x0, y0, x0 + pw, y0 + ph, create=True):
            w = wpatch[rs]
            if (only is not None and key not in only) or not (w > 0).any():
                continue
            acc, ws = self._tile(key)
            if weighted:
                acc[ts] += patch[rs]
                ws[ts] += w
                continue
            if overwrite:
                m = w > 0
                acc[ts][m] = patch[rs][m]
                ws[ts][m] = 1.0
            else:
                _accumulate()(acc[ts], ws[ts], patch[rs], w)
        if grow:
            self._grow(x0, y0, x0 + pw, y0 + ph)
        self._pasted()

    def write(self, x0: int, y0: int, img: np.ndarray, wgt: np.ndarray, where: np.ndarray,
              only: set[Key] | None = None) -> None:
        """Replace the canvas by ``img`` with weight ``wgt`` where ``where`` (a region at (x0, y0); in the
        tiles ``only``, if given)."""
        h, w = where.shape
        if img.ndim == 2:
            img = img[..., None]
        for key, ts, rs in self._spans(x0, y0, x0 + w, y0 + h, create=True):
            m = where[rs]
            if (only is not None and key not in only) or not m.any():
                continue
            acc, ws = self._tile(key)
            acc[ts][m] = img[rs][m] * wgt[rs][m][:, None]
            ws[ts][m] = wgt[rs][m]
        ys, xs = np.nonzero(where)
        if len(ys):
            self._grow(x0 + int(xs.min()), y0 + int(ys.min()), x0 + int(xs.max()) + 1, y0 + int(ys.max()) + 1)
        self._pasted()

    def read(self, box: tuple[int, int, int, int]) -> tuple[np.ndarray, np.ndarray]:
        """The blended canvas (float32 H x W x C) and its weight (H x W) inside ``box``; zero where unpainted."""
        x0, y0, x1, y1 = box
        img = np.zeros((y1 - y0, x1 - x0, self.channels), np.float32)
        wgt = np.zeros((y1 - y0, x1 - x0), np.float32)
        for key, ts, rs in self._spans(x0, y0, x1, y1, create=False):
            if key in self.frozen:
                pix, ws = self._unfreeze(key)
                img[rs] = pix[ts]
            else:
                ws = self.wsum[key]
                img[rs] = self.acc[key][ts] / np.maximum(ws[ts], 1e-12)[..., None]  # unpainted: 0 / tiny = 0
            wgt[rs] = ws[ts]
        return img, wgt

    def render(self, box: tuple[int, int, int, int] | None = None) -> np.ndarray:
        """The canvas inside ``box`` (default: everything painted) as uint8, built tile by tile; unpainted
        pixels are black."""
        x0, y0, x1, y1 = box or self.box or (0, 0, 1, 1)
        out = np.zeros((y1 - y0, x1 - x0, self.channels), np.uint8)
        for key, ts, rs in self._spans(x0, y0, x1, y1, create=False):
            out[rs] = self._pixels(key)[ts]
        return out[..., 0] if self.channels == 1 else out

    def thumbnail(self, max_side: int) -> tuple[np.ndarray, float]:
        """The whole canvas with its long side at most about ``2 * max_side``, from per-tile thumbnails cached
        until the tile changes (a preview then costs the changed tiles, not the whole flight): (image, scale)."""
        x0, y0, x1, y1 = self.box or (0, 0, 1, 1)
        r = 1
        while max(x1 - x0, y1 - y0) / r > 2 * max_side and r < self.tile:
            r *= 2
        t, n = self.tile, self.tile // r
        tx0, ty0 = math.floor(x0 / t), math.floor(y0 / t)
        tx1, ty1 = math.floor((x1 - 1) / t) + 1, math.floor((y1 - 1) / t) + 1
        out = np.zeros(((ty1 - ty0) * n, (tx1 - tx0) * n, self.channels), np.uint8)
        for key in [*self.acc, *self.frozen]:
            cached = self.thumbs.get(key)
            if cached is None or cached[0] != r:
                small = cv2.resize(self._pixels(key), (n, n), interpolation=cv2.INTER_AREA) if r > 1 \
                    else self._pixels(key)
                cached = (r, small.reshape(n, n, self.channels))
                self.thumbs[key] = cached
            oy, ox = (key[0] - ty0) * n, (key[1] - tx0) * n
            out[oy:oy + n, ox:ox + n] = cached[1]
        cx, cy = (x0 - tx0 * t) // r, (y0 - ty0 * t) // r
        out = out[cy: cy + math.ceil((y1 - y0) / r), cx: cx + math.ceil((x1 - x0) / r)]
        return (out[..., 0] if self.channels == 1 else out), 1.0 / r

    def tile_keys(self, box: tuple[int, int, int, int]) -> set[Key]:
        """The keys of the tiles (existing or not) that overlap ``box``."""
        return {key for key, _, _ in self._spans(*box, create=True)}

    def clear(self, keys: set[Key]) -> None:
        """Forget tiles ``keys`` (to paint them again); the painted box stays as it is."""
        self.version += 1
        for key in keys:
            for d in (self.acc, self.wsum, self.frozen, self.touched, self.thumbs):
                d.pop(key, None)

    def tiles(self) -> int:
        return len(self.acc) + len(self.frozen)

    def memory_bytes(self) -> int:
        """Bytes held by the tiles (active float32 arrays and frozen compressed ones)."""
        active = sum(a.nbytes for a in self.acc.values()) + sum(w.nbytes for w in self.wsum.values())
        return active + sum(len(p) + len(w) for p, w in self.frozen.values())

    # ---- tiles -----------------------------------------------------------------------------------
    def _spans(self, x0: int, y0: int, x1: int, y1: int, create: bool):
        """(tile key, tile slice, region slice) of every tile overlapping the box (only existing ones
        unless ``create``)."""
        t = self.tile
        for ty in range(math.floor(y0 / t), math.floor((y1 - 1) / t) + 1):
            for tx in range(math.floor(x0 / t), math.floor((x1 - 1) / t) + 1):
                if not create and (ty, tx) not in self.acc and (ty, tx) not in self.frozen:
                    continue
                ys, xs = max(ty * t, y0), max(tx * t, x0)
                ye, xe = min((ty + 1) * t, y1), min((tx + 1) * t, x1)
                yield (ty, tx), (slice(ys - ty * t, ye - ty * t), slice(xs - tx * t, xe - tx * t)), \
                    (slice(ys - y0, ye - y0), slice(xs - x0, xe - x0))

    def _tile(self, key: Key) -> tuple[np.ndarray, np.ndarray]:
        """The active tile ``key`` for writing (thawed or created as needed)."""
        if key in self.frozen:
            pix, ws = self._unfreeze(key)
            del self.frozen[key]
            self.acc[key] = pix.astype(np.float32) * ws[..., None]
            self.wsum[key] = ws
        elif key not in self.acc:
            self.acc[key] = np.zeros((self.tile, self.tile, self.channels), np.float32)
            self.wsum[key] = np.zeros((self.tile, self.tile), np.float32)
        self.touched[key] = self.pastes
        self.thumbs.pop(key, None)
        return self.acc[key], self.wsum[key]

    def _pixels(self, key: Key) -> np.ndarray:
        """Tile ``key`` blended to uint8 (tile x tile x channels)."""
        if key in self.frozen:
            return self._unfreeze(key)[0]
        ws = self.wsum[key]
        return np.clip(np.rint(self.acc[key] / np.maximum(ws, 1e-12)[..., None]), 0, 255).astype(np.uint8)

    def _unfreeze(self, key: Key) -> tuple[np.ndarray, np.ndarray]:
        pix, w = self.frozen[key]
        return unpack_pixels(pix, (self.tile, self.tile, self.channels)), unpack_weights(w, (self.tile, self.tile))

    def freeze(self) -> None:
        """Freeze every active tile now (a canvas that will not be painted again)."""
        self.version += 1
        for key in list(self.acc):
            self._freeze(key)

    def _pasted(self) -> None:
        self.pastes += 1
        self.version += 1
        if not self.freeze_after:
            return
        for key in [k for k, at in self.touched.items() if self.pastes - at > self.freeze_after]:
            self._freeze(key)

    def _freeze(self, key: Key) -> None:
        pix = self._pixels(key)  # from the float32 weights: renders as before
        ws = np.minimum(self.wsum.pop(key), 6e4).astype(np.float16)  # float16's range; 6e4 frames deep
        del self.acc[key], self.touched[key]
        self.frozen[key] = (pack_pixels(pix), pack_weights(ws))

    def grow(self, box: tuple[int, int, int, int]) -> None:
        """Count ``box`` as painted (a paste that is yet to be made: the box stays as if it were made now)."""
        self._grow(*box)

    def _grow(self, x0: int, y0: int, x1: int, y1: int) -> None:
        b = self.box
        self.box = (x0, y0, x1, y1) if b is None else (min(b[0], x0), min(b[1], y0), max(b[2], x1), max(b[3], y1))
