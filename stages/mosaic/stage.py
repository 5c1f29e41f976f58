"""mosaic stage adapter: places each fused frame by chaining its registration, refines the placement
against the canvas (bounded drift), blends it in, publishes where it went (and periodic previews), and
writes mosaic.png and transforms.jsonl at the end.

Drift: chained pairwise transforms accumulate error. Every ``refine_every`` frames (and always after a
failure) the frame is registered against the canvas as seen through its predicted placement; the canvas
holds every earlier frame, so errors stop compounding and revisited ground pulls the chain back. The
correction is reported per frame. A frame whose registration failed is not pasted; the next good frame is
re-anchored against the canvas from the last placement.

Placements are in frame 0's pixels; the canvas sees them through ``S``. With the gyro (registrations that
carry a rectifier) and ``frame=level``, ``S`` includes frame 0's rectifier: the mosaic is the ground as a
level camera with the world's heading sees it, a map rather than frame 0's banked, pitched view."""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Iterable, Literal

import cv2
import msgspec
import numpy as np

from pipeline.stage import Output, Stage
from schemas import FusedFrame, MosaicPreview, MosaicUpdate
from schemas.messages import Message
from stages.imagemsg import from_array, grey, image_of
from stages.mosaic import adjust, blend, compare
from stages.mosaic.compare import corner_shift
from stages.mosaic.canvas import TiledCanvas
from stages.register import features
from stages.register.core import RegisterConfig, overlap_fraction, placement_problem, register_pair, warm_up


class MosaicParams(msgspec.Struct, forbid_unknown_fields=True):
    blend: Literal["overwrite", "average", "hat", "feather", "contrast", "multiband"] = "feather"
    scale: float = 0.0              # output pixels per frame pixel; 0: 1, or less so a frame is <= 1024 wide
    output_dir: str = ""
    preview_every: int = 25
    preview_width: int = 640
    tile: int = 256
    freeze_after: int = 100         # pastes after which an untouched tile is frozen (compressed); 0: never
    frame: Literal["level", "first"] = "level"  # the canvas: the gyro's level view of frame 0, or its pixels
    refine: Literal["keyframe", "canvas", "none"] = "keyframe"
    refine_every: int = 1
    key_overlap: float = 0.6        # a frame overlapping the keyframe less than this becomes the keyframe
    max_correction: float = 25.0    # px; a larger correction is not trusted
    adjust: bool = False            # at the end, close loops: align every overlapping pair, render again
    adjust_max_frames: int = 64     # frames kept for it (a survey, not a long video)
    compare_with: str = ""          # an earlier run's folder: compare.png, A/B with its mosaic
    bands: int = 5                  # multiband levels

    def __post_init__(self) -> None:
        if not 0 <= self.scale <= 4:
            raise ValueError("mosaic.scale must be in [0, 4] (0 = automatic)")
        if self.refine_every < 1 or self.tile < 32:
            raise ValueError("mosaic.refine_every must be >= 1 and mosaic.tile >= 32")


