"""Placement sanity: a transform is accepted only when a camera could have made it (orientation kept, bounded
scale, shear and perspective) and the overlap it claims agrees photometrically; a frame too small for the
block size fails with the minimum; on a real handheld clip every placed frame agrees with its reference."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from conftest import DATA, need, run_cli
from stages.register.core import (RegisterConfig, motion_problem, normalise_pair, overlap_ncc, placement_problem,
                                  plausible, register_pair)

SHAPE = (240, 320)


def rotation_view(yaw_deg: float, shape=SHAPE, focal=300.0) -> np.ndarray:
    """The homography K R K^-1 of a camera turned by ``yaw_deg`` about its vertical axis."""
    h, w = shape
    K = np.array([[focal, 0, w / 2], [0, focal, h / 2], [0, 0, 1.0]])
    a = np.radians(yaw_deg)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    H = K @ R @ np.linalg.inv(K)
    return H / H[2, 2]


@pytest.mark.parametrize("H, kind", [
    (np.array([[-1.0, 0, 320], [0, 1, 0], [0, 0, 1]]), "mirror"),
    (np.array([[1.0, 0, 0], [0, -1, 240], [0, 0, 1]]), "mirror"),
    (np.array([[1.0, 0, 0], [0, 1, 0], [-0.004, 0, 1]]), "mirror"),     # the frame's left part folds over
    (np.diag([3.0, 3.0, 1.0]), "scale"),
    (np.diag([0.3, 0.3, 1.0]), "scale"),
    (np.array([[1.0, 0.9, 0], [0, 1, 0], [0, 0, 1]]), "shear"),
    (np.diag([1.5, 0.8, 1.0]), "shear"),
    (rotation_view(40.0), "perspective"),
])
def test_impossible_motions_are_rejected_with_their_kind(H, kind):
    got, why = plausible(H, SHAPE, RegisterConfig())
    assert got == kind and why


@pytest.mark.parametrize("H", [np.eye(3), rotation_view(8.0), np.diag([1.6, 1.6, 1.0]),
                               np.vstack([cv2.getRotationMatrix2D((160, 120), 170.0, 0.8), [0, 0, 1]])])
def test_camera_motions_pass(H):
    assert plausible(H, SHAPE, RegisterConfig()) == ("", "")


def test_a_placement_past_the_map_plane_is_named():
    assert placement_problem(rotation_view(10.0), SHAPE) == ""
    assert "degenerate" in placement_problem(rotation_view(50.0), SHAPE)
    assert "mirrors or folds" in placement_problem(rotation_view(70.0), SHAPE)
    assert "mirrors" in placement_problem(np.diag([-1.0, 1.0, 1.0]), SHAPE)


@pytest.mark.parametrize("shape", [(1, 1), (8, 8), (40, 300)])
def test_a_frame_too_small_for_the_blocks_fails_naming_the_minimum(shape):
    img = np.full(shape, 128, np.uint8)
    res = register_pair(img, img, RegisterConfig(), seed=1)
    assert res.status == "failed" and res.kind == "size" and "at least 64 pixels" in res.reason


def test_a_huge_block_fails_instead_of_crashing(sample_frames):
    res = register_pair(sample_frames[0], sample_frames[1], RegisterConfig(block=100000), seed=1)
    assert res.status == "failed" and res.kind == "size" and "register.block=100000" in res.reason


def test_photometric_agreement_separates_right_from_wrong_placements(sample_frames):
    ref, cur = sample_frames[10], sample_frames[11]
    res = register_pair(ref, cur, RegisterConfig(), seed=1)
    assert res.status == "ok" and res.ncc > 0.8
    a, b = normalise_pair(ref, cur)
    right, _ = overlap_ncc(a, b, res.H)
    shifted = np.array([[1.0, 0, 40], [0, 1, 25], [0, 0, 1]]) @ res.H
    wrong, _ = overlap_ncc(a, b, shifted)
    assert right > 0.8 and wrong < 0.3, (right, wrong)
    _, contrast = overlap_ncc(a, b, res.H, shift=24)
    assert contrast > 0.3  # the right placement agrees far better than one moved by a tenth of the frame


def test_a_wrong_placement_is_failed_photometrically_not_reported_ok(sample_frames):
    """Frame 60 against a frame of another place with the same texture statistics (frame 0 flipped upside
    down and left-right: a 180 degree turn the blocks could follow) must not come back ok with a bad
    overlap; if it is placed at all, its overlap agrees."""
    ref = sample_frames[60]
    other = np.ascontiguousarray(sample_frames[0][::-1, ::-1])
    res = register_pair(ref, other, RegisterConfig(), seed=3)
    if res.status == "ok":
        a, b = normalise_pair(ref, other)
        assert overlap_ncc(a, b, res.H)[0] >= RegisterConfig().min_ncc_peak
    else:
        assert res.kind and res.reason


def _frames(path, n: int) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(path))
    out = []
    while len(out) < n:
        ok, f = cap.read()
        if not ok:
            break
        out.append(cv2.cvtColor(f, cv2.COLOR_BGR2GRAY))
    return out


def test_every_placed_frame_of_a_handheld_street_pan_agrees_with_its_reference(tmp_path):
    """test3.mp4 (a handheld street pan that turns to portrait): every frame reported ok has a placement that
    keeps orientation over the whole frame, and its overlap with the frame before it, placed by the two
    transforms of transforms.jsonl, agrees photometrically. Its first 260 frames: the turn (frames 60-200,
    where a chained ORB placed 64 frames mirrored or folded) and the walk after it."""
    clip = need(DATA / "video" / "test3.mp4")
    r = run_cli("stitch", str(clip), "-o", str(tmp_path), "--record", "off", "--set", "capture.max_frames=260",
                timeout=600)
    assert r.returncode == 0, r.stderr
    recs = [json.loads(line) for line in (tmp_path / "transforms.jsonl").read_text().splitlines()]
    frames = _frames(clip, len(recs))
    placed = {rec["seq"]: np.reshape(rec["H"], (3, 3)) for rec in recs if rec["status"] == "ok"}
    assert len(placed) >= len(recs) // 3
    low = []
    for seq, H in placed.items():
        # neither mirrored, folded nor degenerate (checked when placed; the keyframe graph's later revisions may
        # move a placement a little, hence the margin on the perspective limit of 8)
        assert not placement_problem(H, frames[seq].shape, max_perspective=9.0), seq
        if seq - 1 in placed:
            a, b = normalise_pair(frames[seq - 1], frames[seq])
            ncc, _ = overlap_ncc(a, b, np.linalg.inv(placed[seq - 1]) @ H)
            if ncc < RegisterConfig().min_ncc:
                low.append((seq, round(ncc, 3)))
    assert not low, low
    counters = json.loads((tmp_path / "summary.json").read_text())["stages"]["register/0"]["counters"]
    failed = sum(v for k, v in counters.items() if k.startswith("rejected_"))
    assert failed == counters.get("failed", 0)
    summary = json.loads((tmp_path / "summary.json").read_text())
    chained = sum(1 for rec in recs if rec["reason"].startswith("placement "))  # refused by the mosaic
    assert summary["rejected_implausible"].get("placement", 0) == chained


def _orb_chain(frames: list[np.ndarray]) -> list[np.ndarray]:
    """Placements of a chained ORB + RANSAC baseline (each frame on the one before it, onto frame 0)."""
    orb, bf = cv2.ORB_create(2000), cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True)
    kd = [orb.detectAndCompute(f, None) for f in frames]
    out = [np.eye(3)]
    for (ka, da), (kb, db) in zip(kd, kd[1:]):
        m = bf.match(da, db)
        src = np.float32([kb[x.trainIdx].pt for x in m])
        dst = np.float32([ka[x.queryIdx].pt for x in m])
        H, _ = cv2.findHomography(src, dst, cv2.RANSAC, 3.0)
        out.append(out[-1] @ H)
    return out


def _neighbour_ncc(frames: list[np.ndarray], H: list[np.ndarray]) -> float:
    vals = []
    for i in range(len(H) - 1):
        a, b = normalise_pair(frames[i], frames[i + 1])
        vals.append(overlap_ncc(a, b, np.linalg.inv(H[i]) @ H[i + 1])[0])
    return float(np.mean(vals))


def test_a_camera_turning_on_the_spot_agrees_with_its_neighbours_as_well_as_an_orb_chain(tmp_path):
    """rotate.mjpeg (a camera turning on the spot, far beyond a right angle): every frame placed, and neighbours
    placed by transforms.jsonl agree at least as well as a chained ORB + RANSAC places them. Its frames keep
    overlapping the first one, so before keyframes followed the turn (``mosaic.key_turn``) all were refined
    against frame 0 at ever larger angles, and neighbours agreed less than ORB's (0.877 against 0.879)."""
    clip = need(DATA / "video" / "rotate.mjpeg")
    r = run_cli("stitch", str(clip), "-o", str(tmp_path), "--record", "off", timeout=600)
    assert r.returncode == 0, r.stderr
    recs = [json.loads(line) for line in (tmp_path / "transforms.jsonl").read_text().splitlines()]
    frames = _frames(clip, len(recs))
    assert all(rec["status"] == "ok" for rec in recs)
    ours = _neighbour_ncc(frames, [np.reshape(rec["H"], (3, 3)) for rec in recs])
    orb = _neighbour_ncc(frames, _orb_chain(frames))
    assert ours >= orb, (ours, orb)
    counters = json.loads((tmp_path / "summary.json").read_text())["stages"]["mosaic/0"]["counters"]
    assert counters["keyframes"] >= 4


