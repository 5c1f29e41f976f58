"""The air–ground link for real: two network namespaces joined by a veth pair, the airborne one running its
router and capture, the ground one its router and the other stages; the link shaped with tbf (bandwidth,
queueing delay), random drops by iptables and a dropout (the link down for seconds). A flight across it
gives the outputs of the same flight over loopback. Runs as root; skips with one line where namespaces
cannot be made."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

from conftest import ROOT
from pipeline.processes import child_env
from pipeline.session import free_tcp_port
from test_recovery import assert_same_outputs

GROUND_IP, AIR_IP = "10.200.0.1", "10.200.0.2"  # only inside the namespaces made here
FRAMES = int(os.environ.get("FLAPSTITCH_LINK_FRAMES", "60"))


def _sh(*cmd: str) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, check=True)


class ShapedLink:
    """Namespaces ``air`` and ``ground`` joined by a veth pair (10.200.0.2/30 - 10.200.0.1/30), each side's
    egress shaped by tbf (``rate``, queueing ``latency``), each side's ingress dropping ``loss`` of packets."""

    def __init__(self, rate: str = "2mbit", latency_ms: int = 200, loss: float = 0.0) -> None:
        tag = f"{os.getpid() % 100000}"
        self.air, self.ground = f"fsair{tag}", f"fsgnd{tag}"
        self.air_dev, self.ground_dev = f"fsa{tag}", f"fsg{tag}"
        _sh("ip", "netns", "add", self.air)
        try:
            _sh("ip", "netns", "add", self.ground)
            _sh("ip", "link", "add", self.air_dev, "netns", self.air, "type", "veth",
                "peer", "name", self.ground_dev, "netns", self.ground)
            for ns, dev, ip in ((self.air, self.air_dev, AIR_IP), (self.ground, self.ground_dev, GROUND_IP)):
                self.run_in(ns, "ip", "addr", "add", f"{ip}/30", "dev", dev)
                self.run_in(ns, "ip", "link", "set", dev, "up")
                self.run_in(ns, "ip", "link", "set", "lo", "up")
                self.run_in(ns, "tc", "qdisc", "add", "dev", dev, "root", "tbf", "rate", rate, "burst", "16kb",
                            "latency", f"{latency_ms}ms")
                if loss:
                    self.run_in(ns, "iptables", "-A", "INPUT", "-i", dev, "-m", "statistic", "--mode", "random",
                                "--probability", str(loss), "-j", "DROP")
        except BaseException:
            self.close()
            raise

    def run_in(self, ns: str, *cmd: str) -> subprocess.CompletedProcess:
        return _sh("ip", "netns", "exec", ns, *cmd)

    def command(self, ns: str, cmd: list[str]) -> list[str]:
        return ["ip", "netns", "exec", ns, *cmd]

    def set_up(self, up: bool) -> None:
        """The radio link comes and goes: the airborne end of the pair, down or up."""
        self.run_in(self.air, "ip", "link", "set", self.air_dev, "up" if up else "down")

    def sent(self, ns: str) -> int:
        """Bytes one side has sent into the link (its egress qdisc's count)."""
        dev = self.air_dev if ns == self.air else self.ground_dev
        out = self.run_in(ns, "tc", "-s", "qdisc", "show", "dev", dev).stdout.split()
        return int(out[out.index("Sent") + 1])

    def dropped(self) -> int:
        """Packets the random-drop rules have dropped, both sides."""
        total = 0
        for ns in (self.air, self.ground):
            out = self.run_in(ns, "iptables", "-L", "INPUT", "-v", "-x", "-n").stdout.splitlines()
            total += sum(int(line.split()[0]) for line in out[2:] if "DROP" in line)
        return total

    def close(self) -> None:
        for ns in (self.air, self.ground):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)


def can_make_namespaces() -> str | None:
    """Why this machine cannot run the link test, or None."""
    missing = [t for t in ("ip", "tc", "iptables") if shutil.which(t) is None]
    if missing:
        return f"{', '.join(missing)} not installed"
    if os.geteuid() != 0:
        return "network namespaces need root"
    try:
        ShapedLink(loss=0.01).close()
    except subprocess.CalledProcessError as exc:
        return f"cannot make a shaped veth pair between namespaces: {exc.stderr.strip()}"
    return None


