"""Crash recovery under chaos: ``flapstitch launch`` runs of a clip whose stage processes are SIGKILLed at
random (1-3 at once, at seeded points of the flight), each compared with a clean stitch of the same clip.
A run passes when it ends by itself and its transforms.jsonl and mosaic.png equal the clean run's. Prints a
table and writes it to ``--out``.

Usage: .venv/bin/python bench/chaos.py [--clip FILE] [--runs N] [--kills K] [--seed S] [--instances N,M]
       [--out FILE] [--smoke]
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import random
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from pipeline.keys import Namespace  # noqa: E402
from pipeline.session import free_tcp_port, open_session  # noqa: E402
from pipeline.testing import flight_toml, stage_process  # noqa: E402
from schemas import MosaicUpdate, decode  # noqa: E402

DATA = Path(os.environ.get("FLAPSTITCH_DATA", ROOT.parent / "shared" / "data"))
STAGES = ["capture", "denoise", "register", "fuse", "mosaic"]


def same(a: Path, b: Path) -> bool:
    if (a / "transforms.jsonl").read_text() != (b / "transforms.jsonl").read_text():
        return False
    ma, mb = cv2.imread(str(a / "mosaic.png")), cv2.imread(str(b / "mosaic.png"))
    return ma is not None and mb is not None and ma.shape == mb.shape and bool(np.array_equal(ma, mb))


def chaos_run(clip: Path, limit: int, frames: int, clean: Path, folder: Path, seed: int, kills: int,
              instances: int) -> dict:
    """One launch run of ``frames`` frames with ``kills`` kill points; returns what happened."""
    rng = random.Random(seed)
    port, run = free_tcp_port(), f"chaos{seed}"
    pool = [(s, "0") for s in STAGES] + [("register", str(i)) for i in range(1, instances)]
    points = sorted(rng.sample(range(3, frames - 5), kills))
    flight = folder / "flight.toml"
    flight.write_text(flight_toml(clip, port, run, folder / "out", instances=instances, max_restarts=50,
                                  max_frames=limit))
    proc = subprocess.Popen([sys.executable, "-m", "pipeline.cli", "launch", str(flight)], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True)
    err: list[str] = []
    threading.Thread(target=lambda: err.extend(iter(proc.stderr.readline, "")), daemon=True).start()
    deadline = time.monotonic() + 60
    while not any("router up" in line for line in err) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    placed: set[int] = set()
    t0, killed, stalled = time.monotonic(), 0, False
    with open_session("client", connect=[f"tcp/127.0.0.1:{port}"]) as session:
        sub = session.declare_subscriber(Namespace(run, "main").key("mosaic", "update"),
                                         lambda s: placed.add(decode(s.payload.to_bytes(), MosaicUpdate).seq))
        for point in points:
            deadline = time.monotonic() + 120
            while len(placed) < point and time.monotonic() < deadline and proc.poll() is None:
                time.sleep(0.02)
            if len(placed) < point:
                stalled = proc.poll() is None
                break
            for stage, instance in rng.sample(pool, rng.choice([1, 1, 1, 2, 3])):
                pid = stage_process(run, stage, instance)
                if pid is not None:
                    os.kill(pid, signal.SIGKILL)
                    killed += 1
            time.sleep(0.3)
        try:
            code = proc.wait(240)
        except subprocess.TimeoutExpired:
            code, stalled = None, True
        sub.undeclare()
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    summary = json.loads((folder / "out" / "summary.json").read_text())
    ok = code == 0 and not stalled and same(clean, folder / "out")
    return {"seed": seed, "killed": killed, "restarts": sum(summary.get("restarts", {}).values()),
            "placed": summary.get("frames_placed"), "lost": sum(summary.get("lost", {}).values()),
            "rewinds": summary.get("recovery", {}).get("rewinds", 0), "wall": time.monotonic() - t0,
            "ended": "stalled" if stalled else summary.get("ended"), "ok": ok}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clip", type=Path, help="the clip (default: shared airplane01.mjpeg, else the sample)")
    ap.add_argument("--runs", type=int, default=5, help="chaos runs per register instance count (default 5)")
    ap.add_argument("--kills", type=int, default=10, help="kill points per run (default 10)")
    ap.add_argument("--seed", type=int, default=1, help="seed of the first run (default 1)")
    ap.add_argument("--instances", default="1,2", help="register instance counts, each run --runs times "
                    "(default 1,2)")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results" / "chaos.md")
    ap.add_argument("--smoke", action="store_true", help="that it runs: the sample's 40 frames, one run, 2 kills")
    a = ap.parse_args()
    shared = DATA / "video" / "airplane01.mjpeg"
    clip = a.clip or (shared if shared.is_file() else ROOT / "recordings" / "airplane01-120.mjpeg")
    limit = 0
    if a.smoke:
        clip, a.runs, a.kills, a.instances, limit = ROOT / "recordings" / "airplane01-120.mjpeg", 1, 2, "1", 40
    with tempfile.TemporaryDirectory(prefix="chaos-") as tmp:
        clean = Path(tmp) / "clean"
        subprocess.run([sys.executable, "-m", "pipeline.cli", "stitch", str(clip), "-o", str(clean), "--record",
                        "off", "--set", f"capture.max_frames={limit}"], check=True, cwd=ROOT, capture_output=True)
        frames = json.loads((clean / "summary.json").read_text())["frames_in"]
        rows = []
        for n, seed in [(int(n), seed) for n in a.instances.split(",") for seed in range(a.seed, a.seed + a.runs)]:
            folder = Path(tmp) / f"run{n}-{seed}"
            folder.mkdir()
            r = dict(chaos_run(clip, limit, frames, clean, folder, seed, a.kills, n), instances=n)
            rows.append(r)
            print(f"register x{n}, seed {seed}: {r['killed']} processes killed, {r['restarts']} restarts, "
                  f"{r['wall']:.1f} s, {'identical to the clean run' if r['ok'] else 'DIFFERENT: ' + str(r['ended'])}",
                  flush=True)
    lines = ["# Crash recovery under chaos (bench/chaos.py)", "",
             f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, Python "
             f"{platform.python_version()}; {clip.name} ({frames} frames), {a.kills} kill "
             "points a run, 1-3 stage processes SIGKILLed at each; a run is identical when its transforms.jsonl "
             "and mosaic.png equal a clean stitch's.", "",
             "| register | seed | processes killed | restarts | rewinds | placed | lost | wall s | ended | identical |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    lines += [f"| x{r['instances']} | {r['seed']} | {r['killed']} | {r['restarts']} | {r['rewinds']} | {r['placed']} | "
              f"{r['lost']} | {r['wall']:.1f} | {r['ended']} | {'yes' if r['ok'] else 'NO'} |" for r in rows]
    lines += ["", f"{sum(r['ok'] for r in rows)} of {len(rows)} runs identical to the clean run."]
    print("\n".join(lines))
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
