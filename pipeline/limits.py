"""Checks across stage parameters before any process starts: every number is finite, and the limits that
follow from the others and from the source's frame size (a block must fit the frame often enough, the search
range must fit beside the block, the mosaic scale must leave a visible frame)."""
from __future__ import annotations

import math
from typing import Any

import msgspec

from pipeline.errors import UserError


# parameters that mean nothing at zero or below (a threshold, a count of iterations or blocks, a size)
POSITIVE = {"register": ("threshold", "iterations", "min_blocks", "max_blocks"),
            "mosaic": ("preview_width", "bands", "max_correction")}
# parameters that are a fraction (of the blocks that agree, of a frame's area): from 0 to 1
FRACTION = {"register": ("min_inlier_ratio", "min_overlap"), "mosaic": ("key_overlap",)}


def check_finite(stage: str, params: msgspec.Struct) -> None:
    """A nan or infinite number is never a meaningful parameter value, nor zero or less where it must count
    or measure something (POSITIVE), nor one outside 0 to 1 where it is a fraction (FRACTION)."""
    for name, value in msgspec.structs.asdict(params).items():
        if isinstance(value, float) and not math.isfinite(value):
            raise UserError(f"{stage}.{name}={value}: give a finite number")
        if name in POSITIVE.get(stage, ()) and not value > 0:
            raise UserError(f"{stage}.{name}={value}: give a number > 0")
        if name in FRACTION.get(stage, ()) and not 0 <= value <= 1:
            raise UserError(f"{stage}.{name}={value}: give a fraction from 0 to 1")


def _work_size(size: tuple[int, int], work_width: int) -> tuple[int, int]:
    """The frame size the register core matches at (frames wider than ``work_width`` are scaled down)."""
    s = min(1.0, work_width / size[0]) if work_width else 1.0
    return int(round(size[0] * s)), int(round(size[1] * s))


def check_sizes(params: dict[str, msgspec.Struct], size: tuple[int, int] | None) -> None:
    """Limits that follow from the first frame's ``size`` (width, height), where the source knows it."""
    if size is None:
        return
    w, h = size
    reg: Any = params.get("register")
    if reg is not None and hasattr(reg, "work_width"):
        ww, wh = _work_size(size, reg.work_width)
        blocks = (ww // reg.block) * (wh // reg.block)
        if blocks < reg.min_blocks:
            largest = max((b for b in range(4, min(ww, wh) + 1) if (ww // b) * (wh // b) >= reg.min_blocks),
                          default=0)
            at = f" (matched at {ww}x{wh})" if (ww, wh) != (w, h) else ""
            if largest:
                fix = f"give a block of at most {largest}"
            elif at:  # the frames would do; the working width the register stage scales them to does not
                fix = (f"register.work_width={reg.work_width} is too narrow for them: give a larger one (or 0: as "
                       "they come)")
            else:
                fix = "the frames are too small"
            raise UserError(f"register.block={reg.block} leaves {blocks} blocks in the source's {w}x{h} frames{at}, "
                            f"fewer than register.min_blocks={reg.min_blocks}; {fix}")
        if reg.block + 2 * reg.range > min(ww, wh):
            raise UserError(f"register.range={reg.range} with register.block={reg.block} searches beyond the "
                            f"{ww}x{wh} frame; give a range of at most {max(1, (min(ww, wh) - reg.block) // 2)}")
    mos: Any = params.get("mosaic")
    if mos is not None and getattr(mos, "scale", 0) > 0 and min(w, h) * mos.scale < 8:
        raise UserError(f"mosaic.scale={mos.scale:g} draws the {w}x{h} frames {w * mos.scale:.1f}x{h * mos.scale:.1f} "
                        f"px; give at least {8 / min(w, h):.3g}, or 0 (automatic)")


def check_instances(instances: dict[str, int], graph: Any, names: list[str] | None = None) -> None:
    """``--instances STAGE=N`` names a stage of the run (of ``graph``, among ``names`` if given) that can
    share its seqs."""
    stages = names if names is not None else graph.names
    for name, n in instances.items():
        if name not in stages:
            raise UserError(f"--instances {name}={n}: {name} is not a stage of this run ({', '.join(stages)})")
        if n > 1 and not graph[name].cls.shardable:
            raise UserError(f"--instances {name}={n}: {name} is sequential and runs as one instance")
