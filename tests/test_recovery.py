"""Faults on the real path: stage processes, the router and the orchestrator SIGKILLed mid-run, Ctrl-C. A
run with crashes gives the outputs of a clean run; every ending leaves a valid map of what was placed."""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import AIRPLANE, flapstitch, need
from pipeline.keys import Namespace
from pipeline.session import free_tcp_port, open_session
from pipeline.testing import flight_toml, stage_process


@pytest.fixture(scope="module")
def clean(tmp_path_factory) -> Path:
    """A clean stitch of airplane01: what every faulty run must reproduce."""
    out = tmp_path_factory.mktemp("clean") / "run"
    proc = flapstitch("stitch", str(need(AIRPLANE)), "-o", str(out), "--record", "off", "--run", "clean")
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    return out


def stage_pid(run: str, name: str, instance: str = "0", timeout: float = 30.0) -> int:
    """The pid of stage instance ``name/instance`` of run ``run``, once it runs."""
    deadline = time.monotonic() + timeout
    while (pid := stage_process(run, name, instance)) is None:
        assert time.monotonic() < deadline, f"no process for {name}/{instance} of run {run}"
        time.sleep(0.05)
    return pid


class Lines:
    """The stderr lines of a process, collected on a thread."""

    def __init__(self, proc) -> None:
        self.lines: list[str] = []
        self.thread = threading.Thread(target=lambda: self.lines.extend(iter(proc.stderr.readline, "")),
                                       daemon=True)
        self.thread.start()

    def placed(self) -> int:
        found = [int(m.group(1)) for line in list(self.lines) if (m := re.search(r"\] (\d+)/\d+ frames", line))]
        return max(found, default=0)

    def wait_placed(self, n: int, timeout: float = 120.0) -> int:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.placed() >= n:
                return self.placed()
            time.sleep(0.02)
        raise AssertionError(f"never placed {n} frames: {self.lines[-5:]}")


def assert_same_outputs(a: Path, b: Path) -> None:
    assert (a / "transforms.jsonl").read_text() == (b / "transforms.jsonl").read_text()
    ma, mb = cv2.imread(str(a / "mosaic.png")), cv2.imread(str(b / "mosaic.png"))
    assert ma.shape == mb.shape and np.array_equal(ma, mb)


# stitch's own supervision: a source, a sharded stage and the sink, each killed twice in one run, at frames
# placed (of 300); capture runs up to 128 frames ahead, so its kills come early
STITCH_KILLS = [(10, "capture", "0"), (40, "register", "1"), (80, "mosaic", "0"), (110, "capture", "0"),
                (150, "register", "1"), (200, "mosaic", "0")]


def test_stitch_survives_sigkills_of_its_stages_and_gives_the_clean_outputs(clean, tmp_path):
    """And its recording, which holds what the restarted instances published again, verifies."""
    from conftest import run_cli
    run = "kill-stitch"
    out = tmp_path / "run"
    proc = flapstitch("stitch", str(AIRPLANE), "-o", str(out), "--record", "lean", "--run", run,
                      "--instances", "register=2")
    lines = Lines(proc)
    try:
        for point, stage, instance in STITCH_KILLS:
            lines.wait_placed(point)
            os.kill(stage_pid(run, stage, instance), signal.SIGKILL)
            time.sleep(0.3)  # a later kill hits the restarted process, not the dying one
        proc.wait(240)
        lines.thread.join(5)
        assert proc.returncode == 0, lines.lines[-5:]
    finally:
        if proc.poll() is None:
            proc.kill()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["ended"] == "eos" and summary["frames_placed"] == 300
    assert summary["restarts"] == {"capture/0": 2, "register/1": 2, "mosaic/0": 2}
    assert summary["lost"] == {}
    assert_same_outputs(clean, out)
    r = run_cli("replay", str(out / "recording.mcap"), "-o", str(tmp_path / "replay"), "--verify")
    assert r.returncode == 0 and "all identical" in r.stdout, r.stdout + r.stderr[-2000:]


