"""The gyro's mounting, convention and clock offset are recovered from the frames' registrations: a simulated
flapping flight's exact pair homographies (rotation and translation over a plane, as the register stage
measures them, plus measurement noise) against its attitude log as an IMU with its own axes, convention and
clock would write it."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from stages.capture.simulate import Flight, FlightConfig, imu_log
from stages.register.handeye import axis_aligned, axis_map, estimate, visual_rotation
from stages.register.core import parse_rotation

CFG = FlightConfig(frames=60, legs="300/90/300/90")


@pytest.fixture(scope="module")
def flight() -> tuple[Flight, list[tuple[int, int, np.ndarray]]]:
    f = Flight(CFG, np.zeros((8, 8, 3), np.uint8))
    rng = np.random.default_rng(5)
    pairs = []
    for k in range(1, CFG.frames):
        H = np.linalg.inv(f.frame_to_map(k - 1)) @ f.frame_to_map(k)
        J = np.eye(3) + rng.normal(0, 2e-4, (3, 3)) * [[1, 1, 100], [1, 1, 100], [0.01, 0.01, 0]]  # ~0.05 px noise
        pairs.append((int(round((k - 1) / CFG.fps * 1e9)), int(round(k / CFG.fps * 1e9)), H @ J))
    return f, pairs


def test_the_camera_rotation_is_read_off_a_registration(flight):
    """Within a fraction of the wing beat's rotation per frame (degrees): what is left is the climb of the
    altitude bob seen through a camera tilted by the beat."""
    f, _ = flight
    R0, R1 = f.pose(0.0)[1], f.pose(1 / CFG.fps)[1]
    H = np.linalg.inv(f.frame_to_map(0)) @ f.frame_to_map(1)
    err = np.degrees(np.linalg.norm(cv2.Rodrigues(visual_rotation(H, f.K[0, 0], (240, 320)) @ (R0 @ R1.T).T)[0]))
    assert err < 0.25, err


def test_every_axis_aligned_mounting_is_an_axis_map_the_stage_parses():
    rots = axis_aligned()
    assert len(rots) == 24 and len({axis_map(R) for R in rots}) == 24
    assert all(np.array_equal(parse_rotation(axis_map(R)), R) for R in rots)


@pytest.mark.parametrize("convention", ["world_to_body", "body_to_world"])
def test_mounting_convention_and_offset_are_recovered(flight, convention):
    """Each of the 24 axis-aligned mountings, the IMU's clock off by -40 to +40 ms."""
    f, pairs = flight
    clocks = [-40.0, -13.0, 0.0, 23.0, 40.0]
    for i, M in enumerate(axis_aligned()):
        clock_ms = clocks[i % len(clocks)]
        t, q = imu_log(f, M, convention, clock_ms)
        got = estimate(pairs, t, q, f.K[0, 0], (240, 320))
        assert got is not None
        assert got.convention == convention and got.axis_map == axis_map(M), (axis_map(M), clock_ms, got)
        assert abs(got.offset_ms + clock_ms) <= 2.0, (axis_map(M), clock_ms, got)  # puts the log on the frames' clock
        assert got.residual_deg < 0.2, got


STAGE_SPEC = "synthetic:frames=40,seed=2,roll_deg=3,legs=60/90/300/90,map_size=800"  # turns from frame 10 on


@pytest.fixture(scope="module")
def stage_flight():
    """The simulated flight's frames as capture publishes them (no log yet), and the flight."""
    from pipeline.testing import run_stage
    from stages.capture.sources import synthetic
    from stages.capture.stage import CaptureStage
    cfg, map_img = synthetic(STAGE_SPEC)
    return Flight(cfg, map_img), run_stage(CaptureStage, {"source": STAGE_SPEC}).of("frame")


def _with_log(frames, t: np.ndarray, q: np.ndarray) -> list:
    """The frames as capture would publish them with the IMU's log as capture.attitude."""
    import msgspec
    from schemas.messages import AttitudeWindow
    from stages.capture.attitude import at, window
    return [("frame", msgspec.structs.replace(fr, attitude=[float(v) for v in at(t, q, fr.stamp_ns)[0]],
                                              attitude_log=AttitudeWindow(**window(t, q, fr.stamp_ns))))
            for fr in frames]