def test_a_frame_of_another_place_is_failed_with_its_kind_and_counted(tmp_path, sample_frames):
    """Twelve airplane01 frames with a street frame in the middle: that frame fails with a reason, its
    rejection is counted by kind (rejected_<kind>, one per failed frame), and the frames after it are placed."""
    street = _frames(need(DATA / "video" / "test3.mp4"), 1)[0]
    folder = tmp_path / "frames"
    folder.mkdir()
    for k in range(12):
        img = cv2.resize(street, sample_frames[0].shape[::-1]) if k == 6 else sample_frames[2 * k]
        cv2.imwrite(str(folder / f"{k:03d}.png"), img)
    out = tmp_path / "out"
    r = run_cli("stitch", str(folder), "-o", str(out), "--record", "off", "--set", "mosaic.adjust=false")
    assert r.returncode == 0, r.stderr
    recs = [json.loads(line) for line in (out / "transforms.jsonl").read_text().splitlines()]
    assert recs[6]["status"] == "failed" and recs[6]["reason"]
    assert all(rec["status"] == "ok" for k, rec in enumerate(recs) if k != 6), [rec["reason"] for rec in recs]
    counters = json.loads((out / "summary.json").read_text())["stages"]["register/0"]["counters"]
    rejected = {k: v for k, v in counters.items() if k.startswith("rejected_")}
    assert sum(rejected.values()) == counters["failed"] >= 1, counters