def launch_file(tmp_path: Path, port: int, run: str, out: Path, instances: int = 1, restarts: int = 5) -> Path:
    f = tmp_path / "flight.toml"
    f.write_text(flight_toml(AIRPLANE, port, run, out, instances=instances, max_restarts=restarts))
    return f


def start_launch(flight: Path) -> tuple[subprocess.Popen, Lines]:
    """``flapstitch launch FLIGHT``, returned once it says its router is up."""
    proc = flapstitch("launch", str(flight))
    lines = Lines(proc)
    deadline = time.monotonic() + 60
    while not any("router up" in line for line in lines.lines):
        if time.monotonic() > deadline or proc.poll() is not None:
            proc.kill()
            raise AssertionError(lines.lines)
        time.sleep(0.05)
    return proc, lines


class Placed:
    """Counts the distinct frames a run's mosaic has placed, from the bus."""

    def __init__(self, endpoint: str, run: str) -> None:
        self.seqs: set[int] = set()
        self.session = open_session("client", connect=[endpoint])
        key = Namespace(run, "main").key("mosaic", "update")
        self.sub = self.session.declare_subscriber(key, lambda s: self.seqs.add(_seq(s.payload.to_bytes())))

    def wait(self, n: int, timeout: float = 120.0) -> None:
        deadline = time.monotonic() + timeout
        while len(self.seqs) < n:
            assert time.monotonic() < deadline, f"only {len(self.seqs)} frames placed"
            time.sleep(0.02)

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


def _seq(payload: bytes) -> int:
    from schemas import MosaicUpdate, decode
    return decode(payload, MosaicUpdate).seq


def router_pid(launcher: int) -> int:
    for pid in os.listdir("/proc"):
        if pid.isdigit():
            try:
                stat = Path(f"/proc/{pid}/stat").read_text().split()
                cmd = Path(f"/proc/{pid}/cmdline").read_bytes()
            except OSError:
                continue
            if int(stat[3]) == launcher and b"pipeline.cli\x00router" in cmd:
                return int(pid)
    raise AssertionError("the launcher runs no router")


# every stage under launch: each killed twice in one run (at frames placed, of 300; capture's early, as it runs
# up to 128 frames ahead), all five at once (a relay or a laptop that reboots: each comes back to find the
# caches of the others gone), one register instance of two three times, and the router once (see the README)
STAGES = ["capture", "denoise", "register", "fuse", "mosaic"]
LAUNCH_KILLS = {
    "stages": (1, [(10, "capture", "0"), (35, "denoise", "0"), (60, "register", "0"), (85, "fuse", "0"),
                   (110, "mosaic", "0"), (140, "capture", "0"), (170, "denoise", "0"), (200, "register", "0"),
                   (225, "fuse", "0"), (250, "mosaic", "0")]),
    "all-at-once": (1, [(150, stage, "0") for stage in STAGES]),
    "register1of2": (2, [(30, "register", "1"), (120, "register", "1"), (210, "register", "1")]),
    "router": (1, [(120, "router", "")]),
}


