"""The mosaic's keyframe work on its worker thread (``mosaic.keyframe_lag``): on real frames (the bundled
airplane01 clip, in process) the map it ends with is the one of the work done at once, its outputs do not
depend on how fast the worker is, and a checkpoint taken while the work runs resumes to the same outputs."""
from __future__ import annotations

import pickle
import time
from pathlib import Path

import numpy as np
import pytest

from pipeline.keys import Namespace
from pipeline.stage import StageContext, call
from pipeline.testing import run_stage
from schemas import encode
from stages.capture.stage import CaptureStage
from stages.denoise.stage import DenoiseStage
from stages.fuse.stage import FuseStage
from stages.mosaic import stage as mosaic_stage
from stages.mosaic.stage import MosaicStage
from stages.register.stage import RegisterStage

CLIP = Path(__file__).resolve().parents[1] / "recordings" / "airplane01-120.mjpeg"
FRAMES = 90
LOOPS = {"loop_gap": 1}  # the clip's first 90 frames fly straight on: match every overlapping keyframe


@pytest.fixture(scope="module")
def fused() -> list:
    if not CLIP.exists():
        pytest.skip(f"{CLIP} not present")
    frames = run_stage(CaptureStage, {"source": str(CLIP), "max_frames": FRAMES}).of("frame")
    den = run_stage(DenoiseStage, {}, [("frame", f) for f in frames])
    return run_stage(FuseStage, {}, den + run_stage(RegisterStage, {}, den)).of("frame")


def stitched(fused: list, **params) -> tuple[list[bytes], dict[int, np.ndarray], dict]:
    """The mosaic stage's published messages (encoded) with the canvas's pixels at each preview, its final
    placements and counters."""
    kept, seen = [], []

    class Kept(MosaicStage):
        def __init__(self, *a, **k) -> None:
            super().__init__(*a, **k)
            kept.append(self)

        def _preview(self, seq: int, stamp: int):
            out = super()._preview(seq, stamp)
            assert self.canvas is not None
            seen.append(self.canvas.render().tobytes())
            return out

    out = run_stage(Kept, {"preview_every": 0, **LOOPS, **params}, [("frame", f) for f in fused])
    return [encode(m) for _, m in out] + seen, dict(kept[0].placed), out.counters


def corner_gap(A: dict[int, np.ndarray], B: dict[int, np.ndarray]) -> float:
    c = np.array([[0, 0, 1], [320, 0, 1], [320, 240, 1], [0, 240, 1]], float).T
    gap = 0.0
    for s in A:
        a, b = A[s] @ c, B[s] @ c
        gap = max(gap, float(np.abs(a[:2] / a[2] - b[:2] / b[2]).max()))
    return gap


def test_the_keyframe_work_beside_the_frames_ends_with_the_map_of_the_work_done_at_once(fused):
    _, at_once, c0 = stitched(fused, keyframe_lag=0)
    _, beside, c8 = stitched(fused, keyframe_lag=8)
    assert c0["keyframes"] == c8["keyframes"] >= 4 and c8["graph_solves"] == c8["keyframes"]
    assert c8["loop_edges"] == c0["loop_edges"] > 0 and c8["placed"] == c0["placed"] == FRAMES
    assert c8["revised_tiles"] > 0
    assert sorted(beside) == sorted(at_once)
    assert corner_gap(at_once, beside) < 0.05  # placed on the keyframe where it was, moved with it


@pytest.mark.parametrize("previews, solved_first", [(0, False), (5, False), (5, True)])
def test_a_slow_worker_changes_nothing(fused, monkeypatch, previews, solved_first):
    """The frames after a keyframe get far ahead of its solve: before it starts, or with the graph solved
    but not yet taken in. With previews the canvas is painted (the tiles an earlier solve moved) meanwhile:
    a lag longer than the keyframes' spacing takes each solve in at the next keyframe, whose solve starts then."""
    params = {"preview_every": previews, "keyframe_lag": 30 if previews else 8}
    fast, placed, _ = stitched(fused, **params)
    job = MosaicStage._keyframe_job

    def slow(self, *a, **k):
        if solved_first:
            out = job(self, *a, **k)
            time.sleep(0.3)
            return out
        time.sleep(0.3)
        return job(self, *a, **k)

    monkeypatch.setattr(MosaicStage, "_keyframe_job", slow)
    slow_out, slow_placed, _ = stitched(fused, **params)
    assert slow_out == fast
    assert all(np.array_equal(placed[s], slow_placed[s]) for s in placed)


def test_a_slow_painter_changes_nothing(fused, monkeypatch):
    """The pastes run on their own thread beside the next frame; every reader of the canvas waits for them."""
    fast, placed, _ = stitched(fused, preview_every=5)
    paste = mosaic_stage._accumulate

    def slow(*a, **k):
        time.sleep(0.02)  # a frame's pastes end after the next frame has been registered
        return paste(*a, **k)

    monkeypatch.setattr(mosaic_stage, "_accumulate", slow)
    slow_out, slow_placed, _ = stitched(fused, preview_every=5)
    assert slow_out == fast
    assert all(np.array_equal(placed[s], slow_placed[s]) for s in placed)


def test_a_checkpoint_taken_while_the_keyframe_work_runs_resumes_to_the_same_outputs(fused):
    whole, _, _ = stitched(fused)
    params = MosaicStage.Params(preview_every=0, **LOOPS)
    ctx = StageContext(ns=Namespace("t", "main"), input_ns=Namespace("t", "main"), index=0, count=1,
                       log_prefix="mosaic: ")
    first = MosaicStage(params, ctx)
    out: list[bytes] = []
    cut = None
    for f in fused:
        out += [encode(m) for _, m in call(first, ["frame"], f.seq, {"frame": f}, True)]
        if first.work is not None and f.seq > first.work.node and cut is None and f.seq > 30:
            cut = f.seq  # a keyframe's work is in flight: checkpoint here
            break
    assert cut is not None, "no keyframe work in flight to checkpoint"
    state = pickle.loads(pickle.dumps(first.snapshot()))
    first.close()
    second = MosaicStage(params, ctx)
    second.restore(state)
    assert second.work is not None and second.work.result is not None
    for f in fused[cut + 1:]:
        out += [encode(m) for _, m in call(second, ["frame"], f.seq, {"frame": f}, True)]
    out += [encode(m) for _, m in second.finish()]
    second.close()
    assert out == whole
