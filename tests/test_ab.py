"""``flapstitch ab`` on the shipped recording: the report and pictures, a register implementation plugged in
from a temporary file, a variant that crashes reported while the others complete, and a variant's outputs
equal to a plain replay with its settings."""
from __future__ import annotations

import json

import cv2
import pytest

from conftest import ROOT, run_cli
from pipeline.recording import read

SHIPPED = ROOT / "recordings" / "airplane01-120.mcap"

MINE = '''
from stages.register.stage import RegisterStage


class MyRegister(RegisterStage):
    """The built-in register stage under another name: the same outputs."""
'''

CRASH = '''
from stages.register.stage import RegisterStage


class Crash(RegisterStage):
    def process(self, seq, inputs):
        if seq >= 5:
            raise RuntimeError("this register implementation crashes from seq 5 on")
        return super().process(seq, inputs)
'''


@pytest.fixture(scope="module")
def ab_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ab")
    (tmp / "mine.py").write_text(MINE)
    (tmp / "crash.py").write_text(CRASH)
    out = tmp / "ab"
    r = run_cli("ab", str(SHIPPED), "-o", str(out), "--a", "register.search=full",
                "--b", f"register.impl={tmp / 'mine.py'}:MyRegister", "--c", f"register.impl={tmp / 'crash.py'}:Crash",
                timeout=900)
    return tmp, out, r


def test_ab_writes_the_report_and_pictures_and_reports_the_crashing_variant(ab_run):
    _, out, r = ab_run
    assert r.returncode == 1, r.stderr  # not every variant completed
    report = json.loads((out / "report.json").read_text())
    a, b, c = (report["variants"][k] for k in "abc")
    assert a["outcome"] == b["outcome"] == "complete"
    assert c["outcome"].startswith("crashed: register/0") and "crashes from seq 5 on" in c["outcome"]
    assert a["frames_placed"] == b["frames_placed"] == 120
    assert a["search_points_per_block"] > 5 * b["search_points_per_block"] > 0  # full search against diamond
    for v in (a, b):
        assert 0.5 < v["ncc_neighbours"] <= 1 and v["ncc_gap30"] is not None
        assert set(v["ms_per_frame"]) >= {"register/0", "mosaic/0"} and v["map_size"][0] > 320
        assert all(t["frames"] == 120 and 0 < t["ms_p50"] <= t["ms_p95"] for t in v["ms_per_frame"].values())
    assert c["ms_per_frame"]["register/0"]["frames"] == 5  # its time plot ends where it crashed
    assert "b_vs" not in b and "placement_shift_vs_a_px" in b
    md = (out / "report.md").read_text()
    assert "| a | register.search=full | complete | 120 |" in md and "crashed" in md
    assert report["partial"] is None and "incomplete" not in md and "incomplete" not in r.stdout
    for pic in report["pictures"]:
        assert cv2.imread(str(out / pic)) is not None, pic
    assert {"mosaics.png", "diff_a_b.png", "frames.png", "times.png"} <= set(report["pictures"])
    assert cv2.imread(str(out / "times.png")).shape[0] >= 4 * 300  # a plot per stage the variants re-ran


def test_the_ab_recording_keeps_each_variants_configuration_and_replays_as_that_variant(ab_run, tmp_path):
    _, out, _ = ab_run
    rec = read(out / "recording.mcap")
    assert json.loads(rec.configs("a")["register/0"]["config"])["search"] == "full"
    assert json.loads(rec.configs("b")["register/0"]["config"])["search"] == "diamond"
    assert rec.configs("b")["register/0"]["impl"].endswith("mine.py:MyRegister") and rec.configs() == {}
    r = run_cli("replay", str(out / "recording.mcap"), "-o", str(tmp_path / "a"), "--variant", "a", "--from",
                "register", "--verify")
    assert r.returncode == 0 and "all identical" in r.stdout, r.stdout + r.stderr


def test_a_variant_equals_a_plain_replay_with_its_settings(ab_run, tmp_path):
    tmp, out, _ = ab_run
    r = run_cli("replay", str(SHIPPED), "-o", str(tmp_path / "plain"), "--set", "register.search=full",
                "--record", "off")
    assert r.returncode == 0, r.stderr
    assert (out / "a" / "transforms.jsonl").read_bytes() == (tmp_path / "plain" / "transforms.jsonl").read_bytes()
    # the built-in stage under another name from a file outside the project: the recording's own outputs
    r = run_cli("replay", str(SHIPPED), "-o", str(tmp_path / "recorded"), "--record", "off")
    assert r.returncode == 0, r.stderr
    assert (out / "b" / "transforms.jsonl").read_bytes() == (tmp_path / "recorded" / "transforms.jsonl").read_bytes()


def test_ab_says_what_is_wrong_in_one_line(tmp_path):
    for args, words in ((["--a", "register.search=full"], "give at least two variants"),
                        (["--a", "regster.search=full", "--b"], "no stage 'regster'"),
                        (["--a", "register.nosuch=1", "--b"], "unknown parameter register.nosuch"),
                        (["--a", "register.impl=nosuch:X", "--b"], "cannot load stage implementation nosuch:X")):
        r = run_cli("ab", str(SHIPPED), "-o", str(tmp_path / "x"), *args)
        assert r.returncode == 2 and words in r.stderr and "Traceback" not in r.stderr, r.stderr
