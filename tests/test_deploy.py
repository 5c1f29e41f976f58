"""The shipped deploy/ files: valid Zenoh configs, and the ground + airborne launch files run a real flight
of the sample across two linked routers (ports moved to free ones so the test never clashes)."""
from __future__ import annotations

import json
import re
import time

import json5
import pytest
import zenoh

from conftest import ROOT, flapstitch, run_cli
from pipeline.launch import load_plan
from pipeline.session import free_tcp_port
from test_recovery import assert_same_outputs

DEPLOY = ROOT / "deploy"


@pytest.mark.parametrize("name", sorted(p.name for p in DEPLOY.glob("*.json5")))
def test_zenoh_configs_load(name):
    doc = json5.loads((DEPLOY / name).read_text())
    assert doc["mode"] in ("router", "client", "peer")
    zenoh.Config.from_file(str(DEPLOY / name))  # what zenohd -c reads, with the same parser


@pytest.mark.parametrize("name", ["ground.toml", "airborne.toml"])
def test_launch_files_are_valid(name):
    plan = load_plan(str(DEPLOY / name), [])
    assert plan.stages and plan.router


def test_one_ground_station_serves_two_flights_of_the_airborne_launch_file_in_a_row(tmp_path):
    """The shipped files as they are (ports moved to free ones): the ground side stays up and gives each
    flight its own folder with complete outputs; the airborne side may start first and waits."""
    ground_port, air_port = free_tcp_port(), free_tcp_port()
    for p in (p for p in DEPLOY.iterdir() if p.is_file()):
        text = p.read_text().replace("7447", str(ground_port)).replace("7448", str(air_port))
        text = text.replace('"out/ground"', json.dumps(str(tmp_path / "ground")))
        text = text.replace('"recordings/', '"' + str(ROOT / "recordings") + "/")
        (tmp_path / p.name).write_text(text)
    air = flapstitch("launch", str(tmp_path / "airborne.toml"))  # first: it waits for the ground
    ground = None
    try:
        time.sleep(2.0)
        ground = flapstitch("launch", str(tmp_path / "ground.toml"))
        _, air_err = air.communicate(timeout=120)
        assert air.returncode == 0, air_err
        assert "waiting for" in air_err
        time.sleep(1.5)  # a new run id: the clock's second has changed
        air = flapstitch("launch", str(tmp_path / "airborne.toml"))
        _, air_err = air.communicate(timeout=120)
        assert air.returncode == 0, air_err
        deadline = time.monotonic() + 60
        while len(list((tmp_path / "ground").glob("*/summary.json"))) < 2 or not all(
                json.loads(s.read_text())["ended"] == "eos" for s in (tmp_path / "ground").glob("*/summary.json")):
            assert time.monotonic() < deadline, list((tmp_path / "ground").glob("*/*"))
            time.sleep(0.2)
        flights = sorted((tmp_path / "ground").iterdir())
        assert len(flights) == 2 and all(f.name.startswith("flight-") for f in flights)
        for flight in flights:
            records = (flight / "transforms.jsonl").read_text().splitlines()
            assert len(records) == 120 and all(json.loads(r)["status"] == "ok" for r in records)
            assert (flight / "recording.mcap").stat().st_size > 0 and list((flight / "logs").glob("*.log"))
        assert ground.poll() is None  # still serving
        ground.send_signal(2)
        _, ground_err = ground.communicate(timeout=60)
        assert ground.returncode == 0, ground_err
        assert re.search(r"started register/1", ground_err)
        # each flight's end says its final count (the last progress line may be seconds older)
        assert len(re.findall(r"ended: eos; placed 120/120 frames", ground_err)) == 2, ground_err
    finally:
        for proc in (ground, air):
            if proc is not None and proc.poll() is None:
                proc.kill()


