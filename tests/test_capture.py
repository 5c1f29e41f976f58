"""Capture and denoise: the flight simulator against its own ground truth, attitude logs, every source,
every denoise method through stitch."""
from __future__ import annotations

import json
import math
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import ROOT, SAMPLE, run_cli
from pipeline.recording import read
from schemas import Attitude, Frame, decode
from stages.capture import attitude, sources
from stages.capture.simulate import Flight, FlightConfig
from stages.denoise import core as denoise

CLEAN = "noise=0,vignetting=0,flicker=0,exposure_s=0,blur_samples=1"


def corner_error(H: np.ndarray, G: np.ndarray, w: int = 320, h: int = 240) -> float:
    c = np.array([[0, 0, 1], [w, 0, 1], [w, h, 1], [0, h, 1]], float).T
    a, b = H @ c, G @ c
    return float(np.linalg.norm(a[:2] / a[2] - b[:2] / b[2], axis=0).max())


def test_simulate_writes_frames_that_are_the_map_seen_through_the_written_homography(tmp_path):
    r = run_cli("simulate", f"synthetic:frames=12,seed=4,{CLEAN}", "-o", str(tmp_path))
    assert r.returncode == 0, r.stderr
    gt = [json.loads(line) for line in (tmp_path / "gt.jsonl").read_text().splitlines()]
    assert [g["seq"] for g in gt] == list(range(12))
    world = cv2.imread(str(tmp_path / "map.png"))
    for g in gt[::3]:
        frame = cv2.imread(str(tmp_path / g["file"]))
        H = np.array(g["H"]).reshape(3, 3)  # frame pixel -> map pixel
        expected = cv2.warpPerspective(world, H, (320, 240), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
        diff = np.abs(frame.astype(float) - expected.astype(float))
        assert diff.mean() < 3.0, diff.mean()
        q = np.array(g["q"])
        assert abs(np.linalg.norm(q) - 1) < 1e-9
    t, q = attitude.read_csv(tmp_path / "attitude.csv")
    assert len(t) > 12 * 200 / 25 - 2 and np.allclose(np.linalg.norm(q, axis=1), 1)
    assert np.allclose(attitude.at(t, q, gt[5]["stamp_ns"])[0], gt[5]["q"], atol=1e-6)
    # the folder is a source of its frames (stitch DIR), not of the map beside them
    assert [f.source for f in sources.frames(str(tmp_path), 25.0)] == [Path(g["file"]).name for g in gt]


def test_the_wing_beat_moves_and_blurs_the_view():
    still = Flight(FlightConfig(frames=6, roll_deg=0, pitch_deg=0, bob=0, seed=2))
    flap = Flight(FlightConfig(frames=6, exposure_s=0.02, seed=2))
    steps = lambda fl: [corner_error(np.linalg.inv(a.H) @ b.H, np.eye(3))  # noqa: E731
                        for a, b in zip(list(fl.frames())[:-1], list(fl.frames())[1:])]
    assert max(steps(flap)) > 3 * max(steps(still))
    sharp = [denoise.sharpness(f.image) for f in still.frames()]
    blurred = [denoise.sharpness(f.image) for f in flap.frames()]
    assert np.median(blurred) < np.median(sharp)


def test_the_reported_attitude_carries_the_configured_gyro_errors():
    from stages.register.core import quaternion_matrix
    exact = Flight(FlightConfig(frames=40, seed=2))
    noisy = Flight(FlightConfig(frames=40, seed=2, gyro_noise_deg=0.5))
    drift = Flight(FlightConfig(frames=40, seed=2, gyro_drift_deg_s=2.0))

    def angle(q1, q2) -> float:
        R = quaternion_matrix(q1) @ quaternion_matrix(q2).T
        return math.degrees(math.acos(np.clip((np.trace(R) - 1) / 2, -1, 1)))

    frames = {name: list(f.frames()) for name, f in (("exact", exact), ("noisy", noisy), ("drift", drift))}
    assert all(np.array_equal(a.image, b.image) for a, b in zip(frames["exact"], frames["noisy"]))
    errs = [angle(a.q, b.q) for a, b in zip(frames["exact"], frames["noisy"])]
    assert 0.3 < np.median(errs) < 1.5  # three axes of 0.5 deg white noise
    late = angle(frames["exact"][-1].q, frames["drift"][-1].q)
    assert abs(late - 2.0 * 39 / 25) < 0.05  # 2 deg/s of yaw drift after 39 frames at 25 fps
    assert angle(frames["exact"][0].q, frames["drift"][0].q) < 1e-6


def test_stitch_of_a_synthetic_flight_needs_no_data_and_follows_the_ground_truth(tmp_path):
    out = tmp_path / "run"
    spec = "synthetic:frames=60,seed=5"
    r = run_cli("stitch", spec, "-o", str(out))
    assert r.returncode == 0, r.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames_placed"] == 60
    records = [json.loads(line) for line in (out / "transforms.jsonl").read_text().splitlines()]
    truth = list(Flight(FlightConfig(frames=60, seed=5)).frames())
    H0, G0 = np.reshape(records[0]["H"], (3, 3)), truth[0].H
    errs = [corner_error(np.linalg.inv(H0) @ np.reshape(rec["H"], (3, 3)), np.linalg.inv(G0) @ t.H)
            for rec, t in zip(records, truth)]
    assert np.median(errs) < 3.0 and errs[-1] < 8.0, (np.median(errs), errs[-1])
    frames = [decode(m.data, Frame) for m in read(out / "recording.mcap").messages
              if m.topic.endswith("capture/frame")]
    assert all(f.attitude is not None for f in frames)


def paper_csv(path: Path, n: int) -> list[tuple[float, list[float]]]:
    """A gyro log in the paper's layout (ms, q_i, q_j, q_k, q_s): a slow yaw, every 10 ms from 0."""
    rows = []
    for i in range(n):
        t = 10.0 * i
        a = math.radians(0.5 * i) / 2
        rows.append((t, [math.cos(a), 0.0, 0.0, math.sin(a)]))
    path.write_text("Time (ms), q_i, q_j, q_k, q_s\n" + "".join(
        f"{t:.0f}, {q[1]:.7f}, {q[2]:.7f}, {q[3]:.7f}, {q[0]:.7f}\n" for t, q in rows))
    return rows


def test_a_folder_with_an_attitude_log_in_the_paper_layout_stitches_and_frames_carry_it(tmp_path, sample_frames):
    folder = tmp_path / "frames"
    folder.mkdir()
    for i in range(10):
        cv2.imwrite(str(folder / f"img_{i:02d}.jpg"), sample_frames[i * 3])
    paper_csv(tmp_path / "gyro.csv", 60)
    out = tmp_path / "run"
    r = run_cli("stitch", str(folder), "-o", str(out), "--attitude", str(tmp_path / "gyro.csv"), "--fps", "25")
    assert r.returncode == 0, r.stderr
    assert json.loads((out / "summary.json").read_text())["frames_placed"] == 10
    rec = read(out / "recording.mcap")
    frames = [decode(m.data, Frame) for m in rec.messages if m.topic.endswith("capture/frame")]
    att = [decode(m.data, Attitude) for m in rec.messages if m.topic.endswith("capture/attitude")]
    assert len(frames) == 10 and len(att) == 10
    for f in frames:  # frame i at 40 i ms: yaw 0.5 deg per 10 ms -> 2 i deg
        a = math.radians(2.0 * f.seq) / 2
        assert np.allclose(f.attitude, [math.cos(a), 0, 0, math.sin(a)], atol=1e-6)


def test_attitude_layouts_and_interpolation(tmp_path):
    paper_csv(tmp_path / "p.csv", 3)
    t, q = attitude.read_csv(tmp_path / "p.csv")
    assert list(t) == [0, 10_000_000, 20_000_000] and np.allclose(q[:, 0], np.cos(np.radians([0, 0.25, 0.5])))
    # scalar first, ns; the second sample is a 90 deg yaw written on the opposite hemisphere
    (tmp_path / "n.csv").write_text("0,1,0,0,0\n1000,-0.70710678,0,0,-0.70710678\n")
    t, q = attitude.read_csv(tmp_path / "n.csv")
    mid, inside = attitude.at(t, q, 500)
    assert inside and np.allclose(mid, [math.cos(math.pi / 8), 0, 0, math.sin(math.pi / 8)])
    assert attitude.at(t, q, 5000)[1] is False
    (tmp_path / "bad.csv").write_text("t_ns,qw\n1,2\n")
    with pytest.raises(attitude.AttitudeError, match="line 2: 2 columns where it needs five columns"):
        attitude.read_csv(tmp_path / "bad.csv")
    (tmp_path / "nan.csv").write_text("0,1,0,0,0\n1000,nan,0,0,0\n")
    with pytest.raises(attitude.AttitudeError, match="line 2: .* is not five finite numbers"):
        attitude.read_csv(tmp_path / "nan.csv")


@pytest.mark.parametrize("method", [m for m in denoise.METHODS if m != "none"])
@pytest.mark.parametrize("colour", [False, True])
def test_denoise_methods_remove_noise_from_a_real_frame(sample_frames, method, colour):
    clean = sample_frames[30]
    if colour:
        clean = cv2.cvtColor(clean, cv2.COLOR_GRAY2BGR)
    rng = np.random.default_rng(0)
    noisy = np.clip(clean + rng.normal(0, 12, clean.shape), 0, 255).astype(np.uint8)
    out = denoise.denoise(noisy, method, h=10.0, ksize=3)
    assert out.shape == clean.shape and out.dtype == np.uint8
    err = lambda a: np.abs(a.astype(float) - clean.astype(float)).mean()  # noqa: E731
    assert err(out) < 0.8 * err(noisy)
    assert denoise.sharpness(out) < denoise.sharpness(noisy)


def test_none_is_the_identity_and_unknown_methods_are_named(sample_frames):
    assert denoise.denoise(sample_frames[0], "none") is sample_frames[0]
    with pytest.raises(ValueError, match="methods are"):
        denoise.denoise(sample_frames[0], "wiener")


@pytest.mark.parametrize("source, words", [("camera:7", "camera:7"), ("synthetic:speed=fast", "not a number"),
                                           ("camera:x", "device number"), ("synthetic:fps=0", "fps=0.0 is outside"),
                                           ("synthetic:seed=1.5", "not a whole number")])
def test_bad_sources_give_one_line(tmp_path, source, words):
    r = run_cli("stitch", source, "-o", str(tmp_path / "o"))
    assert r.returncode != 0 and words in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr


def test_an_mcap_recording_is_a_source(tmp_path):
    out = tmp_path / "run"
    r = run_cli("stitch", str(ROOT / "recordings" / "airplane01-120.mcap"), "-o", str(out), "--record", "off")
    assert r.returncode == 0, r.stderr
    assert json.loads((out / "summary.json").read_text())["frames_placed"] == 120


def with_exif_orientation(jpeg: bytes, orientation: int) -> bytes:
    """The same JPEG with an EXIF segment saying ``orientation`` (6: turn 90 degrees clockwise to view)."""
    le = lambda v, n: v.to_bytes(n, "little")  # noqa: E731
    tiff = b"II*\x00" + le(8, 4) + le(1, 2) + le(0x0112, 2) + le(3, 2) + le(1, 4) + le(orientation, 2) + \
        b"\x00\x00" + le(0, 4)
    app1 = b"Exif\x00\x00" + tiff
    return jpeg[:2] + b"\xff\xe1" + (len(app1) + 2).to_bytes(2, "big") + app1 + jpeg[2:]


def test_a_folders_jpegs_travel_as_the_camera_wrote_them_unless_exif_turns_them(tmp_path, sample_frames):
    """capture.encoding=source (the default): a JPEG file's own bytes go on the bus (lossless, a fraction of
    the raw size) when they decode to the image the source meant; a photo that EXIF turns, or a PNG, goes
    as pixels."""
    from schemas import Image
    from stages.capture import sources
    from stages.imagemsg import to_array
    colour = cv2.applyColorMap(sample_frames[0] if sample_frames[0].ndim == 2 else
                               cv2.cvtColor(sample_frames[0], cv2.COLOR_BGR2GRAY), cv2.COLORMAP_JET)
    data = cv2.imencode(".jpg", colour)[1].tobytes()
    (tmp_path / "a.jpg").write_bytes(data)
    (tmp_path / "b.jpg").write_bytes(with_exif_orientation(data, 6))
    cv2.imwrite(str(tmp_path / "c.png"), colour)
    cv2.imwrite(str(tmp_path / "d.jpg"), cv2.cvtColor(colour, cv2.COLOR_BGR2GRAY))  # one component
    a, b, c, d = sources.read_folder(tmp_path, 25.0)
    assert a.jpeg == data and a.image.shape == (240, 320, 3)
    assert np.array_equal(to_array(Image(width=320, height=240, encoding="jpeg", data=a.jpeg)), a.image)
    assert b.jpeg is None and b.image.shape == (320, 240, 3)  # upright, as its EXIF says
    assert c.jpeg is None and d.jpeg is None and d.image.shape == (240, 320, 3)


def test_frames_larger_than_max_side_are_halved_by_scaled_decoding(tmp_path, sample_frames):
    """capture.max_side: a 1280x960 JPEG (EXIF-turned or not), a PNG and a video frame come at 1/2 for 800 and
    1/4 for 320, each with its own size kept; the halved JPEG is libjpeg's scaled decode of the whole one
    (close to area averaging); frames that fit come as they are, a JPEG still as its own bytes."""
    from stages.capture import sources
    from stages.imagemsg import decode_image
    big = cv2.resize(cv2.cvtColor(sample_frames[0], cv2.COLOR_GRAY2BGR), (1280, 960), interpolation=cv2.INTER_CUBIC)
    data = cv2.imencode(".jpg", big, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
    (tmp_path / "a.jpg").write_bytes(data)
    (tmp_path / "b.jpg").write_bytes(with_exif_orientation(data, 6))
    cv2.imwrite(str(tmp_path / "c.png"), big)
    whole = decode_image(data)[0]
    for side, shape in ((800, (480, 640, 3)), (320, (240, 320, 3))):
        a, b, c = sources.read_folder(tmp_path, 25.0, side)
        assert a.image.shape == c.image.shape == shape and b.image.shape == (shape[1], shape[0], 3)
        assert a.full_size == c.full_size == (1280, 960) and b.full_size == (960, 1280) and a.jpeg is None
        area = cv2.resize(whole, shape[1::-1], interpolation=cv2.INTER_AREA)
        assert np.abs(a.image.astype(int) - area).mean() < 3
    a, _, _ = sources.read_folder(tmp_path, 25.0, 1280)
    assert a.image.shape == (960, 1280, 3) and a.full_size is None and a.jpeg == data
    assert sources.first_size(str(tmp_path), 800) == (640, 480)
    video = tmp_path / "v.avi"
    out = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 25, (1280, 960))
    out.write(big)
    out.release()
    (frame,) = sources.frames(str(video), 25.0, max_side=800)
    assert frame.image.shape == (480, 640, 3) and frame.full_size == (1280, 960)
    assert sources.first_size(str(video), 800) == (640, 480)


def test_an_mjpeg_stream_is_split_at_its_frames_not_at_markers_inside_them(tmp_path):
    """An EXIF thumbnail is a whole JPEG (SOI to EOI) inside a frame's APP1, a scan holds 0xFF bytes stuffed as
    FF00, and a stream may hold text between its frames (an HTTP camera's multipart boundaries): each frame is
    still one JPEG, decoded as FFmpeg decodes the plain stream, and none is unreadable."""
    from stages.capture import mjpeg
    data = SAMPLE.read_bytes()
    starts = [m.start() for m in re.finditer(rb"\xff\xd8\xff", data)][:7]
    jpegs = [data[a:b] for a, b in zip(starts, starts[1:])]
    assert all(b"\xff\x00" in j for j in jpegs)
    thumb = cv2.imencode(".jpg", np.full((16, 16, 3), 90, np.uint8))[1].tobytes()
    app1 = b"Exif\x00\x00" + thumb
    first = jpegs[0][:2] + b"\xff\xe1" + (len(app1) + 2).to_bytes(2, "big") + app1 + jpegs[0][2:]
    boundary = b"\r\n--frame\r\nContent-Type: image/jpeg\r\n\r\n"
    (tmp_path / "plain.mjpeg").write_bytes(b"".join(jpegs))
    cam = tmp_path / "cam.mjpg"
    cam.write_bytes(first + boundary.join(jpegs[1:]) + boundary)
    assert list(mjpeg.split(cam.read_bytes())) == [first, *jpegs[1:]]
    cap = cv2.VideoCapture(str(tmp_path / "plain.mjpeg"))
    got = list(sources.frames(str(cam), 25.0))
    assert [f.source for f in got] == [f"cam.mjpg#{i}" for i in range(6)] and not any(f.reason for f in got)
    assert all(np.array_equal(f.image, cap.read()[1]) for f in got)
    assert sources.count(str(cam)) == 6 and sources.first_size(str(cam)) == (320, 240)
