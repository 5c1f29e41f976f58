"""mosaic stage adapter: places each fused frame by chaining its registration, refines the placement
against the last keyframe, keeps the keyframe graph optimised, blends, publishes where each frame went (and
when the graph moves earlier frames, a revision), and writes mosaic.png and transforms.jsonl.

Drift: chained pairwise transforms accumulate error. Every ``refine_every`` frames (and always after a
failure) the frame is registered against the last keyframe (or the canvas) seen through its predicted
placement. Keyframes are the nodes of a pose graph (``stages.mosaic.graph``): every frame is placed
relative to its keyframe, consecutive keyframes are tied by their registration and every keyframe by
keypoint matches to each earlier one its footprint overlaps (``stages.mosaic.loops``: a survey's next line,
a racetrack's next lap). After each new keyframe the graph is solved over a window of recent keyframes plus
whatever a new loop spans; frames whose keyframe moved get their new placement in a MosaicRevision, and
the canvas tiles under keyframes now more than ``revise_px`` from where they are painted are painted again.
The loop matching and the solve of a keyframe run on a worker thread beside the next ``keyframe_lag`` frames
(placed on the keyframe where it was, moved with it once the solve is taken in at a seq fixed by the input), so
a frame's update does not wait for them and the outputs do not depend on the thread's timing.
For that each keyframe keeps a submap: its frames blended in its own pixels (weighted sums and weights, in
frozen compressed tiles once the next keyframe starts; in the gyro's level map, in its level view's pixels:
an oblique keyframe's own cannot hold the ground beyond its horizon line that a later frame sees), so a
repaint composites the same frames, with the same weights, as the live pastes did, at the placements the
revisions publish; at the end every keyframe that moved at all is painted again, so mosaic.png and
transforms.jsonl describe the same map. A frame whose registration failed is not pasted; the next good frame
is re-anchored against the canvas.

Placements are in frame 0's pixels; the canvas sees them through ``S``. With the gyro (registrations that
carry a rectifier) and ``frame=level``, ``S`` includes frame 0's rectifier: the mosaic is the ground as a
level camera with the world's heading sees it, a map rather than frame 0's banked, pitched view; the graph
then corrects keyframes by a scale and shift in that level map, the rotation staying the gyro's. A gyro whose
mounting the register stage estimates reaches the frames only from the fit's adoption on: the first registration
it reaches brings frame 0's rectifier, that frame's placement is levelled to it (``_levelled``), and every later
one is held level by the gyro (the canvas stays frame 0's pixels). Without the
gyro and with ``focal_px``, the graph also holds every keyframe and every frame placed on one to a calibrated
view of one ground plane (``stages.mosaic.graph``), which removes the chain's slow projective bend."""
from __future__ import annotations

import json
import os
from collections import OrderedDict
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Iterator, Literal

import cv2
import msgspec
import numpy as np

from pipeline.params import default_of
from pipeline.stage import Output, Stage
from schemas import FusedFrame, MosaicPreview, MosaicUpdate
from schemas.messages import Message, MosaicRevision
from stages.geometry import grey, in_front, intrinsics, matrix_list, turn_deg
from stages.imagemsg import from_array, image_of
from stages.mosaic import blend, canvas, compare, loops
from stages.mosaic.blend import multiband
from stages.mosaic.compare import corner_shift
from stages.mosaic.canvas import TiledCanvas
from stages.mosaic.graph import Edge, PoseGraph, SolveReport
from stages.register import horizon, photometric
from stages.register.globalmotion import fit_least_squares
from stages.register.core import (Prepared, RegisterConfig, held_top, motion_problem, overlap_fraction,
                                  placement_problem, prepare, register_pair, source_seed, warm_up)


SIGMA_BLOCKS = 0.1      # px at 480 wide (block registration's working width): its points' error (simulator)
SIGMA_KEYPOINTS = 0.5   # px at 1024 wide (where keypoints are detected): keypoint matches' error
MIN_ECC_RHO = 0.5  # a photometric refinement whose overlap correlates less is not trusted (the blocks decide)
SUBMAP_CACHE_BYTES = 384 << 20  # complete submaps kept decoded for repaints (the most recently used first)
ADDITIVE = ("overwrite", "average", "hat", "feather")  # blends that paint each pixel on its own


@dataclass
class KeyframeWork:
    """A new keyframe's loop matching and graph solve, running beside the frames after it (``keyframe_lag``):
    those frames are placed on the keyframe where it was (``base``); the solve's result is taken in at a
    point fixed by the input alone (see ``MosaicStage._settle``), so outputs do not depend on thread timing."""

    node: int
    due: int                        # the first seq that waits for it
    base: np.ndarray                # the keyframe's placement before the solve
    views: list[np.ndarray] = field(default_factory=list)  # add_view calls held until the solve is in
    future: Future | None = None
    result: tuple[SolveReport, dict[str, int]] | None = None


class MosaicParams(msgspec.Struct, forbid_unknown_fields=True):
    blend: Literal["overwrite", "average", "hat", "feather", "contrast", "multiband"] = "feather"
    scale: float = 0.0              # output pixels per frame pixel; 0: 1, or less so a frame is <= 1024 wide
    output_dir: str = ""
    preview_every: int = 25
    preview_width: int = 640        # previews at most this wide and twice this high
    tile: int = default_of(TiledCanvas, "tile")
    freeze_after: int = 100         # pastes after which an untouched tile is frozen (compressed); 0: never
    frame: Literal["level", "first"] = "level"  # the canvas: the gyro's level view of frame 0, or its pixels
    refine: Literal["keyframe", "canvas", "none"] = "keyframe"
    refine_every: int = 1
    key_overlap: float = 0.6        # a frame overlapping the keyframe less than this becomes the keyframe
    key_turn: float = 20.0          # deg; so does a frame turned further than this from it (0: never)
    max_correction: float = 25.0    # px; a larger correction is not trusted, unless only it correlates
    refine_fit: Literal["ecc", "blocks"] = "ecc"  # refinement: photometric (ECC), the blocks where it fails
    adjust: bool = False            # a survey: every frame a keyframe, the whole graph solved again at the end
    loop_overlap: float = 0.15      # keyframes whose footprints overlap this much are matched (graph edges)
    loop_limit: int = 6             # at most this many earlier keyframes matched per new keyframe
    loop_gap: int = 3               # only keyframes this many back or more (the chain ties nearer ones)
    window: int = 8                 # keyframes re-solved after each new one (plus what a new loop spans)
    loop_span: int = 64             # a loop re-solves at most this many keyframes back (bounds a solve)
    revise_px: float = 1.0          # canvas px; a keyframe moved further has its tiles painted again
    focal_px: float = 0.0           # > 0 (no gyro): the camera's focal length; keyframes are held to views of a plane
    keyframe_lag: int = 8           # a keyframe's loop matching and solve run beside this many frames; 0: at once
    compare_with: str = ""          # an earlier run's folder: compare.png, A/B with its mosaic
    bands: int = default_of(multiband, "levels")  # multiband levels

    def __post_init__(self) -> None:
        if not 0 <= self.scale <= 4:
            raise ValueError("mosaic.scale must be in [0, 4] (0 = automatic)")
        if self.refine_every < 1 or self.tile < 32:
            raise ValueError("mosaic.refine_every must be >= 1 and mosaic.tile >= 32")
        if not 0 <= self.focal_px < 1e6:
            raise ValueError("mosaic.focal_px must be >= 0 (0: unknown)")
        if not 0 <= self.key_turn <= 180:
            raise ValueError("mosaic.key_turn must be in [0, 180] degrees (0: keyframes by overlap alone)")
        if self.keyframe_lag < 0:
            raise ValueError("mosaic.keyframe_lag must be >= 0 (0: each keyframe's solve before the next frame)")
        if min(self.window, self.loop_span, self.loop_gap) < 1 or self.loop_limit < 0 or self.revise_px < 0 \
                or not 0 < self.loop_overlap < 1:
            raise ValueError("mosaic.window, mosaic.loop_span and mosaic.loop_gap must be >= 1, mosaic.loop_limit "
                             "and mosaic.revise_px >= 0, mosaic.loop_overlap in (0, 1)")