def _shift(dx: float, dy: float = 0.0) -> np.ndarray:
    return np.array([[1.0, 0, dx], [0, 1, dy], [0, 0, 1]])


def test_a_jump_against_the_flight_so_far_is_named_and_a_steady_or_turning_flight_is_not():
    steady = [_shift(6.0 * k) for k in range(9)]
    assert motion_problem(_shift(6.0 * 9), steady, SHAPE) == ""
    assert motion_problem(_shift(6.0 * 8, -6.0), steady, SHAPE) == ""       # a turn at the same speed
    assert motion_problem(_shift(6.0 * 8 + 70), steady, SHAPE) == ""        # under a fifth of the diagonal
    why = motion_problem(_shift(6.0 * 8 + 120), steady, SHAPE)
    assert why.startswith("implausible jump") and "120 px" in why, why
    survey = [_shift(150.0 * k) for k in range(5)]                          # half-frame steps: a big one is fine
    assert motion_problem(_shift(150.0 * 4 + 20, 180.0), survey, SHAPE) == ""
    assert motion_problem(_shift(500.0), steady[:3], SHAPE) == ""           # too little history to judge


def test_a_frame_that_jumps_is_failed_counted_and_the_flight_goes_on(tmp_path):
    """Crops of a real orthophoto moving 4 px a frame, one of them displaced by 120 px (a glitched frame: its
    pair still registers, the overlap agrees): that frame fails as an implausible jump, is counted, and the
    frames after it are re-anchored on the canvas where they belong."""
    ortho = cv2.imread(str(need(DATA / "maps" / "odm_aukerman_orthophoto_preview_1053x810.png")), cv2.IMREAD_GRAYSCALE)
    folder = tmp_path / "frames"
    folder.mkdir()
    x = [4 * k + (120 if k == 10 else 0) for k in range(16)]
    for k, x0 in enumerate(x):
        cv2.imwrite(str(folder / f"{k:03d}.png"), ortho[300:540, 200 + x0: 520 + x0])
    out = tmp_path / "out"
    r = run_cli("stitch", str(folder), "-o", str(out), "--record", "off", "--set", "mosaic.adjust=false")
    assert r.returncode == 0, r.stderr
    recs = [json.loads(line) for line in (out / "transforms.jsonl").read_text().splitlines()]
    assert recs[10]["status"] == "failed" and recs[10]["reason"].startswith("implausible jump"), recs[10]
    for k, rec in enumerate(recs):
        if k != 10:
            assert rec["status"] == "ok", (k, rec["reason"])
            assert abs(np.reshape(rec["H"], (3, 3))[0, 2] - x[k]) < 1.0, (k, rec["H"])
    summary = json.loads((out / "summary.json").read_text())
    assert summary["rejected_implausible"].get("motion") == 1, summary["rejected_implausible"]


