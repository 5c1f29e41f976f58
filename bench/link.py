"""Frames/s and latency across the shaped air–ground link (as tests/test_link.py makes it: two namespaces, a
veth pair, tbf 2 Mbit/s with 200 ms of queueing, 5 % random drops each way), for raw bgr8 and JPEG frames at
320x240 and 640x480 (the sample's frames, resized). A publisher on the relay's router sends capture's Frame
messages through a lossless stream publisher, as capture does; a subscriber on the ground router takes them.
Frames are sent as fast as the stream publisher takes them (the link saturated, as on a long flight):
frames/s is n over the time from the first frame's sending to the last one's arrival, latency is receive time minus send time (one kernel, one monotonic clock) and
includes the queueing behind earlier frames. Needs root.

    nice -n 10 .venv/bin/python bench/link.py [--frames-raw 6] [--frames-jpeg 40]
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from pipeline.processes import child_env  # noqa: E402
from pipeline.session import free_tcp_port, open_session  # noqa: E402

KEY = "fs/bench/main/capture/frame"


def frames(width: int, height: int, n: int) -> list[np.ndarray]:
    cap = cv2.VideoCapture(str(ROOT / "recordings" / "airplane01-120.mjpeg"))
    out = []
    while len(out) < n:
        ok, img = cap.read()
        if not ok:
            cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
            continue
        out.append(cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA))
    return out


def publish(connect: str, width: int, height: int, encoding: str, n: int, quality: int) -> None:
    """Worker (relay side): n Frame messages, the send time in stamp_ns, then an empty end marker."""
    from pipeline.transport import stream_publisher
    from schemas.codec import encode
    from schemas.messages import Frame, Image
    session = open_session("client", connect=[connect])
    pub = stream_publisher(session, KEY, depth=64)
    time.sleep(2.0)  # the subscriber's declaration crosses the link
    for seq, img in enumerate(frames(width, height, n)):
        data = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])[1].tobytes() \
            if encoding == "jpeg" else img.tobytes()
        pub.put(encode(Frame(stream="capture", seq=seq, stamp_ns=time.monotonic_ns(), source="bench",
                             image=Image(width=width, height=height, encoding=encoding, data=data))))
    time.sleep(30)  # keep the cache up until the subscriber has everything (it is killed then)


def subscribe(connect: str, n: int) -> None:
    """Worker (ground side): print one JSON line with each frame's latency, the time from the first frame's
    sending to the last one's arrival and the bytes received."""
    import threading
    from pipeline.transport import StreamSubscriber
    from schemas.codec import decode
    from schemas.messages import Frame
    got: dict[int, tuple[float, int]] = {}
    done = threading.Event()

    def on(sample) -> None:
        now = time.monotonic_ns()
        raw = sample.payload.to_bytes()
        f = decode(raw, Frame)
        got.setdefault(f.seq, ((now - f.stamp_ns) / 1e6, len(raw), now / 1e9, f.stamp_ns / 1e9))
        if len(got) >= n:
            done.set()
    session = open_session("client", connect=[connect])
    sub = StreamSubscriber(session, KEY, on)
    print("ready", flush=True)
    done.wait(600)
    first, last = min(v[3] for v in got.values()), max(v[2] for v in got.values())
    print(json.dumps({"latency_ms": [got[k][0] for k in sorted(got)], "span_s": last - first,
                      "bytes": sum(v[1] for v in got.values())}), flush=True)
    sub.undeclare()
    session.close()


