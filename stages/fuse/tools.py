"""``flapstitch fuse A B -o OUT.png``: register B onto A, fuse the pair, report fusion quality."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np

from pipeline.errors import UserError
from pipeline.params import resolve
from stages.denoise.core import sharpness
from stages.fuse import core
from stages.fuse.stage import FuseParams
from stages.geometry import grey, matrix_list
from stages.imagemsg import ImageError, read_image
from stages.register.core import register_pair
from stages.register.stage import RegisterParams, core_config, seed_of


def _read(path: str) -> np.ndarray:
    try:
        return read_image(path)
    except ImageError as exc:
        raise UserError(f"{exc}; give a PNG/JPEG/TIFF frame") from None


def fuse_pair(a: str, b: str, out: str, fuse_values: dict[str, Any], register_values: dict[str, Any]) -> dict:
    p: FuseParams = resolve("fuse", FuseParams, fuse_values)  # type: ignore[assignment]
    rp: RegisterParams = resolve("register", RegisterParams, register_values)  # type: ignore[assignment]
    A, B = _read(a), _read(b)
    if A.shape != B.shape:
        raise UserError(f"{a} and {b} differ in size; fuse needs two frames of one camera")
    ga, gb = grey(A), grey(B)
    reg = register_pair(ga, gb, core_config(rp), seed=seed_of(rp, Path(b).name))
    if reg.status != "ok":
        raise UserError(f"{b} does not register onto {a}: {reg.reason}")
    h, w = A.shape[:2]
    Bw = cv2.warpPerspective(B, reg.H, (w, h), flags=cv2.INTER_LINEAR)  # B in A's pixels
    mask = cv2.warpPerspective(np.full((h, w), 255, np.uint8), reg.H, (w, h), flags=cv2.INTER_NEAREST) > 0
    m = cv2.erode(mask.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
    crop = np.ix_(m.any(1), m.any(0))  # the common area, without B's warped border
    weights = [sharpness(A[crop]), sharpness(Bw[crop])]
    method = fuse_values.get("method", "wavelet")  # the command fuses; an explicit none leaves A as it is
    fused = core.fuse([A, Bw], [np.ones((h, w), bool), mask], method, weights, wavelet_name=p.wavelet,
                      level=p.level, transform=p.transform, match=p.match, window=p.activity,
                      consistency=p.consistency, feather=p.feather)
    avg = core.average([A, Bw], [np.ones((h, w), bool), mask], weights)
    try:
        written = cv2.imwrite(out, fused)
    except cv2.error:
        written = False
    if not written:
        raise UserError(f"cannot write {out}: give a .png/.jpg/.tif file in a folder that exists")
    score = lambda f: {"qabf": round(core.qabf(A[crop], Bw[crop], f[crop]), 4),  # noqa: E731
                       "spatial_frequency": round(core.spatial_frequency(f[crop]), 3),
                       "entropy": round(core.entropy(f[crop]), 4)}
    return {"method": method, "H": matrix_list(reg.H, digits=9), "overlap": round(float(m.mean()), 4),
            "sharpness": [round(float(s), 2) for s in weights], "fused": score(fused), "average": score(avg),
            "out": out}