class MosaicStage(Stage):
    name = "mosaic"
    Params = MosaicParams
    role = "sink"
    inputs = {"frame": FusedFrame}
    outputs = {"update": MosaicUpdate, "preview": MosaicPreview}
    stream_output = "update"

    def __init__(self, params: MosaicParams, ctx) -> None:
        super().__init__(params, ctx)
        self.canvas: TiledCanvas | None = None
        self.placed: dict[int, np.ndarray] = {}      # seq -> H, frame pixels to first-frame pixels
        self.last: np.ndarray | None = None           # the latest placement
        self.records: list[dict] = []
        self.S: np.ndarray | None = None              # first-frame pixels -> canvas pixels
        self.scale = 1.0                              # canvas pixels per frame pixel
        self.shape: tuple[int, int] | None = None     # the frames' size (the first placed one's)
        self.weights: dict[tuple[int, int], np.ndarray] = {}
        self.since_refine = 0
        self.key: tuple[np.ndarray, np.ndarray, np.ndarray | None] | None = None  # grey, placement, rectifier
        self.P0: np.ndarray | None = None             # the first frame's gyro rectifier (model attitude)
        self.refine_cfg = RegisterConfig(coarse_range=0)   # small residual: no coarse search
        self.anchor_cfg = RegisterConfig()                 # after a failure: anything may have happened
        self.kept: list[tuple[int, np.ndarray, np.ndarray]] | None = []  # (seq, canvas-ready image, Hc)
        warm_up(self.refine_cfg)

    @classmethod
    def memory(cls, params: MosaicParams) -> None:
        """The canvas holds every frame so far: the runner checkpoints this stage."""
        return None

    def save(self, ended: str) -> None:
        """mosaic.png and transforms.jsonl of what is placed so far (progressive outputs, or at a stop)."""
        if self.params.output_dir:
            self.write_outputs(Path(self.params.output_dir), compare_too=False)

    def _failed(self, seq: int, stamp: int, source: str, reason: str) -> MosaicUpdate:
        self.count("failed")
        self.records.append({"seq": seq, "source": source, "H": None, "status": "failed", "reason": reason})
        return MosaicUpdate(seq=seq, stamp_ns=stamp, source=source, status="failed", reason=reason)

    def failed(self, seq: int, inputs: dict[str, Message], reason: str) -> MosaicUpdate:
        f = inputs.get("frame")
        return self._failed(seq, getattr(f, "stamp_ns", 0), getattr(f, "source", ""), reason)

    def process(self, seq: int, inputs: dict[str, Message]) -> Iterable[Output]:
        f = inputs["frame"]
        reg = f.registration
        img = image_of(f)
        P = None if reg.rectifier is None else np.asarray(reg.rectifier, np.float64).reshape(3, 3)
        if self.S is None:
            self.shape = img.shape[:2]
            self.scale = self.params.scale or min(1.0, 1024.0 / img.shape[1])
            self.S = np.diag([self.scale, self.scale, 1.0])
            if P is not None and self.params.frame == "level":
                self.S = self.S @ P / P[2, 2]  # a map: level, heading from the gyro, not frame 0's pose
        H, anchored = None, False
        if reg.status == "ok" and reg.reference_seq < 0 and not self.placed:
            H = np.eye(3)
        elif reg.status == "ok" and reg.reference_seq in self.placed:
            H = self.placed[reg.reference_seq] @ np.asarray(reg.H, np.float64).reshape(3, 3)
        if H is None and self.last is not None:  # re-anchor on the canvas from the last placement
            H, anchored = self.last, True
        if H is None:
            why = reg.reason if reg.status != "ok" else f"reference frame {reg.reference_seq} was not placed"
            yield "update", self._failed(seq, f.stamp_ns, f.source, f"registration failed: {why}")
            return
        H = H / H[2, 2]
        correction = 0.0
        self.since_refine += 1
        p: MosaicParams = self.params
        constrained = reg.status == "ok" and reg.model == "attitude"
        if not self.placed and P is not None:
            self.P0 = P
        if anchored or (p.refine != "none" and self.since_refine >= p.refine_every):
            on = "canvas" if anchored or p.refine == "canvas" or self.key is None else "keyframe"
            refined = self._refine(img, H, seq, anchored, P if constrained else None, on)
            if refined is not None:
                correction = corner_shift(self.S @ H, self.S @ refined, img.shape[:2])
                H = refined
                self.since_refine = 0
                self.count("reanchored" if anchored else "refined")
            elif not anchored and self.canvas is not None:
                self.count("unrefined")
            if anchored and refined is None:
                why = reg.reason if reg.status != "ok" else f"reference frame {reg.reference_seq} was not placed"
                yield "update", self._failed(seq, f.stamp_ns, f.source,
                                             f"registration failed ({why}) and the frame does not match the canvas")
                return
        problem = placement_problem(H, img.shape[:2])  # in frame 0's pixels: the gyro's level view may be wrong
        if problem:  # each pair was right, but the chain has turned the frame beyond what a flat map holds
            self.count("rejected_placement")
            yield "update", self._failed(seq, f.stamp_ns, f.source, problem)
            return
        self._paste(seq, img, H)
        self.placed[seq] = H
        self.last = H
        if p.refine == "keyframe" and (self.key is None or anchored or overlap_fraction(
                np.linalg.inv(self.key[1]) @ H, img.shape[:2]) < p.key_overlap):
            self.key = (grey(img), H, P)
            self.count("keyframes")
        self.count("placed")
        self.records.append({"seq": seq, "source": f.source, "H": H, "status": "ok",
                             "reason": "re-anchored on the canvas" if anchored else ""})
        assert self.canvas is not None and self.canvas.box is not None
        yield "update", MosaicUpdate(seq=seq, stamp_ns=f.stamp_ns, source=f.source, status="ok",
                                     H=[float(v) for v in H.ravel()], correction_px=round(correction, 4),
                                     canvas=list(self.canvas.box))
        if self.params.preview_every and self.counters["placed"] % self.params.preview_every == 0:
            yield "preview", self._preview(seq, f.stamp_ns)

    # ---- drift correction -------------------------------------------------------------------------
    def _canvas_view(self, shape: tuple[int, int], H: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """The canvas seen through placement ``H`` (grey, frame-sized) and where it is painted."""
        if self.canvas is None or self.canvas.box is None:
            return None
        assert self.S is not None
        h, w = shape
        Hc = self.S @ H
        x0, y0, x1, y1 = self.canvas.footprint(Hc, (h, w))
        m = 8
        box = (x0 - m, y0 - m, x1 + m, y1 + m)
        region, wgt = self.canvas.read(box)
        T = np.array([[1, 0, -box[0]], [0, 1, -box[1]], [0, 0, 1]], np.float64) @ Hc
        view = cv2.warpPerspective(region, T, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
        valid = cv2.warpPerspective((wgt > 0).astype(np.uint8), T, (w, h),
                                    flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP) > 0
        view = np.clip(np.rint(view), 0, 255).astype(np.uint8)
        if view.ndim == 3 and view.shape[2] == 1:
            view = view[..., 0]
        return grey(view), valid

    def _key_view(self, shape: tuple[int, int], H: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """The keyframe seen through placement ``H`` and where it covers the frame."""
        if self.key is None:
            return None
        key, Hk, _ = self.key
        h, w = shape
        M = np.linalg.inv(Hk) @ H  # frame pixels -> keyframe pixels
        view = cv2.warpPerspective(key, M, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
        valid = cv2.warpPerspective(np.ones_like(key), M, (w, h),
                                    flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP) > 0
        return view, valid

    def _refine(self, img: np.ndarray, H: np.ndarray, seq: int, anchored: bool, P: np.ndarray | None,
                on: Literal["canvas", "keyframe"]) -> np.ndarray | None:
        """``H`` corrected by registering the frame against the canvas or the keyframe seen through it; None
        if that fails or asks for an implausible correction. With the frame's gyro rectifier ``P`` the
        rotation stays the gyro's: the blocks fit scale and translation between the rectified frame and the
        rectified reference (the view's pixels are the keyframe's through M, or frame 0's through H)."""
        h, w = img.shape[:2]
        seen = self._canvas_view((h, w), H) if on == "canvas" else self._key_view((h, w), H)
        if seen is None or seen[1].mean() < 0.2:
            return None
        cfg = self.anchor_cfg if anchored else self.refine_cfg
        fixed = None
        if P is not None:
            if on == "keyframe" and self.key is not None and self.key[2] is not None:
                fixed = (self.key[2] @ np.linalg.inv(self.key[1]) @ H, P)
            elif on == "canvas" and self.P0 is not None:
                fixed = (self.P0 @ H, P)
            else:  # no reference rectifier: a small residual is nearly a scale and translation in pixels
                fixed = (np.eye(3), np.eye(3))
        res = register_pair(seen[0], grey(img), cfg, seed=seq, ref_valid=seen[1], rectify=fixed)
        if res.status != "ok":
            return None
        refined = H @ res.H
        refined /= refined[2, 2]
        if not anchored and corner_shift(H, refined, (h, w)) > self.params.max_correction:
            return None
        return refined

    def _paste(self, seq: int, img: np.ndarray, H: np.ndarray) -> None:
        p: MosaicParams = self.params
        assert self.S is not None
        if self.canvas is None:
            self.canvas = TiledCanvas(channels=1 if img.ndim == 2 else 3, tile=p.tile, freeze_after=p.freeze_after)
        Hc = self.S @ H
        s = self.scale
        if s < 1.0:  # shrink first (area filter) so the warp does not alias
            small = cv2.resize(img, (max(1, round(img.shape[1] * s)), max(1, round(img.shape[0] * s))),
                               interpolation=cv2.INTER_AREA)
            Hc = Hc @ np.diag([img.shape[1] / small.shape[1], img.shape[0] / small.shape[0], 1.0])
            img = small
        if img.ndim == 3 and self.canvas.channels == 1:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        elif img.ndim == 2 and self.canvas.channels == 3:
            img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        if p.adjust and self.kept is not None:
            if len(self.kept) < p.adjust_max_frames:
                self.kept.append((seq, img, Hc))
            else:
                self.kept = None  # too long a flight to keep every frame: no adjustment, said in finish()
        self._blend(img, Hc)

    def _blend(self, img: np.ndarray, Hc: np.ndarray) -> None:
        """Blend canvas-ready ``img`` (canvas scale and channels) in through ``Hc`` (its pixels -> canvas)."""
        p: MosaicParams = self.params
        assert self.canvas is not None
        key = img.shape[:2]
        if key not in self.weights:
            self.weights[key] = blend.weight_map(key, p.blend)
        x0, y0, patch, wpatch = self.canvas.warp(img, self.weights[key], Hc)
        if p.blend in ("overwrite", "average", "hat", "feather"):
            self.canvas.add(x0, y0, patch, wpatch, overwrite=p.blend == "overwrite")
            return
        box = (x0, y0, x0 + wpatch.shape[1], y0 + wpatch.shape[0])
        base, wbase = self.canvas.read(box)
        top = patch.astype(np.float32).reshape(base.shape)
        inside = wpatch > 0
        if p.blend == "contrast":
            top *= blend.gain(top, base, inside & (wbase > 0))
            self.canvas.add(x0, y0, top, wpatch)
            return
        painted = wbase > 0
        mask = np.where(inside, np.where(painted, wpatch / np.maximum(wpatch + wbase, 1e-6), 1.0), 0.0)
        base = np.where(painted[..., None], base, top)    # no black from unpainted canvas in the bands
        top = np.where(inside[..., None], top, base)
        out = blend.multiband(base, top, mask.astype(np.float32), p.bands)
        self.canvas.write(x0, y0, np.clip(out, 0, 255), np.maximum(wbase, wpatch), inside)

    def _preview(self, seq: int, stamp: int) -> MosaicPreview:
        assert self.canvas is not None and self.S is not None
        self._gauges()
        img, r = self.canvas.thumbnail(self.params.preview_width)
        s = min(1.0, self.params.preview_width / img.shape[1])
        if s < 1.0:
            img = cv2.resize(img, (max(1, round(img.shape[1] * s)), max(1, round(img.shape[0] * s))),
                             interpolation=cv2.INTER_AREA)
        return MosaicPreview(seq=seq, stamp_ns=stamp, image=from_array(img, "jpeg", 80),
                             scale=float(s * r * self.scale))

    def _gauges(self) -> None:
        """Canvas size in the counters: tiles, frozen tiles and KiB held."""
        assert self.canvas is not None
        self.counters["canvas_tiles"] = self.canvas.tiles()
        self.counters["canvas_frozen_tiles"] = len(self.canvas.frozen)
        self.counters["canvas_kib"] = self.canvas.memory_bytes() // 1024

    def finish(self) -> Iterable[Output]:
        if self.params.adjust:
            self._adjust()
        if self.canvas is not None:
            self._gauges()
        if self.params.output_dir:
            self.write_outputs(Path(self.params.output_dir))
        return ()

    def _adjust(self) -> None:
        """Loop closure (``stages.mosaic.adjust``): match every overlapping pair of kept frames, solve one
        small homography per frame, correct the placements and render the canvas again."""
        if self.kept is None:
            self.count("adjust_skipped")
            self.ctx.log(f"mosaic.adjust: more than {self.params.adjust_max_frames} frames "
                         "(mosaic.adjust_max_frames); the mosaic is not adjusted")
            return
        if len(self.kept) < 2 or self.S is None:
            return
        seqs, imgs, A = [k[0] for k in self.kept], [k[1] for k in self.kept], [k[2] for k in self.kept]
        kps = [features.detect(grey(img)) for img in imgs]
        found = []
        for i, j in adjust.overlapping_pairs(A, imgs[0].shape[:2], 0.1):
            pts = adjust.pair_points(kps[i], kps[j], A[i], A[j], imgs[0].shape[1])
            if pts is not None:
                found.append((i, j, *pts))
        self.count("adjust_pairs", len(found))
        C = adjust.solve_corrections(len(A), found)
        assert self.canvas is not None  # frames were kept, so they were pasted
        self.canvas = TiledCanvas(channels=self.canvas.channels, tile=self.params.tile,
                                  freeze_after=self.params.freeze_after)
        moved = 0.0
        for seq, img, a, c in zip(seqs, imgs, A, C):
            self._blend(img, c @ a)
            moved = max(moved, corner_shift(a, c @ a, img.shape[:2]))
            H = np.linalg.inv(self.S) @ c @ self.S @ self.placed[seq]
            self.placed[seq] = H / H[2, 2]
        for r in self.records:
            if r["H"] is not None:
                r["H"] = self.placed[r["seq"]]
        self.counters["adjust_moved_px"] = round(moved)

    @classmethod
    def preflight(cls, params: MosaicParams) -> None:
        if params.compare_with and not (Path(params.compare_with) / "transforms.jsonl").is_file():
            raise ValueError(f"mosaic.compare_with {params.compare_with}: no transforms.jsonl there; give the "
                             "folder of an earlier run")

    def write_outputs(self, out: Path, compare_too: bool = True) -> None:
        """mosaic.png and transforms.jsonl (H: frame pixel -> mosaic.png pixel, row-major), each replaced
        atomically (a reader never sees half a file), and compare.png with ``compare_with``."""
        out.mkdir(parents=True, exist_ok=True)
        box = self.canvas.box if self.canvas and self.canvas.box else (0, 0, 1, 1)
        S = self.S if self.S is not None else np.eye(3)
        T = np.array([[1, 0, -box[0]], [0, 1, -box[1]], [0, 0, 1]], np.float64) @ S
        lines = []
        for r in self.records:
            H = None if r["H"] is None else [round(float(v), 9) for v in (T @ r["H"]).ravel()]
            lines.append(json.dumps({"seq": r["seq"], "source": r["source"], "H": H, "status": r["status"],
                                     "reason": r["reason"]}) + "\n")
        img = self.canvas.render() if self.canvas else np.zeros((1, 1, 3), np.uint8)
        _write_png(out / "mosaic.png", img)
        tmp = out / ".transforms.jsonl.tmp"
        tmp.write_text("".join(lines))
        os.replace(tmp, out / "transforms.jsonl")
        if compare_too and self.params.compare_with and self.shape is not None:
            self._write_comparison(out, img, {r["seq"]: T @ r["H"] for r in self.records if r["H"] is not None})

    def _write_comparison(self, out: Path, img: np.ndarray, placed: compare.Placements) -> None:
        """compare.png: the earlier run (A) and this one (B), the frames placed furthest apart outlined."""
        other = Path(self.params.compare_with)
        earlier = {}
        for line in (other / "transforms.jsonl").read_text().splitlines():
            rec = json.loads(line)
            if rec["H"] is not None:
                earlier[rec["seq"]] = np.reshape(rec["H"], (3, 3))
        a_img = cv2.imread(str(other / "mosaic.png"))
        if a_img is None:
            self.ctx.log(f"mosaic.compare_with: cannot read {other / 'mosaic.png'}; no compare.png")
            return
        shifts = compare.placement_shifts(earlier, placed, self.shape)
        moved = [s for s, d in shifts.items() if d > 1.0]
        worst = sorted(moved, key=lambda s: -shifts[s])[:5]
        self.counters["compare_moved"] = len(moved)
        self.counters["compare_max_px"] = round(max(shifts.values(), default=0.0))
        label_b = (f"B: this run; {len(moved)} of {len(shifts)} frames placed > 1 px apart"
                   + (f", the {len(worst)} worst outlined (up to {shifts[worst[0]]:.1f} px)" if worst else ""))
        pic = compare.side_by_side(a_img, img, earlier, placed, self.shape, worst, (f"A: {other}", label_b))
        _write_png(out / "compare.png", pic)


def _write_png(path: Path, img: np.ndarray) -> None:
    """Write a PNG atomically: to a temporary name beside it, then rename."""
    tmp = path.with_name(f".{path.stem}.tmp.png")
    if not cv2.imwrite(str(tmp), img):
        raise OSError(f"cannot write {path}")
    os.replace(tmp, path)
