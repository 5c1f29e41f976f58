"""Gyro conventions and mountings: a body->world attitude log from an IMU mounted with its own axes gives the
same flight as the simulator's world->camera attitude once capture.attitude_frame and
register.imu_to_camera say so; and a gyro whose mounting is not given never places fewer frames than no gyro."""
from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import run_cli
from stages.capture.attitude import read_csv, world_to_body
from stages.register.core import parse_rotation, quaternion_matrix, rotation_quaternion

FRAMES = 80
SPEC = f"synthetic:frames={FRAMES},seed=2,roll_deg=3"
FOCAL = "277.1281"
GYRO = ["--set", "register.model=attitude", "--set", f"register.focal_px={FOCAL}"]


@pytest.mark.parametrize("text", ["x=y,y=x,z=-z", "x=-x,y=-y,z=z", "x=z,y=x,z=y", "0.5,0.5,0.5,0.5"])
def test_a_mounting_parses_to_a_rotation_and_round_trips_as_a_quaternion(text):
    R = parse_rotation(text)
    assert np.allclose(R @ R.T, np.eye(3)) and np.isclose(np.linalg.det(R), 1.0)
    assert np.allclose(quaternion_matrix(rotation_quaternion(R)), R)


@pytest.mark.parametrize("text", ["x=y,y=y,z=z", "x=y,y=x,z=z", "1,2", "a,b,c,d", "0,0,0,0"])
def test_a_wrong_mounting_is_refused_with_what_to_give(text):
    with pytest.raises(ValueError, match="axis map|quaternion|rotation"):
        parse_rotation(text)


def test_body_to_world_is_the_conjugate():
    q = np.array([0.9, 0.1, -0.3, 0.2])
    q /= np.linalg.norm(q)
    R = quaternion_matrix(world_to_body(q, "body_to_world"))
    assert np.allclose(R, quaternion_matrix(q).T)


def _placements(tmp_path, name: str, *args: str) -> tuple[list, list]:
    out = tmp_path / name
    r = run_cli("stitch", SPEC, "-o", str(out), "--record", "off", *args)
    assert r.returncode == 0, r.stderr
    recs = [json.loads(line) for line in (out / "transforms.jsonl").read_text().splitlines()]
    return ([None if rec["H"] is None else np.reshape(rec["H"], (3, 3)) for rec in recs],
            [(rec["seq"], rec["reason"]) for rec in recs if rec["status"] != "ok"])


def _imu_log(tmp_path, mount: str) -> str:
    """The simulator's world->camera log as a body->world log of an IMU mounted ``mount`` on the camera."""
    sim = tmp_path / "sim"
    assert run_cli("simulate", SPEC, "-o", str(sim)).returncode == 0
    t, q = read_csv(sim / "attitude.csv")
    M = parse_rotation(mount)
    path = tmp_path / "imu.csv"
    with open(path, "w") as fh:
        fh.write("t_ns,qw,qx,qy,qz\n")
        for ti, qi in zip(t, q):
            body = rotation_quaternion((M.T @ quaternion_matrix(qi)).T)  # body -> world
            fh.write(f"{ti},{body[0]:.12f},{body[1]:.12f},{body[2]:.12f},{body[3]:.12f}\n")
    return str(path)


def _shift(a: np.ndarray, b: np.ndarray, a0: np.ndarray, b0: np.ndarray) -> float:
    """How far two placements put a frame's corners apart, each relative to its run's frame 0 (the mosaics'
    origins may differ by a pixel's rounding)."""
    c = np.array([[0, 0, 1], [320, 0, 1], [320, 240, 1], [0, 240, 1]], float).T
    pa, pb = np.linalg.solve(a0, a) @ c, np.linalg.solve(b0, b) @ c
    return float(np.linalg.norm(pa[:2] / pa[2] - pb[:2] / pb[2], axis=0).max())


def test_an_imu_mounted_with_its_own_axes_in_ros_convention_flies_like_the_camera_gyro(tmp_path):
    log = _imu_log(tmp_path, "x=y,y=x,z=-z")
    camera, failed = _placements(tmp_path, "camera", *GYRO)
    assert not failed, failed
    imu, failed = _placements(tmp_path, "imu", *GYRO, "--attitude", log, "--set",
                              "capture.attitude_frame=body_to_world", "--set", "register.imu_to_camera=x=y,y=x,z=-z")
    assert not failed, failed
    assert max(_shift(a, b, camera[0], imu[0]) for a, b in zip(camera, imu)) < 0.5
    # convention and mounting not given: they are estimated from the images, and until the fit is sure the
    # gyro is not used. This flight is straight (no turn): the wing beat's rotation fits the mounting turned
    # 180 deg half a beat later about as well, so the gyro stays unused, and the flight is as without it
    _, alone = _placements(tmp_path, "alone")
    _, wrong = _placements(tmp_path, "wrong", *GYRO, "--attitude", log)
    assert len(wrong) <= len(alone), (wrong, alone)
    summary = json.loads((tmp_path / "wrong" / "summary.json").read_text())
    assert summary["reports"]["gyro"]["adopted_seq"] == -1 and "ambiguous" in summary["reports"]["gyro"]["why"]


def test_frames_outside_the_attitude_log_carry_no_attitude(tmp_path):
    """An IMU log that starts after the camera: the frames before it get no attitude (counted), not the log's
    first sample held over them, which would tell the register stage the camera did not turn."""
    from pipeline.testing import run_stage
    from stages.capture.stage import CaptureStage
    sim = tmp_path / "sim"
    assert run_cli("simulate", "synthetic:frames=20,seed=2,roll_deg=3", "-o", str(sim)).returncode == 0
    t, q = read_csv(sim / "attitude.csv")
    start = 10 * 40_000_000  # 25 fps: the log begins at frame 10's stamp
    late = tmp_path / "late.csv"
    late.write_text("t_ns,qw,qx,qy,qz\n" + "".join(f"{ti},{qi[0]:.12f},{qi[1]:.12f},{qi[2]:.12f},{qi[3]:.12f}\n"
                                                    for ti, qi in zip(t, q) if ti >= start))
    out = run_stage(CaptureStage, {"source": "synthetic:frames=20,seed=2,roll_deg=3", "attitude": str(late)})
    frames = out.of("frame")
    assert [f.attitude is None for f in frames] == [f.stamp_ns < start for f in frames]
    whole = run_stage(CaptureStage, {"source": "synthetic:frames=20,seed=2,roll_deg=3"}).of("frame")
    assert all(np.allclose(a.attitude, b.attitude, atol=1e-6) for a, b in zip(frames[10:], whole[10:]))
    assert out.counters["attitude_outside_log"] == 10
    # stitched, the console says so, with what to check (a log in ms under a t_ns header reaches no frame)
    r = run_cli("stitch", str(sim / "frames"), "-o", str(tmp_path / "out"), "--record", "off", "--attitude", str(late))
    assert r.returncode == 0 and "note: 10 of 20 frames lie outside the attitude log's time span" in r.stdout, r.stdout
