"""A gyro that starts mid-flight (an attitude log that begins late, or a mounting adopted after the first frames)
must not make the flight worse than without it: the frames it does not reach are registered and placed exactly
as without the gyro, and the flight ends no further off. A simulated flapping flight (procedural map) through
capture, denoise, register, fuse and mosaic in process, its IMU log starting halfway."""
from __future__ import annotations

from pathlib import Path

import msgspec
import numpy as np
import pytest

from pipeline.testing import run_stage
from stages.capture.simulate import Flight, imu_log, quaternion
from stages.capture.sources import synthetic
from stages.capture.stage import CaptureStage
from stages.denoise.stage import DenoiseStage
from stages.fuse.stage import FuseStage
from stages.mosaic.compare import corner_shift
from stages.mosaic.stage import MosaicStage
from stages.register.core import parse_rotation, rectifier
from stages.register.globalmotion import apply, fit_least_squares
from stages.register.stage import RegisterStage

SOURCE = "synthetic:frames=48,seed=1,altitude=672,speed=288,legs=672/90/672/90,roll_deg=3,exposure_s=0.008"
ONSET = 24          # the IMU log's first sample is frame 24's time
MOUNT, CLOCK_MS = "x=z,y=-x,z=-y", -13.0


@pytest.fixture(scope="module")
def flight(tmp_path_factory) -> tuple[Flight, Path]:
    cfg, img = synthetic(SOURCE)
    f = Flight(cfg, img)
    t, q = imu_log(f, parse_rotation(MOUNT), "body_to_world", CLOCK_MS)
    late = t - CLOCK_MS * 1e6 >= (ONSET - 0.5) / cfg.fps * 1e9  # frame ONSET is the first inside it
    folder = tmp_path_factory.mktemp("imu")
    for name, keep in (("late.csv", late), ("whole.csv", np.ones(len(t), bool))):
        np.savetxt(folder / name, np.column_stack([t[keep], q[keep]]), fmt=["%d"] + ["%.9f"] * 4, delimiter=",")
    return f, folder


def _placements(capture: dict, register: dict, source: str = SOURCE) -> tuple[list, list[np.ndarray]]:
    """The registrations and every frame's placement as the mosaic published it when placing it."""
    frames = run_stage(CaptureStage, dict(capture, source=source)).of("frame")
    den = run_stage(DenoiseStage, {}, [("frame", x) for x in frames])
    regs = run_stage(RegisterStage, register, den)
    fused = run_stage(FuseStage, {}, den + regs).of("frame")
    updates = run_stage(MosaicStage, {"preview_every": 0}, [("frame", x) for x in fused]).of("update")
    assert [u.status for u in updates] == ["ok"] * len(fused)
    return regs.of("registration"), [np.reshape(u.H, (3, 3)) for u in updates]


def _corner_errors(placed: list[np.ndarray], truth: list[np.ndarray], shape: tuple[int, int]) -> np.ndarray:
    """Largest corner distance of each placement, relative to the first one, against the truth (frame pixels)."""
    h, w = shape
    c = np.array([[0, 0, 1], [w, 0, 1], [w, h, 1], [0, h, 1]], float).T
    out = []
    for a, b in zip(placed, truth):
        pa, pb = np.linalg.inv(placed[0]) @ a @ c, b @ c
        out.append(np.linalg.norm(pa[:2] / pa[2] - pb[:2] / pb[2], axis=0).max())
    return np.array(out)