def router_transport(lease_ms: int = 30000) -> dict:
    """Router settings for the radio link between two namespaces of one machine: no shared memory between the
    routers (it would carry the frames past the shaped link: both namespaces see the same /dev/shm), a lease
    that outlasts TCP's retransmission back-off under 5 % loss (10 s does not: the link is declared dead while
    TCP still recovers), and routed queries (cache recovery) that may take as long as the link needs."""
    return {"transport": {"shared_memory": {"enabled": False}, "link": {"tx": {"lease": lease_ms}}},
            "queries_default_timeout": 120000}


def launch_files(folder: Path, ground_host: str, source: str, run: str) -> tuple[Path, Path]:
    """deploy/ground.toml and deploy/airborne.toml on free ports, the relay dialling ``ground_host``, a fixed run
    id, capture of ``source`` as JPEG (the link's compression), routers as ``router_transport`` says."""
    deploy = ROOT / "deploy"
    folder.mkdir(parents=True, exist_ok=True)
    gport, aport = free_tcp_port(), free_tcp_port()
    for p in (p for p in deploy.iterdir() if p.is_file()):
        text = p.read_text().replace("7447", str(gport)).replace("7448", str(aport))
        if p.name == "airborne-router.json5":
            text = text.replace(f"tcp/127.0.0.1:{gport}", f"tcp/{ground_host}:{gport}")
        if p.name.endswith("-router.json5"):
            text = text.replace('mode: "router",', 'mode: "router", ' + json.dumps(router_transport())[1:-1] + ",")
        text = text.replace('"out/ground"', json.dumps(str(folder / "ground")))
        text = text.replace('run = "auto"', f'run = "{run}"')
        text = text.replace('source = "recordings/airplane01-120.mjpeg"', f"source = {json.dumps(source)}")
        (folder / p.name).write_text(text)
    return folder / "ground.toml", folder / "airborne.toml"


# Zenoh's warnings, and its lines on links opened and transports closed (how the relay's router saw the dropout)
TRANSPORT_LOG = "warn,zenoh_transport::unicast::establishment::open=debug,zenoh_transport::unicast::universal::transport=debug"


def fly(ground_cmd: list[str], air_cmd: list[str], out: Path, during=None, timeout: float = 400.0) -> dict:
    """Start the ground side, then the airborne side; call ``during(elapsed_s)`` while the flight goes on;
    return the flight's summary once it ended."""
    out.parent.mkdir(parents=True, exist_ok=True)
    env = {**child_env(), "RUST_LOG": TRANSPORT_LOG}
    with open(out.parent / f"{out.name}-ground.log", "w") as glog, open(out.parent / f"{out.name}-air.log", "w") as alog:
        ground = subprocess.Popen(ground_cmd, cwd=ROOT, env=env, stdout=glog, stderr=subprocess.STDOUT,
                                  start_new_session=True)
        air = None
        try:
            time.sleep(1.0)
            air = subprocess.Popen(air_cmd, cwd=ROOT, env=env, stdout=alog, stderr=subprocess.STDOUT,
                                   start_new_session=True)
            t0 = time.monotonic()
            summary = out / "summary.json"
            while not summary.is_file() or json.loads(summary.read_text())["ended"] != "eos":
                assert time.monotonic() - t0 < timeout, f"the flight did not end; see {glog.name}"
                assert ground.poll() is None, f"the ground side exited; see {glog.name}"
                if during:
                    during(time.monotonic() - t0)
                time.sleep(0.2)
            assert air.wait(60) == 0, f"the airborne side failed; see {alog.name}"
        finally:
            for proc in (air, ground):
                if proc is not None and proc.poll() is None:
                    proc.send_signal(2)
                    try:
                        proc.wait(30)
                    except subprocess.TimeoutExpired:
                        proc.kill()
    return json.loads((out / "summary.json").read_text())


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "pipeline.cli", *args]