@pytest.mark.parametrize("case", list(LAUNCH_KILLS))
def test_launch_survives_sigkills_and_gives_the_clean_outputs(clean, tmp_path, case):
    instances, kills = LAUNCH_KILLS[case]
    port, run, out = free_tcp_port(), f"launch-{case}", tmp_path / "out"
    proc, lines = start_launch(launch_file(tmp_path, port, run, out, instances=instances))
    placed = None
    try:
        placed = Placed(f"tcp/127.0.0.1:{port}", run)
        for point in sorted({p for p, _, _ in kills}):  # the victims of one point die together
            placed.wait(point)
            pids = [router_pid(proc.pid) if v == "router" else stage_pid(run, v, i) for p, v, i in kills if p == point]
            for pid in pids:
                os.kill(pid, signal.SIGKILL)
            time.sleep(1.0 if case == "router" else 0.3)  # the next kill hits a restarted process
        assert proc.wait(240) == 0, lines.lines[-8:]
        lines.thread.join(5)
    finally:
        if placed:
            placed.close()
        if proc.poll() is None:
            proc.kill()
    text = "".join(lines.lines)
    if case == "router":
        assert "router restarts: 1" in text, text[-2000:]
    else:
        for victim, instance in {(v, i) for _, v, i in kills}:
            times = sum(1 for _, v, i in kills if (v, i) == (victim, instance))
            assert f"'{victim}/{instance}': {times}" in text, text[-2000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["ended"] == "eos"
    assert summary["lost"] == {}, summary["lost"]
    assert_same_outputs(clean, out)


def test_the_surviving_instance_takes_over_the_share_of_one_that_stays_down(clean, tmp_path):
    port, run, out = free_tcp_port(), "takeover", tmp_path / "out"
    proc, lines = start_launch(launch_file(tmp_path, port, run, out, instances=2, restarts=0))
    placed = None
    try:
        placed = Placed(f"tcp/127.0.0.1:{port}", run)
        placed.wait(100)
        os.kill(stage_pid(run, "register", "1"), signal.SIGKILL)
        assert proc.wait(240) == 1, lines.lines[-8:]  # a stage gave up: said, and the exit code says it
        lines.thread.join(5)
    finally:
        if placed:
            placed.close()
        if proc.poll() is None:
            proc.kill()
    assert "register/1 exited with code -9 after 0 restarts; giving up on it" in "".join(lines.lines)
    assert_same_outputs(clean, out)
    assert "taken_over" in json.loads((out / "summary.json").read_text())["stages"]["register/0"]["counters"]


@pytest.mark.parametrize("how", ["ctrl-c", "sigkill"])
def test_an_interrupted_paced_run_leaves_the_map_of_every_frame_placed(tmp_path, how):
    out = tmp_path / "run"
    proc = flapstitch("stitch", str(need(AIRPLANE)), "-o", str(out), "--rate", "1", "--run", f"stop-{how}")
    lines = Lines(proc)
    try:
        before = lines.wait_placed(150)  # half way, at the camera's own 25 fps
        proc.send_signal(signal.SIGINT if how == "ctrl-c" else signal.SIGKILL)
        code = proc.wait(60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert code == (130 if how == "ctrl-c" else -9)
    deadline = time.monotonic() + 30  # after a SIGKILL the stages save on their own (they outlive no parent)
    while not (out / "transforms.jsonl").is_file() or \
            len((out / "transforms.jsonl").read_text().splitlines()) < before:
        assert time.monotonic() < deadline, "the outputs were not written"
        time.sleep(0.2)
    time.sleep(1.0)
    records = [json.loads(r) for r in (out / "transforms.jsonl").read_text().splitlines()]
    assert len(records) >= before and len(records) < 300
    assert [r["seq"] for r in records] == list(range(len(records)))
    assert all(r["status"] == "ok" for r in records)
    mosaic = cv2.imread(str(out / "mosaic.png"))
    assert mosaic is not None and mosaic.shape[0] > 240 and mosaic.shape[1] > 320
    if how == "ctrl-c":
        summary = json.loads((out / "summary.json").read_text())
        assert summary["ended"] == "interrupted"
    deadline = time.monotonic() + 30  # and no stage outlives the run (one hung in its signal handler)
    while left := processes_of(out):
        assert time.monotonic() < deadline, f"stage processes outlived the run: {left}"
        time.sleep(0.5)
    if how == "ctrl-c":  # the checkpoints served restarts within the run: nothing of them is left behind
        assert not (out / ".state").exists()


def processes_of(out: Path) -> list[str]:
    """The command lines of running processes that name ``out`` (a run's stages name its state folder)."""
    found = []
    for proc in Path("/proc").iterdir():
        try:
            cmd = (proc / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if str(out) in cmd and "pytest" not in cmd:
            found.append(cmd[:120])
    return found


def test_a_file_paced_as_a_live_camera_drops_what_the_pipeline_cannot_take_and_replays_exactly(tmp_path):
    """--live: the source never waits for the pipeline; what has no room is dropped once, in capture, is a
    failed frame with its reason, and is in the recording, so a replay reproduces the live run."""
    from conftest import run_cli
    out = tmp_path / "live"
    # 20 times the clip's 25 fps: the source outruns the pipeline, whatever the machine
    r = run_cli("stitch", str(need(AIRPLANE)), "-o", str(out), "--rate", "20", "--live",
                "--set", "capture.max_frames=200")
    assert r.returncode == 0, r.stderr
    summary = json.loads((out / "summary.json").read_text())
    records = [json.loads(line) for line in (out / "transforms.jsonl").read_text().splitlines()]
    assert len(records) == 200 and summary["frames_in"] == 200
    dropped = [rec for rec in records if "pipeline busy" in rec["reason"]]
    assert summary["frames_dropped"] == len(dropped) > 0
    assert all(rec["status"] == "failed" and rec["H"] is None for rec in dropped)
    r = run_cli("replay", str(out / "recording.mcap"), "-o", str(tmp_path / "replay"), "--verify")
    assert r.returncode == 0, r.stdout + r.stderr


def live_stitch_killing(tmp_path: Path, victim: str, *args: str) -> Path:
    """A stitch of airplane01 paced as a live camera whose ``victim`` stage is SIGKILLed at 60 frames placed;
    returns its output folder once it has ended (by itself, exit code 0)."""
    out, run = tmp_path / "live", f"live-{victim}"
    proc = flapstitch("stitch", str(need(AIRPLANE)), "-o", str(out), "--rate", "1", "--live", "--record", "off",
                      "--run", run, *args)
    lines = Lines(proc)
    try:
        lines.wait_placed(60)
        os.kill(stage_pid(run, victim), signal.SIGKILL)
        assert proc.wait(120) == 0, lines.lines[-5:]
    finally:
        if proc.poll() is None:
            proc.kill()
    return out


def test_a_live_capture_that_crashes_numbers_on_after_what_every_stage_holds_and_says_what_it_lost(tmp_path):
    """A camera's frames during its outage are gone: the restarted capture says so at once and goes on after
    the highest seq any stage holds, so nothing waits for seqs that cannot come and the flight goes on."""
    out = live_stitch_killing(tmp_path, "capture", "--set", "capture.max_frames=150")
    said = re.search(r"restarted during a live capture: the frames of the outage are lost; seqs go on at (\d+)",
                     (out / "logs" / "capture-0.log").read_text())
    assert said, "the restarted capture did not say what it lost"
    offset = int(said.group(1))
    summary = json.loads((out / "summary.json").read_text())
    assert summary["ended"] == "eos" and summary["restarts"] == {"capture/0": 1}
    assert summary["errors_reported"] >= 1 and summary["lost"] == {}
    assert summary["frames_in"] == offset + 150  # the restarted camera's frames number on after the outage
    records = [json.loads(line) for line in (out / "transforms.jsonl").read_text().splitlines()]
    assert [r["seq"] for r in records] == list(range(offset + 150))
    assert sum(r["status"] == "ok" for r in records[:60]) >= 40  # a loaded machine may drop a few, once


def test_a_live_flight_whose_denoise_crashes_takes_frames_again_once_it_is_back(tmp_path):
    """While a transform restarts, the live source drops what has no room (once, recorded); once it is back
    (its history collected although the live stream never goes quiet) frames flow again."""
    out = live_stitch_killing(tmp_path, "denoise")
    summary = json.loads((out / "summary.json").read_text())
    assert summary["ended"] == "eos" and summary["restarts"] == {"denoise/0": 1} and summary["lost"] == {}
    records = [json.loads(line) for line in (out / "transforms.jsonl").read_text().splitlines()]
    assert [r["seq"] for r in records] == list(range(300))
    busy = [r["seq"] for r in records if "pipeline busy" in r["reason"]]
    assert busy and max(busy) < 250, f"the source still drops at the end: {len(busy)} dropped, the last {max(busy)}"
