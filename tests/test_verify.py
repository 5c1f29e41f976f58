"""`replay --verify` cannot lie: an incomplete or damaged recording fails in one line (how many frames were
replayed of how many the recording promises) unless --allow-partial; recordings of any instance count
verify; a replay from a stage whose inputs the recording lacks stops at once."""
from __future__ import annotations

import json
import re
import time
from pathlib import Path

import pytest

from conftest import ROOT, SAMPLE, run_cli
from pipeline.recording import read

SHIPPED = ROOT / "recordings" / "airplane01-120.mcap"


def stitch(out: Path, *args: str) -> Path:
    r = run_cli("stitch", str(SAMPLE), "-o", str(out), *args)
    assert r.returncode == 0, r.stderr
    return out / "recording.mcap"


def replay(rec: Path, out: Path, *args: str):
    r = run_cli("replay", str(rec), "-o", str(out), *args)
    assert "Traceback" not in r.stderr, r.stderr
    return r


def verdict(r) -> list[str]:
    return [ln for ln in r.stdout.splitlines() if ln.startswith("verify:")]


@pytest.fixture(scope="module")
def lean(tmp_path_factory) -> Path:
    """A lean recording of the sample made here (so its floats are this machine's)."""
    return stitch(tmp_path_factory.mktemp("lean") / "run", "--record", "lean")


def test_a_recording_cut_short_fails_verify_unless_partial_is_allowed(lean, tmp_path):
    cut = tmp_path / "cut.mcap"
    data = lean.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 5])
    r = replay(cut, tmp_path / "a", "--verify")
    assert r.returncode == 1, r.stdout + r.stderr
    lines = verdict(r)
    n = json.loads((tmp_path / "a" / "summary.json").read_text())["frames_in"]
    assert 0 < n < 120
    why = r"\(the file ends mid-record \(cut short\)\)"
    m = re.fullmatch(rf"verify: FAILED: replayed {n} (of the (\d+) frames the recording promises {why}|frames of an "
                     rf"incomplete recording {why}, which does not say how many it should hold); --allow-partial "
                     r"verifies what it holds", lines[0])
    assert len(lines) == 1 and m and (m.group(2) is None or int(m.group(2)) > n), r.stdout
    r = replay(cut, tmp_path / "b", "--verify", "--allow-partial")
    assert r.returncode == 0 and verdict(r)[0].endswith("all identical"), r.stdout


def test_ab_of_a_recording_cut_short_says_so(tmp_path):
    cut = tmp_path / "cut.mcap"
    data = SHIPPED.read_bytes()
    cut.write_bytes(data[: len(data) * 4 // 5])
    r = run_cli("ab", str(cut), "-o", str(tmp_path / "ab"), "--a", "--b", "register.search=tss")
    assert r.returncode == 0, r.stdout + r.stderr
    n = json.loads((tmp_path / "ab" / "report.json").read_text())["frames"]
    assert 0 < n < 120 and f"note: replayed {n} frames of an incomplete recording" in r.stdout, r.stdout
    assert "**Incomplete**: replayed" in (tmp_path / "ab" / "report.md").read_text()


def test_bytes_overwritten_mid_file_fail_verify_with_the_promised_count(lean, tmp_path):
    bad = tmp_path / "bad.mcap"
    data = bytearray(lean.read_bytes())
    data[len(data) // 2: len(data) // 2 + 8] = b"\x00\x11\x22\x33\x44\x55\x66\x77"
    bad.write_bytes(bytes(data))
    assert read(bad).complete is False
    r = replay(bad, tmp_path / "a", "--verify")
    assert r.returncode == 1, r.stdout + r.stderr
    n = json.loads((tmp_path / "a" / "summary.json").read_text())["frames_in"]
    assert n < 120
    assert verdict(r)[0].startswith(f"verify: FAILED: replayed {n} of the 120 frames the recording promises ("), \
        r.stdout


def test_a_complete_recording_verifies_and_says_nothing_is_missing(lean, tmp_path):
    r = replay(lean, tmp_path / "a", "--verify")
    assert r.returncode == 0 and verdict(r) and verdict(r)[0].endswith("all identical"), r.stdout
    assert json.loads((tmp_path / "a" / "summary.json").read_text())["partial"] is None


def test_recordings_of_any_instance_count_verify(tmp_path):
    two = stitch(tmp_path / "two", "--record", "lean", "--instances", "register=2")
    eos = [m for m in read(two).messages if m.topic.endswith("/register/eos")]
    assert len(eos) == 2  # one end of stream per instance
    for args in ((), ("--instances", "register=2"), ("--instances", "register=3")):
        out = tmp_path / f"replay{len(args)}{args[-1][-1] if args else ''}"
        r = replay(two, out, "--verify", *args)
        assert r.returncode == 0 and verdict(r)[0].endswith("all identical"), r.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert {"register/0", "register/1", "register/2"} <= set(summary["stages"])


def test_a_replay_from_a_stage_whose_inputs_the_recording_lacks_stops_at_once(tmp_path):
    t = time.monotonic()
    r = replay(SHIPPED, tmp_path / "a", "--from", "register")
    assert time.monotonic() - t < 20
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "holds no denoise/frame messages" in lines[0] and "--from denoise" in lines[0], r.stderr
    assert not (tmp_path / "a").exists()


def test_replay_options_are_checked_before_anything_starts(tmp_path):
    for args, words in ((["--rate", "inf"], "--rate inf"), (["--rate", "nan"], "--rate nan"),
                        (["--instances", "mosaic=2"], "mosaic is sequential"),
                        (["--instances", "capture=2"], "capture is not a stage of this run"),
                        (["--verify", "--record", "off"], "--verify compares the new recording"),
                        (["--set", "register.block=100000"], "register.block=100000 leaves 0 blocks")):
        r = replay(SHIPPED, tmp_path / "a", *args)
        assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and words in r.stderr, (args, r.stderr)
