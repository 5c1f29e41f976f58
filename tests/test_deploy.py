"""The shipped deploy/ files: valid Zenoh configs, and the ground + airborne launch files run a real flight
of the sample across two linked routers (ports moved to free ones so the test never clashes)."""
from __future__ import annotations

import json
import re
import time

import json5
import pytest
import zenoh

from conftest import ROOT, flapstitch
from pipeline.launch import load_plan
from pipeline.session import free_tcp_port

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
    f.write_text(f.read_text().replace("instances = 2", 'instances = "two"'))
    with pytest.raises(UserError, match="stages.register.instances = 'two': give a whole number >= 1"):
        load_plan(str(f), [])
