"""Supervised children (pipeline.processes): a child that gives up is reported by its exit code and the last
error its log shows, not by whatever line it logged last; a stitch killed while its stages start up leaves a
summary that says it was running."""
from __future__ import annotations

import json
import os
import signal
import sys
import time

from conftest import SAMPLE, flapstitch
from pipeline.processes import Child, Supervisor

SCRIPT = ("import sys; print('RuntimeError: the camera vanished', file=sys.stderr); "
          "print('register[0]: resuming at seq 0, publishing from seq 30', file=sys.stderr); sys.exit(3)")


def test_a_child_that_gives_up_says_its_exit_code_and_its_last_error(tmp_path):
    said: list[str] = []
    sup = Supervisor(0, said.append)
    child = sup.start(Child("register/0", [sys.executable, "-c", SCRIPT], tmp_path / "register.log"))
    deadline = time.monotonic() + 30
    gave_up: list[Child] = []
    while not gave_up and time.monotonic() < deadline:
        gave_up = sup.poll()
        time.sleep(0.05)
    assert gave_up == [child]
    assert child.why() == "exited with code 3: RuntimeError: the camera vanished"
    assert said and "RuntimeError: the camera vanished" in said[-1]
    sup.stop_all()


def test_a_stitch_killed_while_its_stages_start_up_leaves_a_summary_that_says_running(tmp_path):
    out = tmp_path / "out"
    proc = flapstitch("stitch", str(SAMPLE), "-o", str(out), "--record", "off")
    try:
        deadline = time.monotonic() + 60
        while not (out / "summary.json").exists():
            assert time.monotonic() < deadline and proc.poll() is None, proc.communicate()
            time.sleep(0.02)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the stitch and every stage it started
        proc.communicate()
    summary = json.loads((out / "summary.json").read_text())
    assert summary["ended"] == "running" and summary["frames_placed"] == 0