OBLIQUE = ("synthetic:frames=10,fps=1,altitude=240,speed=100,legs=1000,fov_deg=70,roll_deg=2,pitch_deg=2,"
           "exposure_s=0.002,tilt_deg=70,climb=1,water=0.1,map_size=1200,seed=3")


def test_an_oblique_flight_with_a_horizon_is_placed_by_its_ground(tmp_path):
    """Survey photos pitched 70 deg off nadir (the top sixth of each is sky), climbing to twice the altitude:
    every frame is placed, and nothing is painted where frame 0 (the map's plane) sees sky: all ground lies
    below frame 0's horizon in its plane, so paint above it is sky pasted on the map."""
    from stages.capture.simulate import Flight
    from stages.capture.sources import synthetic
    r = run_cli("stitch", OBLIQUE, "-o", str(tmp_path), "--record", "off", "--force")
    assert r.returncode == 0, r.stderr[-2000:]
    recs = [json.loads(line) for line in (tmp_path / "transforms.jsonl").read_text().splitlines()]
    assert [x["status"] for x in recs] == ["ok"] * 10, [x.get("reason") for x in recs]
    flight = Flight(*synthetic(OBLIQUE))
    C, R = flight.pose(0.0)
    h, w = SHAPE
    rows = np.arange(h) + 0.5
    down = (np.column_stack([np.full(h, w / 2), rows, np.ones(h)]) @ np.linalg.inv(flight.K).T @ R)[:, 2]
    horizon = int(np.argmax(down > 0))  # first row of frame 0 that sees the ground
    assert horizon > 20
    H0 = np.reshape(recs[0]["H"], (3, 3))
    mosaic = cv2.imread(str(tmp_path / "mosaic.png"), cv2.IMREAD_COLOR)
    x0, y0 = int(round(H0[0, 2])), int(round(H0[1, 2]))
    top = y0 + horizon  # frame 0's horizon row in the mosaic (the map may begin below it: sky is not pasted)
    above = mosaic[:max(0, top), max(0, x0): x0 + w]
    assert int(above.max(initial=0)) == 0, f"{int((above.max(axis=2) > 0).sum())} sky pixels on the map"
    assert int(mosaic[max(0, top):, max(0, x0): x0 + w].max()) > 0  # and frame 0's ground is painted