@pytest.mark.parametrize("model", ["attitude", "homography"])
def test_the_register_stage_estimates_the_mounting_and_never_registers_fewer_frames(stage_flight, model):
    """Mountings x both conventions x clock offsets through the stage (in process): the fit is adopted, exact,
    the offset within 2 ms, and no fewer pairs are registered than without the gyro; two instances estimate
    the same and publish the same registrations as one."""
    from pipeline.testing import run_stage
    from stages.register.stage import RegisterStage
    f, frames = stage_flight
    focal = float(f.K[0, 0])
    alone = sum(r.status == "ok" for r in run_stage(RegisterStage, {}, [("frame", fr) for fr in frames]).of(
        "registration"))
    cases = [("x=y,y=x,z=-z", "body_to_world", 40.0), ("x=z,y=x,z=y", "world_to_body", -40.0),
             ("x=-x,y=-y,z=z", "body_to_world", -13.0)] if model == "attitude" else \
        [("x=x,y=y,z=z", "world_to_body", 23.0), ("x=-y,y=x,z=z", "body_to_world", 0.0)]
    for mount, convention, clock in cases:
        inputs = _with_log(frames, *imu_log(f, parse_rotation(mount), convention, clock))
        params = {"focal_px": focal, "model": model}
        out = run_stage(RegisterStage, params, inputs)
        got = out.reports["gyro"]
        assert (got["imu_to_camera"], got["attitude_frame"]) == (mount, convention), got
        assert abs(got["attitude_offset_ms"] + clock) <= 2.0 and 0 < got["adopted_seq"] < 30, got
        regs = out.of("registration")
        assert sum(r.status == "ok" for r in regs) >= alone
        assert any(r.model == "attitude" for r in regs) == (model == "attitude")
    shards = [run_stage(RegisterStage, params, inputs, index=i, count=2) for i in range(2)]
    assert all(s.reports == out.reports for s in shards)
    merged = sorted((r for s in shards for r in s.of("registration")), key=lambda r: r.seq)
    assert [r.H for r in merged] == [r.H for r in regs]


def _decision(fit) -> str:
    from stages.register.stage import FIT_EVIDENCE, FIT_MAX_MEDIAN_DEG
    return "no fit" if fit is None else fit.why_not(FIT_EVIDENCE, FIT_MAX_MEDIAN_DEG)


def test_a_straight_flight_adopts_no_mounting(flight):
    """Before the first turn a wing beat's rotation fits the mounting turned 180 deg about the optical axis half
    a beat later exactly as well: no mounting may be adopted, whatever the clock (off the 1 ms grid too)."""
    f, pairs = flight
    for i, (convention, clock) in enumerate([("world_to_body", 22.6), ("body_to_world", -13.3),
                                             ("body_to_world", 38.9)]):
        M = axis_aligned()[7 * i + 3]
        got = estimate(pairs[:44], *imu_log(f, M, convention, clock), f.K[0, 0], (240, 320))
        assert _decision(got), got


def test_a_clock_beyond_the_range_is_never_taken_for_another_mounting(flight):
    """An IMU clock 55-90 ms off (beyond the +-50 ms a fit is used at) fits the mounting turned 180 deg half a
    wing beat (42 ms) later on every straight stretch: it must be found where it is and refused, not adopted
    as that twin."""
    f, pairs = flight
    for convention, clock, i in [("body_to_world", -60.0, 4), ("world_to_body", 90.0, 11), ("world_to_body", -55.0, 20)]:
        M = axis_aligned()[i]
        got = estimate(pairs, *imu_log(f, M, convention, clock), f.K[0, 0], (240, 320))
        assert got.axis_map == axis_map(M) and abs(got.offset_ms + clock) <= 2.0, (clock, got)
        assert "beyond" in _decision(got), got


VIENNA = Path("/work/shared/data/maps/vienna_schoenbrunn_ortho_30cm_1667px.tif")


@pytest.mark.skipif(not VIENNA.is_file(), reason="needs the shared Vienna orthophoto")
def test_a_few_bad_visual_rotations_do_not_keep_the_gyro_unused():
    """Over the Vienna orthophoto a few pairs' visual rotations are 1.5-2.2 deg off (median 0.4): the RMS
    residual of the right mounting is then near any fixed bound, but the robust likelihood ratio after the
    turns still decides, and the stage adopts the right mounting within the flight."""
    from pipeline.testing import run_stage
    from stages.capture.sources import synthetic
    from stages.capture.stage import CaptureStage
    from stages.register.stage import RegisterStage
    spec = f"synthetic:frames=40,roll_deg=3,exposure_s=0.008,legs=60/30/300/30,map={VIENNA}"  # two turns
    cfg, img = synthetic(spec)
    f = Flight(cfg, img)
    frames = run_stage(CaptureStage, {"source": spec}).of("frame")
    mount, convention, clock = "x=y,y=-x,z=z", "body_to_world", 23.0
    out = run_stage(RegisterStage, {"focal_px": float(f.K[0, 0]), "model": "attitude"},
                    _with_log(frames, *imu_log(f, parse_rotation(mount), convention, clock)))
    got = out.reports["gyro"]
    assert (got["imu_to_camera"], got["attitude_frame"]) == (mount, convention), got
    assert abs(got["attitude_offset_ms"] + clock) <= 2.0 and 0 < got["adopted_seq"] < 40, got
    assert any(r.model == "attitude" for r in out.of("registration"))
