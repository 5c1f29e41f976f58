"""``flapstitch status`` against a running pipeline (real router, real stage processes under ``launch``), and
the health model it shares with the view, fed real encoded heartbeats."""
from __future__ import annotations

import json
import re
import signal
import threading
import time
from pathlib import Path

from conftest import flapstitch, run_cli
from pipeline.health import Health
from schemas import ErrorReport, StageStatus, encode

STAGES = ["capture", "denoise", "register", "fuse", "mosaic"]


def synthetic_launch(tmp_path: Path, router: str, run: str, frames: int) -> Path:
    """A launch file: a simulated flight of ``frames`` frames through all five stages (two register
    instances) on ``router``, the mosaic written to tmp_path/<run>."""
    f = tmp_path / f"{run}.toml"
    f.write_text(f"""
[pipeline]
run = "{run}"
connect = "{router}"

[stages.capture]
set = {{ source = "synthetic:frames={frames},seed=3" }}
# the last name is the stage whose outputs return the credit: "mosaic", not "mosaic/0" (launch's default
# names instances, whose keys carry no outputs, so a flight longer than the credit window stalls)
wait_for = ["denoise/0", "register/0", "register/1", "fuse/0", "mosaic"]
[stages.denoise]
[stages.register]
instances = 2
[stages.fuse]
[stages.mosaic]
set = {{ output_dir = "{tmp_path / run}" }}
""")
    return f


class Launched:
    """``flapstitch launch FILE`` with its stderr collected."""

    def __init__(self, file: Path, *args: str) -> None:
        self.proc = flapstitch("launch", str(file), *args)
        self.lines: list[str] = []
        self.reader = threading.Thread(target=lambda: self.lines.extend(iter(self.proc.stderr.readline, "")),
                                       daemon=True)
        self.reader.start()

    def pids(self) -> dict[str, int]:
        found = (re.search(r"started (\S+) \(pid (\d+)\)", line) for line in list(self.lines))
        return {m.group(1): int(m.group(2)) for m in found if m}

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            self.proc.wait(20)


def status_json(router: str, run: str) -> dict:
    res = run_cli("status", "--connect", router, "--run", run, "--json", "--wait", "2.5", timeout=60)
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout)


def test_status_shows_the_graph_and_every_instance_of_a_running_pipeline(router, tmp_path):
    run = "t-status"
    launched = Launched(synthetic_launch(tmp_path, router, run, 400))
    try:
        deadline = time.monotonic() + 90
        while True:
            snap = status_json(router, run)
            rows = snap["runs"].get(f"{run}/main", {}).get("instances", [])
            if len(rows) == 6 and all(r["frames_out"] > 0 for r in rows):
                break
            assert time.monotonic() < deadline and launched.proc.poll() is None, (snap, launched.lines)
        r = snap["runs"][f"{run}/main"]
        assert r["graph"] == [{"stage": s, "instances": 2 if s == "register" else 1} for s in STAGES]
        assert [(x["stage"], x["instance"]) for x in rows] == [
            ("capture", "0"), ("denoise", "0"), ("register", "0"), ("register", "1"), ("fuse", "0"), ("mosaic", "0")]
        pids = launched.pids()
        for x in rows:
            assert x["state"] == "running" and x["alive"], x
            assert x["pid"] == pids[f"{x['stage']}/{x['instance']}"]
            assert x["fps"] > 0 and x["ms_p95"] >= x["ms_p50"] > 0, x
            assert x["lost"] == 0 and x["restarts"] == 0 and x["errors"] == 0, x
        # the two register instances share the seqs; each receives every frame
        reg = [x for x in rows if x["stage"] == "register"]
        assert all(x["frames_in"] >= x["frames_out"] for x in reg)
        text = run_cli("status", "--connect", router, "--run", run, "--wait", "1.5", timeout=60)
        assert text.returncode == 0, text.stderr
        assert f"run {run}/main: capture -> denoise -> register x2 -> fuse -> mosaic" in text.stdout
        assert len([line for line in text.stdout.splitlines() if " running " in line]) == 6, text.stdout
        assert launched.proc.wait(120) == 0, launched.lines
        after = run_cli("status", "--connect", router, "--run", run, "--wait", "1.5", timeout=60)
        assert after.stdout.strip() == "no stage instances on this router"
    finally:
        launched.stop()


def _beat(stage: str, instance: str, pid: int, processed: int, **counters: int) -> bytes:
    return encode(StageStatus(stage=stage, instance=instance, pid=pid, state="running", config_hash="h",
                              counters={"received": processed, "processed": processed, **counters},
                              ms_p50=2.0, ms_p95=5.0))


def test_the_health_model_derives_rates_losses_restarts_and_states_from_heartbeats():
    h = Health(stale_s=3.0)
    key = "fs/f1/main/register/0/status"
    h.on_alive("fs/f1/main/alive/register/0", True, 0.0)
    h.on_message(key, _beat("register", "0", 11, 10), 0.0)
    h.on_message(key, _beat("register", "0", 11, 35, missing=2, skipped=1, restarts=2), 1.0)
    h.on_message("fs/f1/main/register/0/error", encode(ErrorReport(
        stage="register", instance="0", key="fs/f1/main/denoise/frame", error="bad frame", seq=7)), 1.0)
    h.on_message("fs/f1/main/register/frame", b"not a heartbeat", 1.0)   # a stream key: not health
    h.on_message("fs/f1/main/fuse/0/status", b"\x93garbage", 1.0)
    row = h.snapshot(1.2)["runs"]["f1/main"]["instances"][0]
    assert (row["state"], row["fps"], row["lost"], row["losses"], row["restarts"]) == \
        ("running", 25.0, 3, {"missing": 2, "skipped": 1}, 2)
    assert row["errors"] == 1 and row["last_errors"] == [{"key": "fs/f1/main/denoise/frame", "seq": 7,
                                                          "error": "bad frame"}]
    assert h.undecodable == 1
    assert h.snapshot(5.0)["runs"]["f1/main"]["instances"][0]["state"] == "silent"
    h.on_alive("fs/f1/main/alive/register/0", False, 2.0)
    assert h.snapshot(2.5)["runs"]["f1/main"]["instances"][0]["state"] == "lost"
    # a restarted process (new pid) starts its counters again: no negative rate from the old ones
    h.on_alive("fs/f1/main/alive/register/0", True, 3.0)
    h.on_message(key, _beat("register", "0", 12, 0), 3.0)
    h.on_message(key, _beat("register", "0", 12, 20), 4.0)
    row = h.snapshot(4.0)["runs"]["f1/main"]["instances"][0]
    assert (row["state"], row["pid"], row["fps"]) == ("running", 12, 20.0)


def test_launch_says_which_stage_is_behind_and_which_are_still_resuming():
    from pipeline.launch import stuck
    from schemas import decode
    beats = {"register/0": _beat("register", "0", 11, 40, position=41), "fuse/0": _beat("fuse", "0", 12, 30,
                                                                                       position=31)}
    statuses = {k: decode(v, StageStatus) for k, v in beats.items()}
    assert stuck(statuses) == "fuse/0 waits at seq 31 while the furthest stage is at 41"
    # a restarted instance tells no position until it has resumed: not "waits at seq 0"
    statuses["mosaic/0"] = decode(_beat("mosaic", "0", 13, 0), StageStatus)
    assert stuck(statuses) == "mosaic/0 is resuming after a restart"
