"""Supervised children (pipeline.processes): a child that gives up is reported by its exit code and the last
error its log shows, not by whatever line it logged last."""
from __future__ import annotations

import sys
import time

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
