"""``flapstitch motion A B`` and ``flapstitch register A B``: the register stage's core on two image files."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import UserError
from pipeline.limits import check_finite, check_sizes
from pipeline.params import resolve
from stages.geometry import grey, matrix_list
from stages.imagemsg import ImageError, read_image
from stages.register.blockmatch import block_motion, compensate, psnr
from stages.register.core import register_pair, textured_blocks
from stages.register.stage import RegisterParams, core_config, seed_of


def load_grey(path: str) -> np.ndarray:
    try:
        return grey(read_image(path))
    except ImageError as exc:
        raise UserError(f"{exc}; give a PNG/JPEG/TIFF frame") from None


def _pair(a: str, b: str, params: RegisterParams) -> tuple[np.ndarray, np.ndarray]:
    ref, cur = load_grey(a), load_grey(b)
    if ref.shape != cur.shape:
        raise UserError(f"{a} is {ref.shape[1]}x{ref.shape[0]} but {b} is {cur.shape[1]}x{cur.shape[0]}; "
                        "the images must have the same size")
    check_sizes({"register": params}, (cur.shape[1], cur.shape[0]))
    return ref, cur


def motion(a: str, b: str, values: dict[str, Any], vectors: bool = False) -> dict[str, Any]:
    """Block motion of B against A with the classic conventions (every block, no texture selection, no
    prediction): distinct points per block, and the PSNR of B predicted from A by motion compensation."""
    p: RegisterParams = resolve("register", RegisterParams, values)  # type: ignore[assignment]
    check_finite("register", p)
    ref, cur = _pair(a, b, p)
    m = block_motion(ref, cur, block=p.block, search_range=p.range, criterion=p.criterion, search=p.search)
    pred, covered = compensate(ref, m)
    out: dict[str, Any] = {"search": p.search, "criterion": p.criterion, "block": p.block, "range": p.range,
                           "blocks": int(m.evaluated.sum()), "points_per_block": round(m.points_per_block, 3),
                           "psnr_db": round(psnr(pred, cur, covered), 3),
                           "textured_blocks": int(textured_blocks(cur, p.block, p.texture).sum())}
    if vectors:
        out["vectors"] = [[None if np.isnan(v) else int(v) for v in row] for row in
                          m.vectors.reshape(m.vectors.shape[0], -1).tolist()]
    return out


def register(a: str, b: str, values: dict[str, Any]) -> dict[str, Any]:
    """The register stage's transform of B against A: ``H`` maps B's pixels into A's (row-major 3x3)."""
    p: RegisterParams = resolve("register", RegisterParams, values)  # type: ignore[assignment]
    check_finite("register", p)
    ref, cur = _pair(a, b, p)
    res = register_pair(ref, cur, core_config(p), seed=seed_of(p, Path(b).name))
    return {"status": res.status, "reason": res.reason, "kind": res.kind, "ncc": res.ncc, "model": p.model,
            "H": matrix_list(res.H, digits=9), "inliers": res.inliers, "blocks": res.blocks,
            "residual_px": res.residual, "confidence": res.confidence,
            "points_per_block": round(res.search_points, 3)}