@pytest.mark.parametrize("name, side", [("odm_aukerman_orthophoto_preview_1053x810.png", 810),
                                        ("vienna_schoenbrunn_ortho_30cm_1667px.tif", 1667)])
def test_an_oblique_turn_with_the_gyro_is_placed_on_a_level_map(tmp_path, name, side):
    """Survey photos pitched 65 deg off nadir, a second apart, climbing and turning 60 deg twice
    (bench/oblique.py's turn flights), with the gyro: after a turn frame 0's plane sees the new ground at
    grazing angles, so only the gyro's level map can hold it. Every frame is placed on the ground within 12 px,
    median 3 (at its nearest ground, against the simulator's truth), and the map is the ground's size: before,
    8 of 30 were placed, on Aukerman on a 470 Mpx canvas of frame 0's far ground stretched up to its horizon."""
    from stages.capture.simulate import Flight
    from stages.capture.sources import synthetic
    ortho = need(DATA / "maps" / name)
    leg = round(0.6 * side)
    spec = (f"synthetic:map={ortho},frames=30,fps=1,altitude={0.2 * side:.0f},speed={0.09 * side:.0f},fov_deg=70,"
            f"roll_deg=2,pitch_deg=2,exposure_s=0.002,water=0.12,climb=2,tilt_deg=65,legs={leg}/60/{leg}/60,seed=65")
    r = run_cli("stitch", spec, "-o", str(tmp_path), "--record", "off", "--set", "register.model=attitude",
                "--set", "register.focal_px=228.5")
    assert r.returncode == 0, r.stderr[-2000:]
    recs = [json.loads(line) for line in (tmp_path / "transforms.jsonl").read_text().splitlines()]
    assert [x["reason"] for x in recs if x["status"] != "ok"] == []
    errors = _ground_errors(recs, Flight(*synthetic(spec)))
    assert np.median(errors) < 3.0 and max(errors) < 12.0, np.round(errors, 1)
    mosaic = cv2.imread(str(tmp_path / "mosaic.png"))
    assert mosaic.shape[0] * mosaic.shape[1] < 16e6, mosaic.shape


@pytest.mark.parametrize("name, side", [("odm_aukerman_orthophoto_preview_1053x810.png", 810),
                                        ("vienna_schoenbrunn_ortho_30cm_1667px.tif", 1667)])
def test_a_steep_take_off_without_the_gyro_takes_the_large_corrections_its_overlap_agrees_with(tmp_path, name, side):
    """bench/oblique.py's straight take-off over a lake, 70 deg off nadir, no gyro: a few of its pairs the
    register stage chains off by tens of pixels at the corners (glint, grazing ground), more than
    mosaic.max_correction; the keyframe refinement finds the frame where the overlap correlates 0.95-0.99
    against 0.63-0.79 as predicted. Taking those corrections, every frame is within 6 px of the truth at its
    nearest ground, median 1.5: before, the frames stayed where the chain put them and ended 17-60 px off."""
    from stages.capture.simulate import Flight
    from stages.capture.sources import synthetic
    ortho = need(DATA / "maps" / name)
    spec = (f"synthetic:map={ortho},frames=30,fps=1,altitude={0.2 * side:.0f},speed={0.09 * side:.0f},fov_deg=70,"
            f"roll_deg=2,pitch_deg=2,exposure_s=0.002,water=0.12,climb=2,tilt_deg=70,legs={20 * side:.0f},seed=70")
    r = run_cli("stitch", spec, "-o", str(tmp_path), "--record", "off")
    assert r.returncode == 0, r.stderr[-2000:]
    recs = [json.loads(line) for line in (tmp_path / "transforms.jsonl").read_text().splitlines()]
    assert [x["reason"] for x in recs if x["status"] != "ok"] == []
    errors = _ground_errors(recs, Flight(*synthetic(spec)))
    assert np.median(errors) < 1.5 and max(errors) < 6.0, np.round(errors, 1)
    counters = json.loads((tmp_path / "summary.json").read_text())["stages"]["mosaic/0"]["counters"]
    assert counters.get("refined_beyond_limit", 0) >= 1, counters