def test_a_source_waits_for_every_instance_and_a_bad_instance_count_is_one_clear_error(tmp_path):
    """With two register instances the source starts only once both are up (the second would otherwise miss
    the first frames); a count that is not a whole number >= 1 is named, not a traceback."""
    from pipeline.errors import UserError
    f = tmp_path / "l.toml"
    f.write_text('[pipeline]\nconnect = "tcp/127.0.0.1:7447"\n[stages.capture]\nset = { source = "x.mp4" }\n'
                 '[stages.denoise]\n[stages.register]\ninstances = 2\n')
    capture = next(c for c in load_plan(str(f), []).stages if c.name == "capture/0")
    assert capture.cmd[capture.cmd.index("--wait-for") + 1] == "denoise/0,register/0,register/1"
    f.write_text(f.read_text().replace("instances = 2", "instances = 2\nindexes = [1]"))
    assert [c.name for c in load_plan(str(f), []).stages] == ["capture/0", "denoise/0", "register/1"]
    f.write_text(f.read_text().replace("indexes = [1]", "indexes = [2]"))
    with pytest.raises(UserError, match=r"stages.register.indexes = \[2\]: give a list of distinct instance "
                                        r"numbers in 0..1 \(stages.register.instances = 2\)"):
        load_plan(str(f), [])
    f.write_text(f.read_text().replace("instances = 2\nindexes = [2]", 'instances = "two"'))
    with pytest.raises(UserError, match="stages.register.instances = 'two': give a whole number >= 1"):
        load_plan(str(f), [])


def test_register_instances_split_between_relay_and_ground_give_the_outputs_of_one_process(tmp_path):
    """Scaling across hosts: the relay runs capture, denoise and register instance 0 of 3, the ground station
    instances 1 and 2 (``indexes``) with fuse and mosaic, each side on its own router; the flight's outputs are
    those of a plain stitch of the same source with the same settings in one register process."""
    ground_port, air_port = free_tcp_port(), free_tcp_port()
    for p in (p for p in DEPLOY.iterdir() if p.is_file()):
        text = p.read_text().replace("7447", str(ground_port)).replace("7448", str(air_port))
        text = text.replace('"out/ground"', json.dumps(str(tmp_path / "ground"))).replace('run = "auto"', 'run = "split"')
        text = text.replace('"recordings/', '"' + str(ROOT / "recordings") + "/")
        (tmp_path / p.name).write_text(text)
    ground, air = (tmp_path / "ground.toml").read_text(), (tmp_path / "airborne.toml").read_text()
    denoise = '[stages.denoise]\nset = { method = "gaussian", sigma = 1.0 }\n'
    register = ground[ground.index("[stages.register]"):ground.index("[stages.fuse]")]
    assert denoise in ground and "instances = 2" in register
    ground = ground.replace(denoise, "").replace(register, register.replace(
        "instances = 2", "instances = 3\nindexes = [1, 2]"))
    air = air.replace('wait_for = ["denoise", "register/0", "register/1", "fuse", "mosaic"]',
                      'wait_for = ["denoise", "register/0", "register/1", "register/2", "fuse", "mosaic"]')
    air += "\n" + denoise + "\n" + register.replace("instances = 2", "instances = 3\nindexes = [0]")
    (tmp_path / "ground.toml").write_text(ground)
    (tmp_path / "airborne.toml").write_text(air)
    assert [c.name for c in load_plan(str(tmp_path / "airborne.toml"), []).stages] == \
        ["capture/0", "denoise/0", "register/0"]
    g = flapstitch("launch", str(tmp_path / "ground.toml"))
    try:
        a = flapstitch("launch", str(tmp_path / "airborne.toml"))
        _, air_err = a.communicate(timeout=120)
        assert a.returncode == 0, air_err
        summary = tmp_path / "ground" / "split" / "summary.json"
        deadline = time.monotonic() + 60
        while not summary.is_file() or json.loads(summary.read_text())["ended"] != "eos":
            assert time.monotonic() < deadline and g.poll() is None, g.stderr.read() if g.poll() is not None else ""
            time.sleep(0.2)
    finally:
        g.send_signal(2)
        g.communicate(timeout=60)
    stages = json.loads(summary.read_text())["stages"]
    assert {k: v["counters"]["processed"] for k, v in stages.items() if k.startswith("register")} == \
        {"register/0": 40, "register/1": 40, "register/2": 40}
    ref = tmp_path / "one"
    sets = ["capture.encoding=jpeg", "capture.jpeg_quality=90", "denoise.method=gaussian", "denoise.sigma=1.0",
            "register.search=diamond", "register.criterion=sad", "register.block=16", "register.range=7",
            "register.model=homography", "fuse.method=none", "mosaic.blend=feather"]
    r = run_cli("stitch", str(ROOT / "recordings" / "airplane01-120.mjpeg"), "-o", str(ref), "--record", "off",
                *[a for s in sets for a in ("--set", s)])
    assert r.returncode == 0, r.stderr
    assert_same_outputs(ref, tmp_path / "ground" / "split")
