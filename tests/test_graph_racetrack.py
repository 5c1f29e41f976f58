"""Loop closure live: a simulated racetrack flown twice. The second lap's frames must agree with the
first lap's where they cross, in what the mosaic stage published (updates, then the revisions the keyframe
graph sent as it closed the loop), and a replay of the recording must give every message again, bit for bit."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import run_cli
from pipeline.recording import read
from schemas.codec import decode_any
from schemas.messages import MosaicRevision, MosaicUpdate
from stages.capture.simulate import Flight, FlightConfig

LAP = 200  # frames per lap: 300 px out, a 180 deg turn at 90 deg/s, 300 px back, a turn (8 s at 25 fps)
FRAMES = 2 * LAP
RACETRACK = dict(legs="300/180/300/180", turn_rate_deg=90.0)
SPEC = f"synthetic:frames={FRAMES},seed=1,legs=300/180/300/180,turn_rate_deg=90"


def live_placements(recording: Path) -> list[tuple[int, dict[int, np.ndarray]]]:
    """What a live viewer knew after each published seq: the latest placement of every frame (its update,
    then any revisions), in publication order (seq; a seq's update before its revision)."""
    events = []
    for m in read(recording).messages:
        if m.topic.endswith("/mosaic/update") or m.topic.endswith("/mosaic/revision"):
            msg = decode_any(m.data)
            events.append((msg.seq, isinstance(msg, MosaicRevision), msg))
    events.sort(key=lambda e: (e[0], e[1]))
    known: dict[int, np.ndarray] = {}
    out = []
    for seq, _, msg in events:
        if isinstance(msg, MosaicUpdate) and msg.H is not None:
            known[msg.seq] = np.reshape(msg.H, (3, 3))
        elif isinstance(msg, MosaicRevision):
            for s, H in zip(msg.frames, msg.H):
                known[s] = np.reshape(H, (3, 3))
        out.append((seq, dict(known)))
    return out


def lap_disagreement(known: dict[int, np.ndarray], flight: Flight, ks: range) -> np.ndarray:
    """Per k: the largest corner distance between frame k+LAP placed relative to frame k and the truth."""
    c = np.array([[0, 0, 1], [320, 0, 1], [320, 240, 1], [0, 240, 1]], float).T
    out = []
    for k in ks:
        a = np.linalg.inv(known[k]) @ known[k + LAP]
        b = np.linalg.inv(flight.frame_to_map(k)) @ flight.frame_to_map(k + LAP)
        pa, pb = a @ c, b @ c
        out.append(float(np.linalg.norm(pa[:2] / pa[2] - pb[:2] / pb[2], axis=0).max()))
    return np.array(out)


@pytest.fixture(scope="module")
def racetrack(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("racetrack") / "run"
    r = run_cli("stitch", SPEC, "-o", str(out), "--record", "lean")
    assert r.returncode == 0, r.stderr
    return out


def test_the_second_lap_agrees_with_the_first_at_the_crossing_live(racetrack):
    flight = Flight(FlightConfig(frames=FRAMES, seed=1, **RACETRACK))
    timeline = live_placements(racetrack / "recording.mcap")
    counters = json.loads((racetrack / "summary.json").read_text())["stages"]["mosaic/0"]["counters"]
    assert counters["loop_edges"] >= 10 and counters["revised_frames"] > 0, counters
    crossing = range(0, 20)  # the start of the lap, flown again from seq LAP on
    after_loop = {seq: known for seq, known in timeline}
    # once the second lap has flown past the crossing (and the graph has matched it), live, not at the end
    live = after_loop[LAP + 40]
    assert all(k + LAP in live for k in crossing)
    # measured: 0.46 px median over the crossing, 1.06 px for the worst frame (with the gyro: 0.12 and 0.83)
    e = lap_disagreement(live, flight, crossing)
    assert np.median(e) < 0.5 and e.max() < 2.0, e
    final = timeline[-1][1]
    e = lap_disagreement(final, flight, crossing)
    assert np.median(e) < 0.5 and e.max() < 2.0, e
    # the files at the end hold what the live messages said
    recs = [json.loads(line) for line in (racetrack / "transforms.jsonl").read_text().splitlines()]
    H0 = np.reshape(recs[0]["H"], (3, 3))
    for rec in recs[::37]:
        rel_file = np.linalg.inv(H0) @ np.reshape(rec["H"], (3, 3))
        rel_live = np.linalg.inv(final[0]) @ final[rec["seq"]]
        assert np.allclose(rel_file / rel_file[2, 2], rel_live / rel_live[2, 2], atol=1e-6)


def test_mosaic_png_shows_every_frame_where_transforms_jsonl_puts_it(racetrack):
    """After the revisions (the loop closure moves most of the first lap), the final pixels and the final
    transforms are one map: each frame warped by its H looks like mosaic.png there."""
    mosaic = cv2.imread(str(racetrack / "mosaic.png"))
    recs = {r["seq"]: r for r in map(json.loads, (racetrack / "transforms.jsonl").read_text().splitlines())}
    diffs = []
    for f in Flight(FlightConfig(frames=FRAMES, seed=1, **RACETRACK)).frames():
        if f.seq % 10 or recs[f.seq]["H"] is None:
            continue
        H = np.reshape(recs[f.seq]["H"], (3, 3))
        warped = cv2.warpPerspective(f.image, H, mosaic.shape[1::-1], flags=cv2.INTER_LINEAR)
        inside = cv2.warpPerspective(np.full(f.image.shape[:2], 255, np.uint8), H, mosaic.shape[1::-1],
                                     flags=cv2.INTER_NEAREST)
        inside = cv2.erode(inside, np.ones((9, 9), np.uint8)) > 0
        diffs.append(float(np.abs(warped.astype(float) - mosaic.astype(float))[inside].mean()))
    assert len(diffs) == FRAMES // 10
    # measured: median 5.3, worst 13.6 (the turns); every frame shifted 1 px: 5.8, 3 px: 8.6; where the
    # canvas under a frame is unpainted, the difference is the frame's brightness (over 100 here)
    assert np.median(diffs) < 7 and max(diffs) < 20, diffs


def test_replay_of_the_racetrack_reproduces_every_revision(racetrack, tmp_path):
    r = run_cli("replay", str(racetrack / "recording.mcap"), "-o", str(tmp_path / "replay"), "--verify")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "all identical" in r.stdout
    revisions = [m for m in read(tmp_path / "replay" / "recording.mcap").messages
                 if m.topic.endswith("/mosaic/revision")]
    assert len(revisions) >= 5