@pytest.fixture(scope="module")
def link_ok() -> None:
    why = can_make_namespaces()
    if why:
        pytest.skip(f"shaped-link test skipped: {why}")


SOURCE = f"synthetic:frames={FRAMES},seed=3"


def fly_loopback(folder: Path) -> Path:
    """The flight over loopback: what the flight across the link must reproduce."""
    g, a = launch_files(folder, "127.0.0.1", SOURCE, "link")
    clean = fly(cli("launch", str(g)), cli("launch", str(a)), folder / "ground" / "link")
    assert clean["frames_placed"] + clean["frames_failed"] == FRAMES
    return folder / "ground" / "link"


# the link goes down once the relay has sent this much (a 320x240 JPEG q90 frame is ~18 kB: about 10 frames of
# 60), so the dropout cuts the frames' own transfer, not an idle link
DROPOUT_AFTER_BYTES = 200_000


def fly_shaped(folder: Path, dropout_s: float) -> tuple[dict, dict[str, float], int]:
    """The flight across a 2 Mbit/s link with 200 ms of queueing and 5 % packet loss each way, the link down
    for ``dropout_s`` once the relay has sent ``DROPOUT_AFTER_BYTES``. Returns the summary, the dropout (its
    times, and the relay's bytes sent when it began, ended and at the flight's end), packets dropped."""
    link = ShapedLink(rate="2mbit", latency_ms=200, loss=0.05)
    try:
        g, a = launch_files(folder, GROUND_IP, SOURCE, "link")
        dropout: dict[str, float] = {}

        def during(elapsed: float) -> None:
            if "down" not in dropout and link.sent(link.air) >= DROPOUT_AFTER_BYTES:
                link.set_up(False)
                dropout.update(down=time.monotonic(), sent_down=link.sent(link.air))
            elif "down" in dropout and "up" not in dropout and time.monotonic() - dropout["down"] >= dropout_s:
                link.set_up(True)
                dropout.update(up=time.monotonic(), sent_up=link.sent(link.air))
        shaped = fly(link.command(link.ground, cli("launch", str(g))), link.command(link.air, cli("launch", str(a))),
                     folder / "ground" / "link", during, timeout=600)
        dropout["sent_end"] = link.sent(link.air)
        return shaped, dropout, link.dropped()
    finally:
        link.close()


def assert_no_loss(shaped: dict, loopback: Path, folder: Path, dropped: int) -> None:
    assert dropped > 0, "the loss rules dropped nothing"
    assert shaped["frames_in"] == FRAMES and shaped["frames_dropped"] == 0
    assert not shaped["lost"], shaped["lost"]
    # a seq is counted recovered only when it came after a fetch of its caches
    assert shaped["recovery"]["recovered"] <= shaped["recovery"]["refetches"], shaped["recovery"]
    assert_same_outputs(loopback, folder / "ground" / "link")


@pytest.mark.timeout(900)
def test_a_flight_over_a_lossy_shaped_link_with_a_dropout_gives_the_loopback_outputs(link_ok, tmp_path):
    """FRAMES simulated frames (JPEG) across 2 Mbit/s with 200 ms of queueing and 5 % packet loss each way, the
    link down for 5 s while the frames cross it (shorter than the routers' lease: the link stalls and resumes):
    every frame arrives, nothing is declared lost, the outputs equal the same flight's over loopback (flown at
    the same time: both mostly wait, one on the link)."""
    with ThreadPoolExecutor(1) as pool:
        reference = pool.submit(fly_loopback, tmp_path / "loopback")
        shaped, dropout, dropped = fly_shaped(tmp_path / "shaped", 5.0)
        loopback = reference.result()
    assert dropout.get("up"), "the flight ended before the dropout"
    assert dropout["sent_end"] - dropout["sent_up"] > 100_000, f"the frames had crossed before the dropout: {dropout}"
    assert_no_loss(shaped, loopback, tmp_path / "shaped", dropped)
    print(f"link: down {dropout['up'] - dropout['down']:.1f} s after {dropout['sent_down']} bytes of "
          f"{dropout['sent_end']}, {dropped} packets dropped, recovery {shaped['recovery']}, {shaped['wall_s']:.1f} s")