def measure(link, width: int, height: int, encoding: str, n: int, quality: int) -> dict:
    from test_link import GROUND_IP, router_transport
    gport, aport = free_tcp_port(), free_tcp_port()
    with tempfile.TemporaryDirectory() as tmp:
        air_conf, ground_conf = Path(tmp) / "air.json5", Path(tmp) / "ground.json5"
        common = {"mode": "router", "scouting": {"multicast": {"enabled": False}}, **router_transport()}
        air_conf.write_text(json.dumps({**common, "listen": {"endpoints": [f"tcp/127.0.0.1:{aport}"]},
                                        "connect": {"endpoints": [f"tcp/{GROUND_IP}:{gport}"]}}))
        ground_conf.write_text(json.dumps({**common, "listen": {"endpoints": [f"tcp/0.0.0.0:{gport}"]}}))
        me = [sys.executable, __file__]
        procs = []
        try:
            procs.append(subprocess.Popen(link.command(link.ground, [sys.executable, "-m", "pipeline.cli", "router",
                                                                     "--config", str(ground_conf)]),
                                          cwd=ROOT, env=child_env(), stdout=subprocess.DEVNULL))
            procs.append(subprocess.Popen(link.command(link.air, [sys.executable, "-m", "pipeline.cli", "router",
                                                                  "--config", str(air_conf)]),
                                          cwd=ROOT, env=child_env(), stdout=subprocess.DEVNULL))
            time.sleep(2.0)
            sub = subprocess.Popen(link.command(link.ground, me + ["--role", "sub", "--connect",
                                                                   f"tcp/127.0.0.1:{gport}", "-n", str(n)]),
                                   cwd=ROOT, env=child_env(), stdout=subprocess.PIPE, text=True)
            procs.append(sub)
            assert sub.stdout.readline().strip() == "ready"
            procs.append(subprocess.Popen(link.command(link.air, me + [
                "--role", "pub", "--connect", f"tcp/127.0.0.1:{aport}", "-n", str(n), "--size", f"{width}x{height}",
                "--encoding", encoding, "--quality", str(quality)]), cwd=ROOT, env=child_env()))
            result = json.loads(sub.stdout.readline())
        finally:
            for p in reversed(procs):
                p.terminate()
                p.wait(20)
    lat = np.array(result["latency_ms"])
    span = result["span_s"]  # first frame sent to last frame received
    return {"fps": n / span, "kbit_s": result["bytes"] * 8 / 1000 / span,
            "kib_frame": result["bytes"] / n / 1024,
            "p50": float(np.median(lat)), "p95": float(np.percentile(lat, 95))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--role", choices=["pub", "sub"])
    ap.add_argument("--connect")
    ap.add_argument("-n", type=int)
    ap.add_argument("--size", default="320x240")
    ap.add_argument("--encoding", default="jpeg")
    ap.add_argument("--quality", type=int, default=85)
    ap.add_argument("--frames-raw", type=int, default=6)
    ap.add_argument("--frames-jpeg", type=int, default=40)
    ap.add_argument("--loss", type=float, default=0.05)
    a = ap.parse_args()
    if a.role == "pub":
        w, h = map(int, a.size.split("x"))
        return publish(a.connect, w, h, a.encoding, a.n, a.quality)
    if a.role == "sub":
        return subscribe(a.connect, a.n)
    from test_link import ShapedLink, can_make_namespaces
    why = can_make_namespaces()
    if why:
        sys.exit(f"bench/link.py: {why}")
    link = ShapedLink(rate="2mbit", latency_ms=200, loss=a.loss)
    print(f"link: tbf 2 Mbit/s, 200 ms queueing, {a.loss:.0%} random drops each way")
    print("| frames | encoding | KiB/frame | frames/s | kbit/s | latency p50 ms | latency p95 ms |")
    print("|---|---|---:|---:|---:|---:|---:|")
    try:
        for w, h in ((320, 240), (640, 480)):
            for enc, q in (("bgr8", 0), ("jpeg", 85), ("jpeg", 60)):
                n = a.frames_raw if enc == "bgr8" else a.frames_jpeg
                r = measure(link, w, h, enc, n, q)
                name = enc if enc == "bgr8" else f"jpeg q{q}"
                print(f"| {w}x{h} x{n} | {name} | {r['kib_frame']:.1f} | {r['fps']:.2f} | {r['kbit_s']:.0f} | "
                      f"{r['p50']:.0f} | {r['p95']:.0f} |", flush=True)
    finally:
        link.close()


if __name__ == "__main__":
    main()
