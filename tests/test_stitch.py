"""``flapstitch stitch`` end to end: five stage processes on an embedded router, real video in, mosaic out."""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from conftest import AIRPLANE, SAMPLE, need, run_cli

SUMMARY_KEYS = {"frames_in", "frames_placed", "frames_failed", "frames_dropped", "wall_s", "fps", "stages"}


def read_run(out: Path) -> tuple[dict, list[dict], np.ndarray]:
    summary = json.loads((out / "summary.json").read_text())
    records = [json.loads(line) for line in (out / "transforms.jsonl").read_text().splitlines()]
    mosaic = cv2.imread(str(out / "mosaic.png"))
    assert mosaic is not None
    return summary, records, mosaic


def frames_of(video: Path) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(video))
    out = []
    while True:
        ok, img = cap.read()
        if not ok:
            return out
        out.append(img)


def check_placement(frames: list[np.ndarray], records: list[dict], mosaic: np.ndarray, every: int = 10) -> None:
    """Each frame warped by its H lands on mosaic pixels that look like it (H really maps into mosaic.png)."""
    for r in records[::every]:
        H = np.array(r["H"]).reshape(3, 3)
        img = frames[r["seq"]]
        warped = cv2.warpPerspective(img, H, mosaic.shape[1::-1], flags=cv2.INTER_LINEAR)
        inside = cv2.warpPerspective(np.full(img.shape[:2], 255, np.uint8), H, mosaic.shape[1::-1],
                                     flags=cv2.INTER_NEAREST)
        inside = cv2.erode(inside, np.ones((9, 9), np.uint8)) > 0
        diff = np.abs(warped.astype(float) - mosaic.astype(float))[inside].mean()
        assert diff < 25, f"frame {r['seq']} does not match the mosaic where its H puts it (mean diff {diff:.1f})"


def test_stitch_of_the_bundled_sample(tmp_path):
    out = tmp_path / "run"
    r = run_cli("stitch", str(SAMPLE), "-o", str(out))
    assert r.returncode == 0, r.stderr
    assert f"mosaic: {out / 'mosaic.png'}" in r.stdout
    summary, records, mosaic = read_run(out)
    assert SUMMARY_KEYS <= set(summary)
    assert summary["frames_in"] == 120 and summary["frames_placed"] == 120 and summary["frames_failed"] == 0
    pids = {v["pid"] for v in summary["stages"].values()}
    assert len(summary["stages"]) == 5 and len(pids) == 5
    assert all(v["ms_p95"] >= v["ms_p50"] > 0 for v in summary["stages"].values())
    lat = summary["latency_ms"]  # every frame's capture message to its mosaic update
    assert lat["frames"] == 120 and 0 < lat["p50"] <= lat["p95"] < 1000 * summary["wall_s"]
    assert [rec["seq"] for rec in records] == list(range(120))
    assert all(rec["status"] == "ok" and len(rec["H"]) == 9 and rec["source"] for rec in records)
    assert mosaic.shape[0] > 240 or mosaic.shape[1] > 320  # it grew beyond one frame
    assert (mosaic.sum(axis=2) > 0).mean() > 0.3
    check_placement(frames_of(SAMPLE), records, mosaic)
    assert (out / "recording.mcap").stat().st_size > 0
    assert "stitch [" in r.stderr  # progress was shown


def pair_errors(a: list[dict], b: list[dict], shape=(240, 320)) -> np.ndarray:
    """Per pair of consecutive frames, the largest corner distance between two runs' frame-to-frame
    transforms (H_{k-1}^-1 H_k), in pixels."""
    h, w = shape
    c = np.array([[0, 0, 1], [w, 0, 1], [w, h, 1], [0, h, 1]], float).T
    out = []
    for k in range(1, len(a)):
        rel = [np.linalg.inv(np.reshape(x[k - 1]["H"], (3, 3))) @ np.reshape(x[k]["H"], (3, 3)) for x in (a, b)]
        pa, pb = (r @ c for r in rel)
        out.append(np.linalg.norm(pa[:2] / pa[2] - pb[:2] / pb[2], axis=0).max())
    return np.array(out)


def test_airplane01_places_all_300_frames_and_diamond_agrees_with_full_search(tmp_path):
    runs = {}
    # the default run is checked against the frames; the two searches are compared on chained
    # registrations (mosaic.refine=none), where nothing but the search differs, over the first 120 frames
    # (full search is the suite's slowest stage)
    both = ["mosaic.refine=none", "capture.max_frames=120"]
    for name, sets in (("default", []), ("diamond", both), ("full", ["register.search=full", *both])):
        out = tmp_path / name
        r = run_cli("stitch", str(need(AIRPLANE)), "-o", str(out), "--record", "off",
                    *[a for x in sets for a in ("--set", x)])
        assert r.returncode == 0, r.stderr
        summary, records, mosaic = read_run(out)
        assert summary["frames_placed"] == (300 if name == "default" else 120), \
            [x for x in records if x["status"] != "ok"][:3]
        assert len({v["pid"] for v in summary["stages"].values()}) == 5
        runs[name] = records
        if name == "default":
            check_placement(frames_of(AIRPLANE), records, mosaic, every=25)
    err = pair_errors(runs["diamond"], runs["full"])
    assert np.median(err) < 0.5, np.median(err)
    assert np.percentile(err, 95) < 3.0


def test_a_frame_that_fails_is_reported_not_pasted(tmp_path, sample_frames):
    folder = tmp_path / "frames"
    folder.mkdir()
    for i in range(12):
        cv2.imwrite(str(folder / f"f{i:03d}.png"), sample_frames[i * 2])
    (folder / "f005.png").write_bytes(b"this is not a PNG")
    out = tmp_path / "run"
    r = run_cli("stitch", str(folder), "-o", str(out))
    assert r.returncode == 0, r.stderr
    summary, records, _ = read_run(out)
    bad = records[5]
    assert bad["status"] == "failed" and bad["H"] is None and "f005.png" in bad["reason"]
    assert summary["frames_in"] == 12 and summary["frames_failed"] == 1 and summary["frames_placed"] == 11
    assert summary["frames_unreadable"] == 1
