"""The runtime with a real router and real stage processes: bad messages, restarts under launch,
parameter errors, namespaces, the router command."""
from __future__ import annotations

import os
import socket
import sys
import signal
import subprocess
import threading
import time

import cv2
import msgspec
import pytest
import zenoh
from zenoh.ext import CacheConfig, MissDetectionConfig, declare_advanced_publisher

from conftest import ROOT, SAMPLE, flapstitch, run_cli, wait_port
from pipeline.keys import Namespace
from pipeline.session import free_tcp_port, open_session
from schemas import EndOfStream, ErrorReport, Frame, Registration, StageStatus, decode, encode
from stages.imagemsg import from_array


class Bus:
    """A client session that collects what arrives on some keys."""

    def __init__(self, endpoint: str) -> None:
        self.session = open_session("client", connect=[endpoint])
        self.got: dict[str, list[bytes]] = {}
        self.lock = threading.Lock()
        self.subs = []
        self.pubs: dict[str, zenoh.Publisher] = {}

    def listen(self, key: str) -> None:
        def cb(sample: zenoh.Sample) -> None:
            with self.lock:
                self.got.setdefault(key, []).append(sample.payload.to_bytes())
        self.subs.append(self.session.declare_subscriber(key, cb))

    def put(self, key: str, payload: bytes) -> None:
        if key not in self.pubs:
            self.pubs[key] = self.session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE)
        self.pubs[key].put(payload)

    def messages(self, key: str) -> list[bytes]:
        with self.lock:
            return list(self.got.get(key, []))

    def wait(self, key: str, n: int, timeout: float = 30.0) -> list[bytes]:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if len(self.messages(key)) >= n:
                return self.messages(key)
            time.sleep(0.05)
        raise AssertionError(f"{key}: {len(self.messages(key))} messages, expected {n}")

    def wait_alive(self, ns: Namespace, stage: str, timeout: float = 60.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            replies = self.session.liveliness().get(ns.liveliness_key(stage, "*"), timeout=1.0)
            if any(r.ok is not None for r in replies):
                return
            time.sleep(0.1)
        raise AssertionError(f"{stage} of {ns} never came alive")

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.session.close()


@pytest.fixture
def bus(router):
    b = Bus(router)
    yield b
    b.close()


def frame_msg(img, seq: int) -> bytes:
    return encode(Frame(stream="cam0", seq=seq, stamp_ns=seq * 40_000_000, source=f"sample#{seq}",
                        image=from_array(img, "mono8")))


def start_stage(router: str, name: str, run: str, *sets: str) -> subprocess.Popen:
    args = ["stage", name, "--connect", router, "--run", run]
    for s in sets:
        args += ["--set", s]
    return flapstitch(*args)


def finish(proc: subprocess.Popen, timeout: float = 30.0) -> tuple[int, str, str]:
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
        raise AssertionError(f"process did not finish: {err[-2000:]}")
    return proc.returncode, out, err


def test_malformed_payload_gives_an_error_report_and_the_stage_goes_on(router, bus, sample_frames):
    ns = Namespace("t-malformed", "main")
    bus.listen(ns.instance_key("register", "0", "error"))
    bus.listen(ns.key("register", "registration"))
    bus.listen(ns.key("register", "eos"))
    proc = start_stage(router, "register", ns.run)
    try:
        bus.wait_alive(ns, "register")
        inp = ns.key("denoise", "frame")
        bus.put(inp, b"\x93not msgpack at all")
        hostile = {"type": "flapstitch.Frame/1", "stream": "cam0", "seq": 0, "stamp_ns": 0, "source": "x",
                   "image": {"width": 100000, "height": 100000, "encoding": "mono8", "data": b"\0" * 16}}
        bus.put(inp, msgspec.msgpack.encode(hostile))
        short = dict(hostile, image=dict(hostile["image"], width=100, height=100))  # 16 bytes for 10000 px
        bus.put(inp, msgspec.msgpack.encode(short))
        reports = [decode(p, ErrorReport) for p in bus.wait(ns.instance_key("register", "0", "error"), 3)]
        assert all(r.stage == "register" and r.key == inp for r in reports)
        assert "flapstitch.Frame/1" in reports[0].error
        assert "$.image.width" in reports[1].error
        assert "needs 10000 bytes, got 16" in reports[2].error
        for seq in range(3):  # the stage is still there and loses nothing of the valid stream
            bus.put(inp, frame_msg(sample_frames[seq], seq))
        bus.put(ns.key("denoise", "eos"), encode(EndOfStream(stage="denoise", instance="0", count=3)))
        regs = [decode(p, Registration) for p in bus.wait(ns.key("register", "registration"), 3)]
        assert [r.seq for r in regs] == [0, 1, 2]
        assert all(r.status == "ok" for r in regs)
        assert decode(bus.wait(ns.key("register", "eos"), 1)[0], EndOfStream).count == 3
        code, _, err = finish(proc)
        assert code == 0, err
        assert "rejected message" in err
    finally:
        if proc.poll() is None:
            proc.kill()


def test_two_namespaces_on_one_router_do_not_see_each_other(router, bus, sample_frames):
    a, b = Namespace("t-ns", "a"), Namespace("t-ns", "b")
    for ns in (a, b):
        bus.listen(ns.key("register", "registration"))
    procs = [flapstitch("stage", "register", "--connect", router, "--run", ns.run, "--variant", ns.variant)
             for ns in (a, b)]
    try:
        for ns in (a, b):
            bus.wait_alive(ns, "register")
        for seq in range(5):
            bus.put(a.key("denoise", "frame"), frame_msg(sample_frames[seq], seq))
        for seq in range(2):
            bus.put(b.key("denoise", "frame"), frame_msg(sample_frames[60 + seq], seq))
        for ns, n in ((a, 5), (b, 2)):
            bus.put(ns.key("denoise", "eos"), encode(EndOfStream(stage="denoise", instance="0", count=n)))
        for p in procs:
            code, _, err = finish(p)
            assert code == 0, err
        ra = [decode(p, Registration) for p in bus.messages(a.key("register", "registration"))]
        rb = [decode(p, Registration) for p in bus.messages(b.key("register", "registration"))]
        assert [r.seq for r in ra] == [0, 1, 2, 3, 4]
        assert [r.seq for r in rb] == [0, 1]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()


def test_unknown_parameter_fails_with_one_clear_line(tmp_path):
    for args in (["stitch", str(SAMPLE), "-o", str(tmp_path), "--set", "register.nosuch=1"],
                 ["stage", "register", "--set", "register.nosuch=1"]):
        r = run_cli(*args)
        assert r.returncode == 2
        lines = r.stderr.strip().splitlines()
        assert len(lines) == 1, r.stderr
        assert "unknown parameter register.nosuch" in lines[0] and "register.search" in lines[0]
        assert "Traceback" not in r.stderr


@pytest.mark.parametrize("args, words", [
    (["stage", "registr"], "unknown stage 'registr'; stages are capture, denoise, register, fuse, mosaic"),
    (["stitch", "/no/such/clip.mjpeg", "-o", "OUT"], "does not exist"),
    (["stitch", str(SAMPLE), "-o", "OUT", "--set", "register.block=sixteen"], "register.block"),
    (["stitch", str(SAMPLE), "-o", "OUT", "--set", "nosuchstage.x=1"], "unknown stage 'nosuchstage'"),
    (["stitch", str(SAMPLE), "-o", "OUT", "--set", "mosaic.blend=soft"],
     "`mosaic.blend`; one of overwrite, average, hat, feather, contrast, multiband"),
    (["launch", "/no/such/file.toml"], "does not exist"),
])
def test_user_mistakes_give_one_line_and_a_non_zero_exit(tmp_path, args, words):
    r = run_cli(*[str(tmp_path / "out") if a == "OUT" else a for a in args])
    assert r.returncode != 0
    assert words in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "Traceback" not in r.stderr


def test_router_reports_a_port_in_use_and_exits_cleanly_on_sigterm():
    port = free_tcp_port()
    first = flapstitch("router", "--listen", f"tcp/127.0.0.1:{port}")
    try:
        wait_port(port, first)
        r = run_cli("router", "--listen", f"tcp/127.0.0.1:{port}", timeout=60)
        assert r.returncode == 2
        assert "already in use" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
        first.send_signal(signal.SIGTERM)
        code, out, _ = finish(first)
        assert code == 0
        assert f"listening on tcp/127.0.0.1:{port}" in out and "router stopped" in out
    finally:
        if first.poll() is None:
            first.kill()


class Holder:
    """A real program on a port: a listener socket that, with ``hang_up``, accepts and closes every connection at
    once (a service that is no Zenoh router, refusing it quickly), else leaves them to the kernel's backlog."""

    def __init__(self, hang_up: bool = False) -> None:
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        if hang_up:
            threading.Thread(target=self._hang_up, daemon=True).start()

    def _hang_up(self) -> None:
        while True:
            try:
                conn, _ = self.sock.accept()
            except OSError:  # closed
                return
            conn.close()

    def close(self) -> None:
        self.sock.close()


def processes_naming(text: str) -> list[str]:
    """Command lines of the processes that mention ``text`` (a test's port: a router or stage left running)."""
    found = []
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            cmd = open(f"/proc/{pid}/cmdline", "rb").read().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if text in cmd:
            found.append(cmd)
    return found


@pytest.mark.parametrize("router_table", ["", 'config = "router.json5"'])
def test_launch_whose_router_port_another_program_holds_says_so_in_one_line_and_exits_2(tmp_path, router_table):
    """As `flapstitch router` does on a busy port, before anything starts; the port is held on 127.0.0.1, the
    router is to listen on 0.0.0.0 (the shipped ground.toml on a PC where something else has 7447)."""
    holder = Holder()
    try:
        (tmp_path / "router.json5").write_text(
            f'{{ mode: "router", listen: {{ endpoints: ["tcp/0.0.0.0:{holder.port}"] }} }}')
        (tmp_path / "ground.toml").write_text(f"""
[pipeline]
run = "t-busy"
connect = "tcp/127.0.0.1:{holder.port}"
[router]
{router_table}
[stages.denoise]
""")
        r = run_cli("launch", str(tmp_path / "ground.toml"), timeout=30)
    finally:
        holder.close()
    assert r.returncode == 2, r.stderr
    assert f"tcp/0.0.0.0:{holder.port}" in r.stderr and "already in use" in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr, r.stderr
    assert not processes_naming(f":{holder.port}")


def test_launch_whose_router_dies_before_it_is_up_stops_waiting_and_exits_2(tmp_path):
    """The router fails (a config it cannot read) while a program that is not a Zenoh router listens where the
    stages would connect: the launcher watches the router process instead of waiting for that endpoint forever."""
    holder = Holder(hang_up=True)
    try:
        (tmp_path / "router.json5").write_text("{ mode: router, listen: ")
        (tmp_path / "ground.toml").write_text(f"""
[pipeline]
run = "t-dead"
connect = "tcp/127.0.0.1:{holder.port}"
[router]
config = "router.json5"
[stages.denoise]
""")
        t0 = time.monotonic()
        r = run_cli("launch", str(tmp_path / "ground.toml"), timeout=30)
    finally:
        holder.close()
    assert r.returncode == 2, r.stderr
    assert "the router exited with code 2 before it was up" in r.stderr.splitlines()[-1], r.stderr
    assert "Traceback" not in r.stderr and "started denoise" not in r.stderr, r.stderr
    assert time.monotonic() - t0 < 15
    assert not processes_naming(f":{holder.port}")


def test_a_stage_killed_under_launch_is_restarted_and_the_run_completes(router, bus, tmp_path):
    ns = Namespace("t-launch", "main")
    out = tmp_path / "mosaic"
    launch_file = tmp_path / "ground.toml"
    launch_file.write_text(f"""
[pipeline]
run = "{ns.run}"
connect = "{router}"
max_restarts = 2

[stages.denoise]
[stages.register]
set = {{ search = "diamond" }}
[stages.fuse]
[stages.mosaic]
set = {{ output_dir = "{out}" }}
""")
    lines: list[str] = []
    proc = flapstitch("launch", str(launch_file))
    reader = threading.Thread(target=lambda: lines.extend(iter(proc.stderr.readline, "")), daemon=True)
    reader.start()

    def wait_line(text: str, timeout: float = 60.0) -> str:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for line in list(lines):
                if text in line:
                    return line
            time.sleep(0.05)
        raise AssertionError(f"launch never said {text!r}: {lines}")

    try:
        pid = int(wait_line("started register/0").split("pid ")[1].rstrip(")\n"))
        for stage in ("denoise", "register", "fuse", "mosaic"):
            bus.wait_alive(ns, stage)
        os.kill(pid, signal.SIGKILL)
        line = wait_line("register/0 exited with code -9; restarted")
        new_pid = int(line.split("pid ")[1].split(",")[0])
        assert new_pid != pid
        time.sleep(1.0)
        bus.wait_alive(ns, "register")
        cap = flapstitch("stage", "capture", "--connect", router, "--run", ns.run, "--wait-for",
                         "denoise,register,fuse,mosaic", "--set", f"capture.source={SAMPLE}",
                         "--set", "capture.max_frames=20")
        code, _, err = finish(cap, 60)
        assert code == 0, err
        assert proc.wait(60) == 0
        reader.join(5)
        assert any("restarts: {'register/0': 1}" in line for line in lines), lines
        records = (out / "transforms.jsonl").read_text().splitlines()
        assert len(records) == 20
        assert cv2.imread(str(out / "mosaic.png")) is not None
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            proc.wait(20)


def test_a_frame_lost_upstream_is_reported_and_the_stream_still_ends(router, bus, sample_frames):
    ns = Namespace("t-lost", "main")
    bus.listen(ns.instance_key("register", "0", "error"))
    bus.listen(ns.key("register", "registration"))
    proc = start_stage(router, "register", ns.run)
    try:
        bus.wait_alive(ns, "register")
        for seq in (0, 2):  # seq 1 never comes
            bus.put(ns.key("denoise", "frame"), frame_msg(sample_frames[seq], seq))
        bus.put(ns.key("denoise", "eos"), encode(EndOfStream(stage="denoise", instance="0", count=3)))
        regs = [decode(p, Registration) for p in bus.wait(ns.key("register", "registration"), 3)]
        assert [(r.seq, r.status) for r in regs] == [(0, "ok"), (1, "failed"), (2, "ok")]
        assert regs[1].reason == "input frame never arrived"
        report = decode(bus.wait(ns.instance_key("register", "0", "error"), 1)[0], ErrorReport)
        assert report.seq == 1 and "never got its frame input" in report.error
        code, _, err = finish(proc)
        assert code == 0, err
        # seq 2 was complete: it is not reported lost after seq 1 (it once was, with an empty list of inputs)
        assert len(bus.messages(ns.instance_key("register", "0", "error"))) == 1
    finally:
        if proc.poll() is None:
            proc.kill()


def test_a_seq_missed_live_is_fetched_from_its_producers_cache_and_counted_recovered(router, bus, sample_frames):
    """Seq 1 reaches only a publication cache (its live sample stays in the publishing session, as one a lost
    link took): the stage, standing at seq 1 with seq 2 there, fetches the caches again and gets it."""
    ns = Namespace("t-recovered", "main")
    bus.listen(ns.key("register", "registration"))
    bus.listen(ns.instance_key("register", "0", "status"))
    proc = start_stage(router, "register", ns.run)
    try:
        bus.wait_alive(ns, "register")
        # no publisher detection: the stage's history query on joining was before this cache, only a refetch finds it
        cached = declare_advanced_publisher(bus.session, ns.key("denoise", "frame"),
                                            allowed_destination=zenoh.Locality.SESSION_LOCAL,
                                            cache=CacheConfig(max_samples=4),  # sequenced, no heartbeat in time
                                            sample_miss_detection=MissDetectionConfig(heartbeat=3600))
        cached.put(frame_msg(sample_frames[1], 1))
        for seq in (0, 2):
            bus.put(ns.key("denoise", "frame"), frame_msg(sample_frames[seq], seq))
        bus.put(ns.key("denoise", "eos"), encode(EndOfStream(stage="denoise", instance="0", count=3)))
        regs = [decode(p, Registration) for p in bus.wait(ns.key("register", "registration"), 3)]
        assert [(r.seq, r.status) for r in regs] == [(0, "ok"), (1, "ok"), (2, "ok")]
        code, _, err = finish(proc)
        assert code == 0, err
        counters = decode(bus.messages(ns.instance_key("register", "0", "status"))[-1], StageStatus).counters
        assert counters["recovered"] == 1 and counters["refetches"] >= 1 and counters["missing"] == 0, counters
        cached.undeclare()
    finally:
        if proc.poll() is None:
            proc.kill()


PUBLISH_AND_EXIT = """
import sys, zenoh
from pipeline.session import flush, open_session
session = open_session("client", connect=[sys.argv[1]])
pub = session.declare_publisher(sys.argv[2], congestion_control=zenoh.CongestionControl.BLOCK,
                                reliability=zenoh.Reliability.RELIABLE)
for i in range(16):
    pub.put(bytes([i]) * (8 << 20))
pub.put(b"last")
print(flush(session, sys.argv[3]))
session.close()
"""


def test_a_process_that_flushes_and_exits_loses_nothing_to_a_slow_consumer(router, bus):
    """What a stage does before it exits (an end of stream once died with a process that quit right after
    publishing it): the flush is answered by the consumer's barrier, and everything reaches the consumer,
    busy with large frames, although the publisher is gone by then."""
    from pipeline.session import declare_barrier
    ns = Namespace("flushtest")
    key = ns.key("capture", "frame")
    got: list[bytes] = []
    slow = bus.session.declare_subscriber(key, lambda s: (time.sleep(0.2), got.append(s.payload.to_bytes()[-4:])))
    barrier = declare_barrier(bus.session, ns.barrier_key("consumer"))
    try:
        r = subprocess.run([sys.executable, "-c", PUBLISH_AND_EXIT, router, key, f"fs/{ns.run}/*/barrier/**"],
                           cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        assert r.stdout.split() == ["1"]  # one barrier answered: the consumer's
        deadline = time.monotonic() + 30
        while len(got) < 17 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert len(got) == 17 and got[-1] == b"last"
    finally:
        slow.undeclare()
        barrier.undeclare()


PUBLISH_TWO_KEYS = """
import sys, zenoh
from pipeline.session import flush, open_session
session = open_session("client", connect=[sys.argv[1]])
pubs = [session.declare_publisher(f"{sys.argv[2]}/{k}", congestion_control=zenoh.CongestionControl.BLOCK,
                                  reliability=zenoh.Reliability.RELIABLE) for k in ("frame", "eos")]
for i in range(600):
    pubs[i % 2].put(i.to_bytes(2, "big"))
print(flush(session, sys.argv[3]))
session.close()
"""


def test_a_tap_hands_over_everything_in_arrival_order_before_it_closes(router, bus):
    """The recorder's and the orchestrator's subscription: a slow handler still gets every message, in the
    order they were published across keys, once the publisher has flushed and exited and the tap closes."""
    from pipeline.session import declare_barrier
    from pipeline.tap import Tap
    ns = Namespace("taptest")
    got: list[tuple[str, int]] = []
    tap = Tap(bus.session, f"fs/{ns.run}/**",
              lambda key, payload: (time.sleep(0.005), got.append((key.rsplit("/", 1)[1], int.from_bytes(payload)))))
    barrier = declare_barrier(bus.session, ns.barrier_key("consumer"))
    try:
        r = subprocess.run([sys.executable, "-c", PUBLISH_TWO_KEYS, router, f"fs/{ns.run}/main/capture",
                            f"fs/{ns.run}/*/barrier/**"], cwd=ROOT, capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        assert len(got) < 600  # the handler is still busy: what follows is the tap's doing
    finally:
        tap.close()
        barrier.undeclare()
    assert got == [(("frame", "eos")[i % 2], i) for i in range(600)]