def _ground_errors(recs: list[dict], flight) -> list[float]:
    """Each frame's placement relative to frame 0 against the simulator's truth: the largest error of six points
    of its nearest ground (the bottom quarter), in frame pixels there."""
    h, w = SHAPE
    ground = np.array([[x, y, 1.0] for x in (0, w / 2, w) for y in (0.75 * h, h)]).T
    F0, H0 = flight.frame_to_map(0), np.reshape(recs[0]["H"], (3, 3))
    errors = []
    for k, rec in enumerate(recs):
        F = flight.frame_to_map(k)
        true, got = F @ ground, F0 @ np.linalg.solve(H0, np.reshape(rec["H"], (3, 3))) @ ground
        err = np.linalg.norm(true[:2] / true[2] - got[:2] / got[2], axis=0).max()
        near = F @ np.array([[w / 2, h, 1.0], [w / 2 + 1, h, 1.0]]).T
        errors.append(err / np.linalg.norm(near[:2, 1] / near[2, 1] - near[:2, 0] / near[2, 0]))
    return errors


def test_a_folder_of_oblique_photos_and_their_imu_log_is_placed_on_the_level_map(tmp_path):
    """The user's way to the turn flight above: photos in a folder (a survey: every photo a keyframe, the graph
    solved over all) and the IMU's log, its mounting given. The level map's graph weighs each point in frame
    pixels: before, the far ground it magnifies decided the solve and the photos ended up to 6.6 px off."""
    from stages.capture.simulate import Flight
    from stages.capture.sources import synthetic
    ortho = need(DATA / "maps" / "odm_aukerman_orthophoto_preview_1053x810.png")
    spec = (f"synthetic:map={ortho},frames=30,fps=1,altitude=162,speed=73,fov_deg=70,roll_deg=2,pitch_deg=2,"
            "exposure_s=0.002,water=0.12,climb=2,tilt_deg=65,legs=486/60/486/60,seed=65")
    assert run_cli("simulate", spec, "-o", str(tmp_path / "sim")).returncode == 0
    r = run_cli("stitch", str(tmp_path / "sim" / "frames"), "-o", str(tmp_path / "out"), "--record", "off",
                "--fps", "1", "--attitude", str(tmp_path / "sim" / "attitude.csv"), "--set", "register.model=attitude",
                "--set", "register.focal_px=228.5", "--set", "register.imu_to_camera=x=x,y=y,z=z")
    assert r.returncode == 0, r.stderr[-2000:]
    recs = [json.loads(line) for line in (tmp_path / "out" / "transforms.jsonl").read_text().splitlines()]
    assert [x["reason"] for x in recs if x["status"] != "ok"] == []
    errors = _ground_errors(recs, Flight(*synthetic(spec)))
    assert max(errors) < 5.0, np.round(errors, 1)


def test_a_warp_beyond_the_horizon_line_is_refused_before_it_is_allocated():
    """A placement whose frame reaches the map's horizon line has no bounded footprint: the canvas says so
    (OversizePatch) rather than allocate it; one that magnifies past 128 Mpx likewise."""
    from stages.mosaic.canvas import OversizePatch, TiledCanvas
    c = TiledCanvas()
    img, wgt = np.zeros((240, 320, 3), np.uint8), np.ones((240, 320), np.float32)
    across = np.array([[1, 0, 0], [0, 1, 0], [0, -1 / 120, 1.0]])  # row 120 maps to infinity
    with pytest.raises(OversizePatch, match="horizon"):
        c.warp(img, wgt, across)
    with pytest.raises(OversizePatch, match="Mpx"):
        c.warp(img, wgt, np.diag([50.0, 50.0, 1.0]))
    x0, y0, patch, _ = c.warp(img, wgt, np.diag([2.0, 2.0, 1.0]))
    assert patch.shape == (480, 640, 3) and c.tiles() == 0