class MosaicStage(Stage):
    name = "mosaic"
    Params = MosaicParams
    role = "sink"
    inputs = {"frame": FusedFrame}
    outputs = {"update": MosaicUpdate, "revision": MosaicRevision, "preview": MosaicPreview}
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
        self.weights: dict[tuple[tuple[int, int], int], np.ndarray] = {}
        self.top = 0.0                                # the pasted frame's sky: that fraction of its rows
        self.since_refine = 0
        self.key: tuple[np.ndarray, np.ndarray, np.ndarray | None] | None = None  # grey, placement, rectifier
        self.P0: np.ndarray | None = None             # the first frame's gyro rectifier (model attitude)
        self.refine_cfg = RegisterConfig(coarse_range=0)   # small residual: no coarse search
        self.anchor_cfg = RegisterConfig()                 # after a failure: anything may have happened
        # two reduced keyframes' blocks, started from their keypoint fit: no keypoints again, at a coarser scale
        self.loop_cfg = RegisterConfig(coarse_range=0, features=False)
        self.graph: PoseGraph | None = None           # keyframe graph (refine=keyframe)
        self.key_node = -1                            # the current keyframe's node
        self.key_seq: list[int] = []                  # node -> its frame's seq
        self.key_points: list[loops.Keypoints] = []   # node -> keypoints (frame pixels); none until needed:
        self.undescribed: set[int] = set()            # the nodes not described yet
        self.key_grey: list[np.ndarray] = []          # node -> grey pixels at most 480 wide (for blocks)
        self.key_full: dict[int, np.ndarray] = {}     # node -> its full grey while not described (if wider)
        self.key_future: dict[int, Future] = {}       # node -> its keypoints, being described (a survey)
        self.describer: ThreadPoolExecutor | None = None  # a survey's descriptions: one more worker thread
        self.work: KeyframeWork | None = None         # the newest keyframe's graph work, while not taken in
        self.pool: ThreadPoolExecutor | None = None   # its one worker thread
        self.submaps: list[TiledCanvas] = []          # node -> its frames blended in its pixels (key_pre)
        self.key_pre: list[np.ndarray] = []           # node -> its submap's pixels -> frame pixels
        self.painted: list[np.ndarray] = []           # node -> the placement its submap is painted at
        self.settled: list[np.ndarray] = []           # node -> its placement as last taken in from the graph
        #   (``_moved``): what a repaint paints at, while the worker may be solving the graph's own
        self.members: dict[int, list[int]] = {}       # node -> seqs placed relative to it
        self.relative: dict[int, tuple[int, np.ndarray]] = {}  # seq -> (node, frame pixels -> node pixels)
        self.record_at: dict[int, int] = {}           # seq -> index in records
        self.last_seq, self.last_stamp = -1, 0
        self.decoded: OrderedDict[int, tuple[np.ndarray, np.ndarray]] = OrderedDict()  # see _submap_pixels
        self.stale: set[tuple[int, int]] = set()      # canvas tiles to paint again before it is read (_repaint)
        self.painter: ThreadPoolExecutor | None = None  # pastes of an additive blend, beside the next frame
        self.pasting: list[Future] = []               # this frame's pastes (``_later``) ...
        self.pasted: list[Future] = []                # ... and the previous frame's, not yet waited for
        self.last_view: tuple[tuple, tuple[np.ndarray, np.ndarray], dict[RegisterConfig, Prepared]] | None = None
        warm_up(self.refine_cfg)
        canvas.warm_up()

    @classmethod
    def memory(cls, params: MosaicParams) -> None:
        """The canvas holds every frame so far: the runner checkpoints this stage."""
        return None

    def snapshot(self) -> dict:
        """The state without the decoded submaps (a cache: the frozen submaps hold the same pixels) and the
        last canvas view's preparation (a cache too)."""
        self._drain()
        if self.work is not None and self.work.future is not None:  # the keyframe work's result, not applied
            self.work.result, self.work.future = self.work.future.result(), None
        for k in list(self.key_future):  # the worker is idle now: nothing else reads them
            self._keypoints(k)
        state = super().snapshot()
        state["decoded"] = OrderedDict()
        state["last_view"] = None
        state["pool"] = state["describer"] = state["painter"] = None
        return state

    def close(self) -> None:
        try:
            self._drain()
        finally:  # a failed paste re-raised here must not leave the pools' threads behind
            for pool in (self.pool, self.describer, self.painter):
                if pool is not None:
                    pool.shutdown(wait=True, cancel_futures=True)

    def save(self, ended: str) -> None:
        """mosaic.png and transforms.jsonl of what is placed so far (progressive outputs, or at a stop: then
        with the last keyframe's solve taken in and the tiles waiting for a repaint painted)."""
        try:
            self._drain()
            if ended == "interrupted" and self.graph is not None:
                if self.work is not None:
                    self._settle()
                self._flush()
        except Exception as e:  # a stop after a failure: the files still show what was painted
            self.ctx.log(f"the map is saved as it stands: {type(e).__name__}: {e}")
        if self.params.output_dir:
            self.write_outputs(Path(self.params.output_dir), compare_too=False)

    def _failed(self, seq: int, stamp: int, source: str, reason: str) -> MosaicUpdate:
        self.count("failed")
        self.record_at[seq] = len(self.records)
        self.records.append({"seq": seq, "source": source, "H": None, "status": "failed", "reason": reason})
        return MosaicUpdate(seq=seq, stamp_ns=stamp, source=source, status="failed", reason=reason)

    def failed(self, seq: int, inputs: dict[str, Message], reason: str) -> MosaicUpdate:
        f = inputs.get("frame")
        return self._failed(seq, getattr(f, "stamp_ns", 0), getattr(f, "source", ""), reason)

    def process(self, seq: int, inputs: dict[str, Message]) -> Iterable[Output]:
        self.pasted += self.pasting  # the last frame's pastes run on beside this one (``_later``)
        self.pasting = []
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
        chained = reg.status == "ok" and (reg.reference_seq < 0 and not self.placed or reg.reference_seq in self.placed)
        if self.work is not None and (seq >= self.work.due or not chained):  # due, or a re-anchor on the canvas
            revision = self._settle()
            if revision is not None:
                yield "revision", revision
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
        before, correction = H, 0.0
        self.since_refine += 1
        p: MosaicParams = self.params
        constrained = reg.status == "ok" and reg.model == "attitude"
        if not self.placed and P is not None:
            self.P0 = P
        elif constrained and self.P0 is None and reg.first_rectifier is not msgspec.UNSET and not anchored:
            H, correction = self._levelled(H, P, np.asarray(reg.first_rectifier, np.float64).reshape(3, 3),
                                           img.shape[:2])
        seed = source_seed(f.source or f"#{seq}")  # not the seq: a bad file before it must not change it
        g = grey(img)
        cur = prepare(g, self.refine_cfg)  # once: every registration of the frame and its ground top use it
        # a survey's every photo becomes a keyframe its loops will need described: that starts now, beside the
        # rest (``describe`` is a pure function of the pixels: when it runs changes nothing)
        described = None
        if p.adjust and p.refine == "keyframe":
            if self.describer is None:
                self.describer = ThreadPoolExecutor(1, thread_name_prefix="mosaic-describe")
            described = self.describer.submit(loops.describe, g)
        # in a survey every photo is a keyframe, so a photo's keyframe is usually the photo the register stage
        # matched it to: without the gyro, refining would match that pair again, no finer (320-480 px wide) and
        # with worse seams (bench/results/seams.md, 2026-12-25); the loop edges and the final solve place the
        # survey. With the gyro the refinement is another fit (the better-correlated of two), and it stays.
        again = p.adjust and not constrained and self.key is not None \
            and reg.reference_seq == self.key_seq[self.key_node]
        if again and not anchored:
            self.count("refine_same_pair_skipped")
        if anchored or (p.refine != "none" and self.since_refine >= p.refine_every and not again):
            on = "canvas" if anchored or p.refine == "canvas" or self.key is None else "keyframe"
            refined = self._refine(cur, H, seed, anchored, P if constrained else None, on)
            if refined is not None:
                correction = corner_shift(self.S @ before, self.S @ refined, img.shape[:2])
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
        # an oblique view is placed by its ground part, sky never pasted (at full size: the prepared one's top
        # is the working-size frame's)
        top = cur.top if cur.work is g else horizon.ground_top(g)
        # an oblique view's far ground, towards its horizon, may stretch without bound: keep the rows the map
        # holds, judged where they are painted (the gyro's level map stretches frame 0's far ground too)
        Hc = in_front(self.S @ H, img.shape[:2])
        held = held_top(Hc, img.shape[:2], top=top)
        problem = placement_problem(Hc, img.shape[:2], top=top if held < 0 else held)
        self.top = max(held, 0.0) / img.shape[0]
        if problem:  # each pair was right, but the chain has turned the frame beyond what a flat map holds
            self.count("rejected_placement")
            if P is None:  # what to do about it
                problem += "; without the gyro the map is frame 0's view, with it (register.model=attitude) " \
                           "the level ground"
            yield "update", self._failed(seq, f.stamp_ns, f.source, problem)
            return
        # a re-anchored placement was matched against the canvas itself: the flight's motion does not judge it;
        # in the gyro's level map the rotation is the gyro's, so the motion judged is what it does not explain
        level = P is not None and self.P0 is not None and p.frame == "level"
        jump = "" if anchored else motion_problem(self._view(H, P) if level else H, self._recent(level=level),
                                                  img.shape[:2])
        if jump:
            self.count("rejected_motion")
            yield "update", self._failed(seq, f.stamp_ns, f.source, jump)
            return
        keyframe = p.refine == "keyframe" and (self.key is None or anchored or p.adjust
                                               or self._leaves_key(H, img.shape[:2], turns=not constrained))
        if keyframe and self.work is not None:  # the graph must be solved first: H moves with the keyframe
            node, base = self.work.node, self.work.base
            revision = self._settle()
            if revision is not None:
                yield "revision", revision
            assert self.graph is not None
            H = self.graph.H[node] @ np.linalg.inv(base) @ H
            H = H / H[2, 2]
        try:
            ready, pre = self._paste(img, H)
        except canvas.OversizePatch as e:  # nothing was painted
            self.count("rejected_placement")
            yield "update", self._failed(seq, f.stamp_ns, f.source, f"placement cannot be painted: {e}")
            return
        self.placed[seq] = H
        self.last, self.last_seq, self.last_stamp = H, seq, f.stamp_ns
        self.count("placed")
        self.record_at[seq] = len(self.records)
        self.records.append({"seq": seq, "source": f.source, "H": H, "status": "ok",
                             "reason": "re-anchored on the canvas" if anchored else "", "P": P})
        assert self.canvas is not None and self.canvas.box is not None
        yield "update", MosaicUpdate(seq=seq, stamp_ns=f.stamp_ns, source=f.source, status="ok",
                                     H=matrix_list(H), correction_px=round(correction, 4),
                                     canvas=list(self.canvas.box))
        if p.refine == "keyframe":
            revision = None
            if keyframe:
                self.key = (g, H, P)
                self.count("keyframes")
                revision = self._add_keyframe(seq, cur, H, ready, pre, seed, described)
            else:
                node = self.key_node
                assert self.graph is not None
                # while the keyframe's solve runs, its frames are placed on it where it was
                Hk = self.graph.H[node] if self.work is None else self.work.base
                self.relative[seq] = (node, np.linalg.inv(Hk) @ H)
                self.members[node].append(seq)
                if self.graph.K is not None and self.work is not None:
                    self.work.views.append(self.relative[seq][1])  # the graph is the worker's until settled
                elif self.graph.K is not None:
                    self.graph.add_view(node, self.relative[seq][1])
                self._paste_local(node, ready, np.linalg.inv(self.key_pre[node]) @ self.relative[seq][1] @ pre)
            if revision is not None:
                yield "revision", revision
        if self.params.preview_every and self.counters["placed"] % self.params.preview_every == 0:
            yield "preview", self._preview(seq, f.stamp_ns)

    def _leaves_key(self, H: np.ndarray, shape: tuple[int, int], turns: bool) -> bool:
        """Whether the frame (of ``shape``) placed at ``H`` is to be the next keyframe: it overlaps the keyframe
        less than ``key_overlap``, or (``turns``: its refinement fits a homography, not the gyro's constrained
        scale and shift) it has turned more than ``key_turn`` from it. A frame is refined against the
        keyframe seen through its placement, and that view degrades as the turn grows even while the overlap
        stays: resampled at the angle, and the overlap a shrinking central patch from which the fit
        extrapolates to the corners (with the true view, a turning flight's frame is refined 0.07 px off at
        24 deg, 1.0 px at 29 deg, 2.7 px at 40 deg; bench/results/mosaic.md, 2026-12-21). A camera turning on
        the spot (rotate.mjpeg) keeps one keyframe for its whole turn otherwise. With the gyro the blocks fit
        only a scale and shift, nothing to extrapolate, and more keyframes only chain more edges (300-frame
        flapping flights end 0.9-1.3 px off instead of 0.1-0.8)."""
        assert self.key is not None
        M = np.linalg.inv(self.key[1]) @ H
        p: MosaicParams = self.params
        return overlap_fraction(M, shape) < p.key_overlap or (turns and 0 < p.key_turn < turn_deg(M, shape))

    def _recent(self, n: int = 8, level: bool = False) -> list[np.ndarray]:
        """The last ``n`` + 1 placements (oldest first) among the last 64 records; with ``level``, of the
        frames with a gyro rectifier, as their level views (``_view``)."""
        out = [self._view(r["H"], r["P"]) if level else r["H"] for r in reversed(self.records[-64:])
               if r["H"] is not None and (r.get("P") is not None or not level)][: n + 1]
        return out[::-1]

    @staticmethod
    def _view(H: np.ndarray, P: np.ndarray) -> np.ndarray:
        """Placement ``H`` of a frame whose gyro rectifier is ``P`` as its level view's (level-view pixels ->
        frame 0's pixels): between two of them the motion is the level views' scale and shift, the gyro's
        rotation taken out."""
        return H @ np.linalg.inv(P)

    # ---- drift correction -------------------------------------------------------------------------
    def _canvas_view(self, shape: tuple[int, int], H: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """The canvas seen through placement ``H`` (grey, frame-sized) and where it is painted. The last one
        is kept while the canvas stays as it is: a flight lost for a while (frames failed, nothing pasted) is
        re-anchored frame after frame through the same last placement, so the view, its preparation and its
        keypoints (``_prepared``) are the same each time."""
        if self.canvas is None or self.canvas.box is None:
            return None
        assert self.S is not None
        self._drain()
        self._flush()
        h, w = shape
        Hc = self.S @ H
        key = (self.canvas.version, Hc.tobytes(), (h, w))
        if self.last_view is not None and self.last_view[0] == key:
            return self.last_view[1]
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
        self.last_view = (key, (grey(view), valid), {})
        return self.last_view[1]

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

    def _refine(self, cur: Prepared, H: np.ndarray, seed: int, anchored: bool, P: np.ndarray | None,
                on: Literal["canvas", "keyframe"]) -> np.ndarray | None:
        """``H`` corrected by registering the frame against the canvas or the keyframe seen through it; None
        if that fails or asks for an implausible correction. With refine_fit ecc and no re-anchor, the frame
        and the view band-passed, photometrically (``photometric.align``), by the blocks if that fails. With the
        frame's gyro rectifier ``P`` the rotation stays the gyro's: only the scale and translation between the
        rectified frame and the rectified reference are fitted (the view's pixels are the keyframe's through M,
        or frame 0's through H), to the photometric fit's points (``_constrained``) and by the blocks, and the
        fit whose overlap correlates better (``photometric.correlation``) stands. A correction beyond
        ``max_correction`` stands only where the overlap correlates above ``MIN_ECC_RHO`` as corrected, with at
        most half the decorrelation (1 - correlation) it has as predicted."""
        h, w = cur.grey.shape
        seen = self._canvas_view((h, w), H) if on == "canvas" else self._key_view((h, w), H)
        if seen is None or seen[1].mean() < 0.2:
            return None
        cfg = self.anchor_cfg if anchored else self.refine_cfg
        fixed = None
        if P is not None:
            if on == "keyframe" and self.key is not None and self.key[2] is not None:
                fixed = (self.key[2] @ np.linalg.inv(self.key[1]) @ H, P)
            elif self.P0 is not None:  # the canvas, or a keyframe without its own rectifier: frame 0's level view
                fixed = (self.P0 @ H, P)
            else:  # no reference rectifier: a small residual is nearly a scale and translation in pixels
                fixed = (np.eye(3), np.eye(3))
        correction, view, band = None, None, None
        if self.params.refine_fit == "ecc" and not anchored:
            view, band = photometric.filtered(*seen), photometric.filtered(cur.grey)
            found = photometric.align(view, band, np.eye(3))
            if found is not None and found[1] >= MIN_ECC_RHO:
                correction = found[0] if fixed is None else self._constrained(found[0], fixed, seen[1])
            if correction is None:
                self.count("refine_ecc_failed")
        if correction is None or fixed is not None:
            # with the gyro both fits have its rotation and four degrees of freedom: the one whose overlap
            # correlates better stands (without it, ECC's homography is that correlation's optimum already)
            ref = self._prepared(cfg) if on == "canvas" else seen[0]
            base = np.linalg.inv(self.key[1]) @ H if on == "keyframe" and self.key is not None else None
            res = register_pair(ref, cur, cfg, seed=seed, ref_valid=seen[1], rectify=fixed, base=base)
            if correction is None:
                if res.status != "ok":
                    return None
                correction = res.H
            elif res.status == "ok" and band is not None and view is not None and \
                    photometric.correlation(view, band, res.H) > photometric.correlation(view, band, correction):
                correction = res.H
                self.count("refine_blocks_chosen")
        refined = H @ correction
        refined /= refined[2, 2]
        if not anchored and corner_shift(H, refined, (h, w)) > self.params.max_correction:
            # too large to trust, unless the overlap says the prediction was wrong and the correction right
            # (the pair the register stage chained was off: glinting water, a feature fit on grazing ground)
            if view is None or band is None:
                return None
            predicted = photometric.correlation(view, band, np.eye(3))
            corrected = photometric.correlation(view, band, correction)
            if corrected < MIN_ECC_RHO or 1 - corrected > (1 - predicted) / 2:
                return None
            self.count("refined_beyond_limit")
        return refined

    @staticmethod
    def _constrained(C: np.ndarray, fixed: tuple[np.ndarray, np.ndarray], valid: np.ndarray) -> np.ndarray | None:
        """Photometric correction ``C`` (frame pixels -> view pixels) held to the gyro's rotation: the scale and
        translation (least squares over a grid of the frame's points that land where the view holds image)
        between the rectified frame (``fixed[1]``) and the rectified view (``fixed[0]``), as the blocks fit it;
        None if too few points land there."""
        h, w = valid.shape
        grid = np.stack(np.meshgrid(np.linspace(0, w - 1, 9), np.linspace(0, h - 1, 9)), -1).reshape(1, -1, 2)
        seen = cv2.perspectiveTransform(grid, C)[0]
        x, y = np.rint(seen[:, 0]).astype(int), np.rint(seen[:, 1]).astype(int)
        inside = (x >= 0) & (x < w) & (y >= 0) & (y < h)
        inside[inside] = valid[y[inside], x[inside]]
        if inside.sum() < 8:
            return None
        pts = grid[0, inside]
        src = cv2.perspectiveTransform(pts[None], fixed[1])[0]
        dst = cv2.perspectiveTransform(seen[None, inside], fixed[0])[0]
        # each point weighed by the inverse of the rectifier's area stretch there: the fit weighs image pixels,
        # not the far ground that a tilted view's level map magnifies
        stretch = abs(np.linalg.det(fixed[1])) / np.abs(fixed[1][2, :2] @ pts.T + fixed[1][2, 2]) ** 3
        A = fit_least_squares("scale_translation", src, dst, 1.0 / stretch)
        out = np.linalg.inv(fixed[0]) @ A @ fixed[1]
        return out / out[2, 2]

    def _levelled(self, H: np.ndarray, P: np.ndarray, P0: np.ndarray, shape: tuple[int, int]
                  ) -> tuple[np.ndarray, float]:
        """The first frame the gyro reaches after its mounting was estimated (frame 0's rectifier ``P0`` comes
        with it): its placement ``H`` chained without the gyro holds the chain's tilt error, which the gyro
        would then keep for the rest of the flight. It is replaced by the nearest placement the gyro allows,
        ``P0^-1 A P`` with ``A`` the scale and translation (as model ``attitude`` fits them; least squares over
        a grid of the frame's points) between the frame's level view and where ``H`` puts it in frame 0's. From
        now on frame 0's level view is known (``P0``). Returns the placement and how far it moved the corners
        (canvas pixels)."""
        assert self.S is not None
        h, w = shape
        grid = np.stack(np.meshgrid(np.linspace(0, w, 5), np.linspace(0, h, 5)), -1).reshape(1, -1, 2)
        src = cv2.perspectiveTransform(grid, P)[0]
        dst = cv2.perspectiveTransform(grid, P0 @ H)[0]
        levelled = np.linalg.inv(P0) @ fit_least_squares("scale_translation", src, dst) @ P
        levelled /= levelled[2, 2]
        self.P0 = P0
        shift = corner_shift(self.S @ H, self.S @ levelled, shape)
        self.count("onset_levelled")
        self.counters["onset_levelled_px"] = round(shift)
        return levelled, shift

    def _prepared(self, cfg: RegisterConfig) -> Prepared:
        """The last canvas view (``_canvas_view``) prepared for registration with ``cfg``, once per view."""
        assert self.last_view is not None
        if cfg not in self.last_view[2]:
            self.last_view[2][cfg] = prepare(self.last_view[1][0], cfg)
        return self.last_view[2][cfg]

    def _paste(self, img: np.ndarray, H: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Blend frame ``img`` in at placement ``H``: (the canvas-ready image, its pixels -> frame pixels)."""
        p: MosaicParams = self.params
        assert self.S is not None
        if self.canvas is None:
            self.canvas = TiledCanvas(channels=1 if img.ndim == 2 else 3, tile=p.tile, freeze_after=p.freeze_after)
        pre = np.eye(3)
        s = self.scale
        if s < 1.0:  # shrink first (area filter) so the warp does not alias
            small = cv2.resize(img, (max(1, round(img.shape[1] * s)), max(1, round(img.shape[0] * s))),
                               interpolation=cv2.INTER_AREA)
            pre = np.diag([img.shape[1] / small.shape[1], img.shape[0] / small.shape[0], 1.0])
            img = small
        if self.canvas.channels == 1:
            img = grey(img)
        elif img.ndim == 2 and self.canvas.channels == 3:
            img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        if p.blend not in ADDITIVE:  # the blend reads the canvas under the frame
            self._drain()
            self._blend(img, self.S @ H @ pre)
            return img, pre
        part, w, T = self._ground(img)
        Hc = self.S @ H @ pre @ T
        box = self.canvas.check(Hc, part.shape[:2])
        assert box is not None
        self.canvas.grow(box)  # the canvas box is this thread's: the update gives it now
        self._later(self.canvas, part, w, Hc, grow=False)
        return img, pre

    def _later(self, target: TiledCanvas, img: np.ndarray, weight: np.ndarray, H: np.ndarray, grow: bool) -> None:
        """Paste ``img`` into ``target`` (``_accumulate``; known to succeed: ``TiledCanvas.check``) on the
        painter thread while the next frame is registered (10-12 CPU ms of a 640x480 frame's 40 in the stage's
        main thread, test3.mp4). The previous frame's pastes are waited for first, so at most two frames' are in
        flight; they run in call order on one thread, and everything that reads the canvas or a submap waits
        for them (``_drain``): the pixels are those of pasting in line."""
        if self.painter is None:
            self.painter = ThreadPoolExecutor(1, thread_name_prefix="mosaic-paint")
        for job in self.pasted:
            job.result()
        self.pasted = []
        self.pasting.append(self.painter.submit(_accumulate, target, img, weight, H,
                                                self.params.blend == "overwrite", grow))

    def _drain(self) -> None:
        """Wait for every paste in flight (``_later``), then re-raise the first that failed."""
        jobs, self.pasted, self.pasting = self.pasted + self.pasting, [], []
        errors = [e for e in (job.exception() for job in jobs) if e is not None]
        if errors:
            raise errors[0]

    def _weight(self, shape: tuple[int, int]) -> np.ndarray:
        """The blend's weight map for the frame being pasted (canvas-ready ``shape``): zero above its ground
        (``self.top`` of its height: ``horizon.ground_top``, and far ground the map cannot hold,
        ``held_top``), so the sky is never painted on the map."""
        top = int(np.ceil(self.top * shape[0]))
        if (shape, top) not in self.weights:
            w = blend.weight_map(shape, self.params.blend)
            if top:
                w = w.copy()
                w[:top] = 0
            self.weights[(shape, top)] = w
        return self.weights[(shape, top)]

    def _ground(self, ready: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The rows of canvas-ready ``ready`` that its weight paints (``_weight``; and the row above, so that
        sampling near that edge reads what it read in the whole frame), their weights, and the translation
        from their pixels to the frame's. A paste warps only these: the sky of an oblique view, or the far
        ground cut from it, maps beyond the horizon, where its footprint is unbounded."""
        w = self._weight(ready.shape[:2])
        r0 = max(0, int(np.ceil(self.top * ready.shape[0])) - 1)
        return ready[r0:], w[r0:], np.array([[1, 0, 0], [0, 1, r0], [0, 0, 1]], np.float64)

    def _paste_local(self, node: int, ready: np.ndarray, M: np.ndarray) -> None:
        """Accumulate canvas-ready ``ready`` into keyframe ``node``'s submap through ``M`` (its pixels -> the
        keyframe's canvas-ready pixels), weighted as on the canvas."""
        sub = self.submaps[node]
        img, w, T = self._ground(ready)
        try:
            sub.check(M @ T, img.shape[:2])
        except canvas.OversizePatch as e:  # on the canvas, not in its keyframe's submap: a repaint loses it
            self.count("submap_unpainted")
            self.ctx.log(f"a frame of keyframe {node} is not in its submap: {e}")
            return
        if self.params.blend in ADDITIVE:
            self._later(sub, img, w, M @ T, grow=True)
        else:
            _accumulate(sub, img, w, M @ T, False, True)

    def _blend(self, img: np.ndarray, Hc: np.ndarray, only: set[tuple[int, int]] | None = None,
               weight: np.ndarray | None = None) -> None:
        """Blend canvas-ready ``img`` (canvas scale and channels) in through ``Hc`` (its pixels -> canvas),
        into the tiles ``only`` if given; ``weight`` (a submap's, per pixel) instead of the blend's map, and
        then ``img`` is weighted already (pixels times ``weight``): the pixels are resampled weighted (what is
        unpainted does not darken the edge)."""
        p: MosaicParams = self.params
        assert self.canvas is not None
        additive = p.blend in ADDITIVE  # each pixel on its own: warp only ``only``
        if weight is None:
            img, w, T = self._ground(img)
            warped = self.canvas.warp(img, w, Hc @ T)  # a new frame: the whole of it (no ``only``)
        else:
            warped = self.canvas.warp(img, weight, Hc, only if additive else None)
        if warped is None:
            return
        x0, y0, patch, wpatch = warped
        if weight is not None:
            patch = patch.reshape(*wpatch.shape, -1)
            if additive and p.blend != "overwrite":  # weighted sums add up as they are
                self.canvas.add(x0, y0, patch, wpatch, only=only, weighted=True)
                return
            patch = patch / np.maximum(wpatch, 1e-12)[..., None]
        if additive:
            self.canvas.add(x0, y0, patch, wpatch, overwrite=p.blend == "overwrite", only=only)
            return
        box = (x0, y0, x0 + wpatch.shape[1], y0 + wpatch.shape[0])
        base, wbase = self.canvas.read(box)
        top = patch.astype(np.float32).reshape(base.shape)
        inside = wpatch > 0
        if p.blend == "contrast":
            top *= blend.gain(top, base, inside & (wbase > 0))
            self.canvas.add(x0, y0, top, wpatch, only=only)
            return
        painted = wbase > 0
        mask = np.where(inside, np.where(painted, wpatch / np.maximum(wpatch + wbase, 1e-6), 1.0), 0.0)
        base = np.where(painted[..., None], base, top)    # no black from unpainted canvas in the bands
        top = np.where(inside[..., None], top, base)
        out = blend.multiband(base, top, mask.astype(np.float32), p.bands)
        self.canvas.write(x0, y0, np.clip(out, 0, 255), np.maximum(wbase, wpatch), inside, only=only)

    def _preview(self, seq: int, stamp: int) -> MosaicPreview:
        assert self.canvas is not None and self.S is not None
        self._drain()
        self._flush()
        self._gauges()
        img, r = self.canvas.thumbnail(self.params.preview_width)
        # at most preview_width wide and twice that high: a flight up or down the map makes a tall canvas
        s = min(1.0, self.params.preview_width / img.shape[1], 2 * self.params.preview_width / img.shape[0])
        if s < 1.0:
            img = cv2.resize(img, (max(1, round(img.shape[1] * s)), max(1, round(img.shape[0] * s))),
                             interpolation=cv2.INTER_AREA)
        return MosaicPreview(seq=seq, stamp_ns=stamp, image=from_array(img, "jpeg", 80),
                             scale=float(s * r * self.scale))

    def _gauges(self) -> None:
        """Canvas size in the counters: tiles, frozen tiles and KiB held."""
        assert self.canvas is not None
        self._drain()
        self.counters["canvas_tiles"] = self.canvas.tiles()
        self.counters["canvas_frozen_tiles"] = len(self.canvas.frozen)
        self.counters["canvas_kib"] = self.canvas.memory_bytes() // 1024

    def finish(self) -> Iterable[Output]:
        self._drain()
        out: list[Output] = []
        if self.work is not None:
            revision = self._settle()
            if revision is not None:
                out.append(("revision", revision))
        if self.params.adjust and self.graph is not None and len(self.graph.H) > 1:
            revision = self._moved(self.graph.solve(list(range(len(self.graph.H)))), self.last_seq, self.last_stamp)
            if revision is not None:
                out.append(("revision", revision))
        if self.graph is not None:
            before = list(self.canvas.box) if self.canvas is not None and self.canvas.box else None
            self._refresh(0.0)  # the files describe one map: every keyframe painted where it is placed
            self._flush()
            assert self.canvas is not None and self.canvas.box is not None
            if list(self.canvas.box) != before:
                # the repaint grew the canvas: a live view learns the final map's extent (mosaic.png's origin)
                out.append(("revision", MosaicRevision(seq=self.last_seq, stamp_ns=self.last_stamp, frames=[], H=[],
                                                       shift_px=[], loop_edges=self.counters.get("loop_edges", 0),
                                                       canvas=list(self.canvas.box))))
        if self.canvas is not None:
            self._gauges()
        if self.params.output_dir:
            self.write_outputs(Path(self.params.output_dir))
        return out

    # ---- the keyframe graph -----------------------------------------------------------------------
    def _add_keyframe(self, seq: int, cur: Prepared, H: np.ndarray, ready: np.ndarray, pre: np.ndarray,
                      seed: int, described: Future | None = None) -> MosaicRevision | None:
        """Frame ``seq`` (its grey pixels prepared for refinement, ``cur``; placed at ``H``; its keypoints being
        described by ``described``, if given) becomes a node: tied to the previous keyframe by its registration
        and to every earlier keyframe it overlaps by keypoint matches; then the affected part is solved."""
        p: MosaicParams = self.params
        assert self.S is not None and self.shape is not None
        pixels = cur.grey
        shape = pixels.shape[:2]
        if self.graph is None:
            level = self.P0 is not None and p.frame == "level"
            K = intrinsics(p.focal_px, shape) if p.focal_px > 0 else None
            self.graph = PoseGraph(self.S, shape, "level" if level else "homography", K=K)
        g = self.graph
        prev = self.key_node
        node = g.add_node(H)
        self.settled.append(g.H[node].copy())
        self.key_node = node
        self.key_seq.append(seq)
        # the blocks' working size: the refinement's working frame is that already
        small = loops.small_shape(shape)
        self.key_grey.append(cur.work if cur.work is not None and cur.work.shape == small else loops.small_grey(pixels))
        self.key_points.append((np.empty((0, 2), np.float32), np.empty((0, 128), np.uint8)))
        self.undescribed.add(node)  # described when a loop first needs it (``_keypoints``)
        if described is not None:
            self.key_future[node] = described
        elif self.key_grey[-1].shape[1] < shape[1]:
            self.key_full[node] = pixels
        if self.submaps:  # the previous keyframe's submap is complete
            self._drain()
            self.submaps[-1].freeze()
        sub = TiledCanvas(channels=self.canvas.channels if self.canvas else 3, tile=p.tile)
        self.submaps.append(sub)
        # in the gyro's level map a submap is the keyframe's level view: an oblique keyframe's own pixels
        # cannot hold the ground its later frames see (beyond its horizon line), a level view holds any ground
        P = self.key[2] if self.key is not None else None
        level = g.model == "level" and P is not None
        Q = np.linalg.inv(in_front(P, shape)) @ pre if level else pre
        self.key_pre.append(Q)
        self.painted.append(H / H[2, 2])
        self._paste_local(node, ready, np.linalg.inv(Q) @ pre)
        self.members[node] = [seq]
        self.relative[seq] = (node, np.eye(3))
        if prev >= 0:
            pts = loops.relation_points(np.linalg.inv(g.H[prev]) @ H, shape)
            if pts is not None:
                g.add_edge(Edge(prev, node, *pts, "next", SIGMA_BLOCKS * max(1.0, shape[1] / 480)))
        canvas_H = [g.canvas(k) for k in range(node + 1)]
        near = loops.candidates(canvas_H[:max(0, node - p.loop_gap + 1)] + [canvas_H[node]], -1, shape,
                                p.loop_overlap, p.loop_limit)
        self.work = KeyframeWork(node, seq + p.keyframe_lag, g.H[node].copy())
        if p.keyframe_lag == 0:
            self.work.result = self._keyframe_job(node, H, seed, near)
            return self._settle()
        if self.pool is None:
            self.pool = ThreadPoolExecutor(1, thread_name_prefix="mosaic-keyframes")
        self.work.future = self.pool.submit(self._keyframe_job, node, H, seed, near)
        return None

    def _keyframe_job(self, node: int, H: np.ndarray, seed: int, near: list[int]
                      ) -> tuple[SolveReport, dict[str, int]]:
        """Keyframe ``node`` (placed at ``H``) tied by keypoint matches to the earlier keyframes ``near`` it,
        then the graph solved over the window and whatever a loop spans: the solve's report and the counts.
        Runs on the worker thread: it touches only the graph, the keyframes' keypoints and grey pixels, which
        nothing else changes until ``_settle`` has taken its result in."""
        p: MosaicParams = self.params
        g, shape = self.graph, self.shape
        assert g is not None and shape is not None
        counts: dict[str, int] = {}
        span = set(range(max(0, node - p.window), node + 1))
        # keyframes described at least twice as finely as the blocks see them (a survey's photos): the blocks
        # detect no keypoints again (``loop_cfg``), the match's are better; others as a refinement does
        fine = min(shape[1], loops.DESCRIBE_WIDTH) >= 2 * self.key_grey[node].shape[1]
        cfg = self.loop_cfg if fine else self.refine_cfg
        cur = prepare(self.key_grey[node], cfg) if near else None  # once for all its loop pairs
        for m in near:
            found = loops.shared_points(self._keypoints(m), self._keypoints(node), np.linalg.inv(g.H[m]) @ H,
                                        shape[1])
            if found is None:
                counts["loop_unmatched"] = counts.get("loop_unmatched", 0) + 1
                continue
            pts = self._loop_blocks(m, cur, cfg, found[2], seed)  # blocks are more precise than keypoints
            if pts is None:
                counts["loop_keypoint_edges"] = counts.get("loop_keypoint_edges", 0) + 1
            g.add_edge(Edge(m, node, *(found[:2] if pts is None else pts), "loop",
                            SIGMA_KEYPOINTS * max(1.0, shape[1] / 1024) if pts is None
                            else SIGMA_BLOCKS * max(1.0, shape[1] / 480)))
            counts["loop_edges"] = counts.get("loop_edges", 0) + 1
            span |= set(range(max(m, node - p.loop_span), node + 1))  # older keyframes hold the map
        return g.solve(sorted(span)), counts

    def _keypoints(self, k: int) -> loops.Keypoints:
        """Keyframe ``k``'s keypoints, described the first time a loop needs them (a straight flight never), or
        in a survey as the photo came (``key_future``)."""
        if k in self.undescribed:
            future = self.key_future.pop(k, None)
            self.key_points[k] = future.result() if future is not None else \
                loops.describe(self.key_full.pop(k, self.key_grey[k]))
            self.undescribed.discard(k)
        return self.key_points[k]

    def _settle(self) -> MosaicRevision | None:
        """Take the newest keyframe's graph work in (waiting for it if it is still running): at its due seq,
        before the next keyframe or a re-anchor, at the end. The frames placed on the keyframe meanwhile move
        with it, as every frame does with its keyframe; the revision is dated by the last placed frame."""
        work, self.work = self.work, None
        assert work is not None and self.graph is not None
        self._drain()  # what moves reads the submaps' boxes
        report, counts = work.result if work.future is None else work.future.result()
        for name, n in counts.items():
            self.count(name, n)
        for M in work.views:
            self.graph.add_view(work.node, M)
        return self._moved(report, self.last_seq, self.last_stamp)

    def _loop_blocks(self, m: int, cur: Prepared, cfg: RegisterConfig, M: np.ndarray, seed: int
                     ) -> tuple[np.ndarray, np.ndarray] | None:
        """Keyframe ``m`` and a new keyframe (its grey pixels ``cur``, prepared with ``cfg``) registered by
        blocks, starting from their keypoint homography ``M`` (new pixels -> m pixels), as point pairs; None if
        the blocks do not confirm it."""
        assert self.shape is not None
        ref = self.key_grey[m]
        D = np.diag([self.shape[1] / ref.shape[1], self.shape[0] / ref.shape[0], 1.0])  # stored -> frame px
        Ms = np.linalg.inv(D) @ M @ D
        size = cur.grey.shape[::-1]
        view = cv2.warpPerspective(ref, Ms, size, flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
        valid = cv2.warpPerspective(np.ones_like(ref), Ms, size, flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP) > 0
        if valid.mean() < self.params.loop_overlap:
            return None
        res = register_pair(view, cur, cfg, seed=seed, ref_valid=valid)
        if res.status != "ok":
            return None
        pts = loops.relation_points(M @ D @ res.H @ np.linalg.inv(D), self.shape)
        if pts is None or np.linalg.norm(cv2.perspectiveTransform(pts[1][None], M)[0] - pts[0], axis=1).max() > 2.0:
            return None  # the blocks disagree with the keypoints where the two overlap
        return pts

    def _moved(self, report: SolveReport, seq: int, stamp: int) -> MosaicRevision | None:
        """After a solve: move the frames of every keyframe that moved, paint the tiles of those that moved
        more than ``revise_px`` again, and say so in a revision (None if nothing moved)."""
        g, S, shape = self.graph, self.S, self.shape
        assert g is not None and S is not None and shape is not None and self.canvas is not None
        for k in report.moved:
            self.settled[k] = g.H[k].copy()
        self.count("graph_solves")
        self.count("loop_rejected", report.rejected)
        moved: list[tuple[int, np.ndarray, float]] = []
        for k, d in sorted(report.moved.items()):
            if d < 1e-3:
                continue
            for s in self.members[k]:
                old = self.placed[s]
                new = g.H[k] @ self.relative[s][1]
                new = new / new[2, 2]
                self.placed[s] = new
                self.records[self.record_at[s]]["H"] = new
                moved.append((s, new, corner_shift(S @ old, S @ new, shape)))
        if not moved:
            return None
        self.last = self.placed[self.last_seq]
        if self.key is not None:
            self.key = (self.key[0], g.H[self.key_node], self.key[2])
        tiles = self._refresh(self.params.revise_px)
        moved.sort(key=lambda m: m[0])
        self.count("revised_frames", len(moved))
        self.count("revised_tiles", len(tiles))
        self.counters["graph_moved_px"] = max(self.counters.get("graph_moved_px", 0),
                                              round(max(m[2] for m in moved)))
        assert self.canvas.box is not None
        return MosaicRevision(seq=seq, stamp_ns=stamp, frames=[m[0] for m in moved],
                              H=[matrix_list(m[1]) for m in moved],
                              shift_px=[round(m[2], 4) for m in moved], tiles=len(tiles),
                              loop_edges=self.counters.get("loop_edges", 0), canvas=list(self.canvas.box))

    def _submap_on_canvas(self, k: int, H: np.ndarray) -> tuple[np.ndarray, tuple[int, int]]:
        """Keyframe ``k``'s submap placed at ``H``: (its pixels -> canvas pixels, its size)."""
        assert self.S is not None
        box = self.submaps[k].box
        assert box is not None
        T = np.array([[1, 0, box[0]], [0, 1, box[1]], [0, 0, 1]], np.float64)
        return self.S @ H @ self.key_pre[k] @ T, (box[3] - box[1], box[2] - box[0])

    def _refresh(self, tolerance: float) -> set[tuple[int, int]]:
        """Paint again the tiles under every keyframe whose submap is painted more than ``tolerance`` canvas
        px from its placement (where it was and where it goes): the tiles painted."""
        assert self.canvas is not None and self.graph is not None
        stale, boxes = [], []
        for k, H in enumerate(self.settled):
            (A, size), (B, _) = self._submap_on_canvas(k, self.painted[k]), self._submap_on_canvas(k, H)
            if corner_shift(A, B, size) > tolerance:
                stale.append(k)
                boxes += [self.canvas.footprint(A, size), self.canvas.footprint(B, size)]
        tiles: set[tuple[int, int]] = set()
        for box in boxes:
            tiles |= self.canvas.tile_keys(box)
        if tiles:
            self._repaint(tiles)
        return tiles

    def _repaint(self, tiles: set[tuple[int, int]]) -> None:
        """Paint ``tiles`` again from the keyframes' submaps at their current placements (in node order); a
        keyframe painted whole is then painted where it is placed.

        With an additive blend the painting waits until the canvas is next read (``_flush``: a refinement on the
        canvas, a preview, the end): each new keyframe's solve moves the window's keyframes again (and in a
        survey the end solves the whole graph), so many repaints would be painted over unseen (the Brighton
        survey: 12 repaints of 553 tiles, then all 56 again at the end; test3.mp4, a street walked up and down
        on a canvas of 45 tiles: 29 repaints of 48 tiles each, 17 when they wait, 12.4 -> 9.0 CPU ms a
        frame). What a repaint decides,
        which keyframes count as painted where and the canvas box, is settled now, as if it painted; a photo
        pasted meanwhile onto a waiting tile is painted again with it, from its keyframe's submap. A map saved
        at a checkpoint shows the waiting tiles as they were."""
        assert self.canvas is not None and self.graph is not None
        if self.params.blend not in ADDITIVE:
            self._paint(tiles)
            return
        self.stale |= tiles
        for k, Hc, size, whole in self._under(tiles):
            box = self.canvas.patch_box(Hc, size, tiles)
            if box is not None:
                self.canvas.grow(box)
            if whole:
                self.painted[k] = self.settled[k]

    def _flush(self) -> None:
        """Paint the tiles whose repaint waits (``_repaint``), at the keyframes' current placements."""
        if self.stale:
            tiles, self.stale = self.stale, set()
            self._paint(tiles)

    def _paint(self, tiles: set[tuple[int, int]]) -> None:
        """``_repaint``'s painting: ``tiles`` cleared and painted again from the submaps."""
        assert self.canvas is not None and self.graph is not None
        self._drain()
        self.canvas.clear(tiles)
        for k, Hc, _, whole in self._under(tiles):
            img, wgt = self._submap_pixels(k)
            try:
                self._blend(img, Hc, tiles, weight=wgt)
            except canvas.OversizePatch as e:
                self.count("repaint_skipped")
                self.ctx.log(f"keyframe {k}'s submap is not painted again: {e}")
            if whole:
                self.painted[k] = self.settled[k]

    def _under(self, tiles: set[tuple[int, int]]) -> Iterator[tuple[int, np.ndarray, tuple[int, int], bool]]:
        """The keyframes (in node order) whose submap, where placed now, lies on ``tiles``: (node, its pixels ->
        canvas pixels, its size, whether ``tiles`` hold all of it, where it is placed and where it is painted)."""
        assert self.canvas is not None and self.graph is not None
        for k in range(len(self.submaps)):
            Hc, size = self._submap_on_canvas(k, self.settled[k])
            under = self.canvas.tile_keys(self.canvas.footprint(Hc, size))
            if under & tiles:
                old, _ = self._submap_on_canvas(k, self.painted[k])
                yield k, Hc, size, under | self.canvas.tile_keys(self.canvas.footprint(old, size)) <= tiles

    def _submap_pixels(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Keyframe ``k``'s submap as weighted pixels (pixels times weight) and weights, as ``_blend`` takes
        them. A complete (frozen) submap never changes: the most recently used ones are kept decoded, up to
        ``SUBMAP_CACHE_BYTES``, so a repaint does not decompress and multiply the same submaps again (each new
        keyframe repaints the tiles of the ~``window`` keyframes the solve moved, and every submap under them)."""
        sub = self.submaps[k]
        hit = self.decoded.get(k)
        if hit is not None:
            self.decoded.move_to_end(k)
            return hit
        assert sub.box is not None
        img, wgt = sub.read(sub.box)
        out = (img * wgt.reshape(*wgt.shape, -1), wgt)
        if not sub.acc:  # complete: cache it
            self.decoded[k] = out
            held = sum(a.nbytes + w.nbytes for a, w in self.decoded.values())
            while held > SUBMAP_CACHE_BYTES and len(self.decoded) > 1:
                a, w = self.decoded.popitem(last=False)[1]
                held -= a.nbytes + w.nbytes
        return out

    @classmethod
    def preflight(cls, params: MosaicParams) -> None:
        if params.compare_with and not (Path(params.compare_with) / "transforms.jsonl").is_file():
            raise ValueError(f"mosaic.compare_with {params.compare_with}: no transforms.jsonl there; give the "
                             "folder of an earlier run")

    def write_outputs(self, out: Path, compare_too: bool = True) -> None:
        """mosaic.png and transforms.jsonl (H: frame pixel -> mosaic.png pixel, row-major), each replaced
        atomically (a reader never sees half a file), and compare.png with ``compare_with``."""
        self._drain()
        out.mkdir(parents=True, exist_ok=True)
        box = self.canvas.box if self.canvas and self.canvas.box else (0, 0, 1, 1)
        S = self.S if self.S is not None else np.eye(3)
        T = np.array([[1, 0, -box[0]], [0, 1, -box[1]], [0, 0, 1]], np.float64) @ S
        lines = []
        for r in self.records:
            H = None if r["H"] is None else matrix_list(T @ r["H"], digits=9)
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


def _accumulate(target: TiledCanvas, img: np.ndarray, weight: np.ndarray, H: np.ndarray, overwrite: bool,
                grow: bool) -> None:
    """A frame's paste (pixels ``img``, blend weights ``weight``, through ``H``) into the canvas or a submap."""
    warped = target.warp(img, weight, H)
    if warped is not None:
        target.add(*warped, overwrite=overwrite, grow=grow)


def _write_png(path: Path, img: np.ndarray) -> None:
    """Write a PNG atomically: to a temporary name beside it, then rename."""
    tmp = path.with_name(f".{path.stem}.tmp.png")
    if not cv2.imwrite(str(tmp), img):
        raise OSError(f"cannot write {path}")
    os.replace(tmp, path)
