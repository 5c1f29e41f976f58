"""Recorder and replay throughput. Prints:
1. the Recorder writing 640x480 colour frames straight to MCAP (MB/s, messages/s);
2. a live test: a publisher sends 640x480 colour frames at 100 fps for 5 s through a router to
   `flapstitch record` (a separate process), and the recording is checked for loss;
3. replay read + publish throughput of that recording into a subscriber."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline.processes import child_env  # noqa: E402
from pipeline.recorder import Recorder  # noqa: E402
from pipeline.recording import read  # noqa: E402
from pipeline.session import free_tcp_port, open_session  # noqa: E402
from schemas import Frame, encode  # noqa: E402
from stages.imagemsg import from_array  # noqa: E402


def frames(n: int) -> list[bytes]:
    rng = np.random.default_rng(0)
    base = rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)
    return [encode(Frame(stream="cam0", seq=i, stamp_ns=i * 10_000_000, source=f"bench#{i}",
                         image=from_array(np.roll(base, i, axis=1)))) for i in range(n)]


def direct(tmp: Path, payloads: list[bytes]) -> None:
    rec = Recorder(tmp / "direct.mcap")
    t = time.perf_counter()
    for p in payloads:
        rec.write("fs/bench/main/capture/frame", p)
    rec.close()
    dt = time.perf_counter() - t
    mb = sum(map(len, payloads)) / 1e6
    print(f"recorder, direct     : {len(payloads) / dt:8.1f} msg/s {mb / dt:8.1f} MB/s  "
          f"({len(payloads)} frames 640x480 bgr8, zstd chunks, file {(tmp / 'direct.mcap').stat().st_size / 1e6:.0f} MB)")


def live(tmp: Path, payloads: list[bytes], fps: float = 100.0) -> Path:
    port = free_tcp_port()
    ep = f"tcp/127.0.0.1:{port}"
    py = [sys.executable, "-m", "pipeline.cli"]
    router = subprocess.Popen(py + ["router", "--listen", ep], env=child_env(), stdout=subprocess.PIPE, cwd=ROOT)
    router.stdout.readline()
    out = tmp / "live.mcap"
    rec = subprocess.Popen(py + ["record", "-o", str(out), "--connect", ep, "--key", "fs/bench/**"],
                           env=child_env(), stdout=subprocess.PIPE, cwd=ROOT)
    rec.stdout.readline()
    time.sleep(1.0)
    s = open_session("client", connect=[ep])
    pub = s.declare_publisher("fs/bench/main/capture/frame", congestion_control=zenoh.CongestionControl.BLOCK,
                              reliability=zenoh.Reliability.RELIABLE)
    t0 = time.perf_counter()
    late = 0
    for i, p in enumerate(payloads):
        due = t0 + i / fps
        now = time.perf_counter()
        if now < due:
            time.sleep(due - now)
        elif now - due > 0.05:
            late += 1
        pub.put(p)
    sent_s = time.perf_counter() - t0
    time.sleep(1.0)
    rec.send_signal(signal.SIGINT)
    rec.wait(30)
    s.close()
    router.send_signal(signal.SIGTERM)
    router.wait(10)
    got = read(out)
    seqs = sorted(m.sequence for m in got.messages)
    lost = len(payloads) - len(set(seqs))
    print(f"recorder, live 100 Hz: sent {len(payloads)} frames in {sent_s:.2f} s "
          f"({len(payloads) / sent_s:.1f} fps, {late} sent >50 ms late), recorded {len(got.messages)}, lost {lost}")
    return out


def replay_rate(path: Path) -> None:
    t = time.perf_counter()
    rec = read(path)
    t_read = time.perf_counter() - t
    s = open_session("peer", listen=[f"tcp/127.0.0.1:{free_tcp_port()}"])
    got = threading.Event()
    count = [0]

    def cb(_sample) -> None:
        count[0] += 1
        if count[0] == len(rec.messages):
            got.set()

    sub = s.declare_subscriber("fs/bench/**", cb)
    pub = s.declare_publisher("fs/bench/main/capture/frame", congestion_control=zenoh.CongestionControl.BLOCK)
    t = time.perf_counter()
    for m in rec.messages:
        pub.put(m.data)
    got.wait(60)
    dt = time.perf_counter() - t
    mb = sum(len(m.data) for m in rec.messages) / 1e6
    print(f"replay               : read {len(rec.messages)} messages in {t_read:.2f} s "
          f"({mb / t_read:.0f} MB/s); published {len(rec.messages) / dt:.1f} msg/s {mb / dt:.1f} MB/s, "
          f"{count[0]} delivered")
    sub.undeclare()
    s.close()


def main() -> None:
    print(f"# record/replay throughput ({os.cpu_count()} cores)")
    payloads = frames(20 if "--smoke" in sys.argv else 500)  # --smoke: that it runs
    with tempfile.TemporaryDirectory() as tmp:
        direct(Path(tmp), payloads)
        path = live(Path(tmp), payloads)
        replay_rate(path)


if __name__ == "__main__":
    main()