def test_a_log_that_starts_mid_flight_changes_nothing_before_it_and_ends_no_worse(flight):
    f, folder = flight
    focal = float(f.K[0, 0])
    _, alone = _placements({}, {})
    regs, late = _placements({"attitude": str(folder / "late.csv"), "attitude_frame": "body_to_world",
                              "attitude_offset_ms": -CLOCK_MS},
                             {"model": "attitude", "focal_px": focal, "imu_to_camera": MOUNT})
    assert min(r.seq for r in regs if r.model == "attitude") == ONSET + 1  # the first pair the gyro reaches
    truth = [np.linalg.inv(f.frame_to_map(0)) @ f.frame_to_map(k) for k in range(f.cfg.frames)]
    shape = (f.cfg.height, f.cfg.width)
    e_alone, e_late = _corner_errors(alone, truth, shape), _corner_errors(late, truth, shape)
    # the flight ends no further off than without the gyro (1.1 px against 0.9 with photometric refinement; 5.4
    # against 7.4 with the blocks'; when the gyro's parameters salted the RANSAC draws of the frames before its
    # onset, those other draws ended it at 10.5)
    assert e_late[-1] <= e_alone[-1] + 1.0, (e_late[-1], e_alone[-1])
    for k in range(ONSET + 1):  # the frames the gyro does not reach: as without it, to the bit
        assert np.array_equal(late[k], alone[k]), k
    # after its onset the gyro holds the frames to the onset frame better than the chain alone (1.1 px, 1.5;
    # with the blocks' refinement 1.7 and 9.7)
    rel_truth = [np.linalg.inv(truth[ONSET]) @ t for t in truth[ONSET:]]
    rel_alone = _corner_errors(alone[ONSET:], rel_truth, shape)
    rel_late = _corner_errors(late[ONSET:], rel_truth, shape)
    assert rel_late.max() < rel_alone.max(), (rel_late.max(), rel_alone.max())


def test_frames_before_the_mounting_is_adopted_are_registered_as_without_the_gyro(flight):
    """The mounting estimated from the log's windows: until it is adopted (or never, as here within 48 frames),
    every registration is the one of the flight without the gyro."""
    f, folder = flight
    alone = run_stage(RegisterStage, {}, [("frame", x) for x in run_stage(
        CaptureStage, {"source": SOURCE}).of("frame")]).of("registration")
    frames = run_stage(CaptureStage, {"source": SOURCE, "attitude": str(folder / "whole.csv")}).of("frame")
    assert all(x.attitude_log is not msgspec.UNSET for x in frames)
    out = run_stage(RegisterStage, {"model": "attitude", "focal_px": float(f.K[0, 0])},
                    [("frame", x) for x in frames])
    adopted = out.reports.get("gyro", {}).get("adopted_seq", -1)
    before = [r for r in out.of("registration") if adopted < 0 or r.seq < adopted]
    assert len(before) >= ONSET
    for r in before:
        assert r.H == alone[r.seq].H and r.status == alone[r.seq].status, r.seq


def test_an_estimated_mounting_levels_the_flight_from_its_adoption_on(tmp_path):
    """The mounting estimated from the whole log: the frames before its adoption are placed by the chain, with
    its tilt error; the first registration the fit reaches brings frame 0's attitude as the fit reads it, and
    from then on every placement is the true level ground up to a scale and shift (the gyro holds it there),
    not the chain's tilted plane (before frame 0's rectifier came with it: 5.0 px off a level placement)."""
    source = SOURCE.replace("frames=48", "frames=80")
    cfg, img = synthetic(source)
    f = Flight(cfg, img)
    t, q = imu_log(f, parse_rotation(MOUNT), "body_to_world", CLOCK_MS)
    np.savetxt(tmp_path / "imu.csv", np.column_stack([t, q]), fmt=["%d"] + ["%.9f"] * 4, delimiter=",")
    focal, shape = float(f.K[0, 0]), (cfg.height, cfg.width)
    regs, placed = _placements({"attitude": str(tmp_path / "imu.csv")}, {"model": "attitude", "focal_px": focal},
                               source)
    gyro = [r for r in regs if r.model == "attitude"]
    assert gyro, "the mounting was not adopted within 80 frames"
    onset = gyro[0].seq
    assert all(r.first_rectifier is msgspec.UNSET for r in regs if r.seq < onset)

    def level(k: int) -> np.ndarray:
        return rectifier(quaternion(f.pose(k / cfg.fps)[1]), focal, shape)
    P0 = np.reshape(gyro[0].first_rectifier, (3, 3))
    assert corner_shift(P0 / P0[2, 2], level(0), shape) < 0.5  # frame 0's attitude, read by the fit
    grid = np.stack(np.meshgrid(np.linspace(0, shape[1], 5), np.linspace(0, shape[0], 5)), -1).reshape(-1, 2)
    for k in range(onset, cfg.frames):
        src = apply(level(k), grid)
        dst = apply(level(0) @ np.linalg.inv(placed[0]) @ placed[k] @ np.linalg.inv(level(k)), src)
        off = np.abs(apply(fit_least_squares("scale_translation", src, dst), src) - dst).max()
        assert off < 0.5, (k, off)  # px in the level view: the placement is level
