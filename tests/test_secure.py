"""The secure profile (deploy/secure/): real routers with TLS, mutual authentication, passwords and the
access-control list, certificates from ``flapstitch certs``, a real flight of the sample across the two."""
from __future__ import annotations

import json
import re
import shutil
import subprocess
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import zenoh

from conftest import ROOT, flapstitch, run_cli, wait_port
from test_recovery import assert_same_outputs
from pipeline.session import free_tcp_port
from schemas.codec import encode
from schemas.messages import Frame, Image

SECURE = ROOT / "deploy" / "secure"


@pytest.fixture(scope="module")
def profile(tmp_path_factory) -> dict:
    """deploy/secure/ copied with fresh certificates, its ports moved to free ones and its paths absolute."""
    d = tmp_path_factory.mktemp("secure")
    made = run_cli("certs", str(d / "certs"))
    assert made.returncode == 0, made.stderr
    ports = {p: str(free_tcp_port()) for p in ("7446", "7447", "7448")}
    for p in SECURE.iterdir():
        if p.is_file():
            text = p.read_text().replace("deploy/secure/", f"{d}/")
            for old, new in ports.items():
                text = text.replace(old, new)
            text = text.replace('"out/ground"', json.dumps(str(d / "ground")))
            text = text.replace('"recordings/', '"' + str(ROOT / "recordings") + "/")
            (d / p.name).write_text(text)
    return {"dir": d, "tls": f"tls/127.0.0.1:{ports['7447']}", "local": f"tcp/127.0.0.1:{ports['7446']}",
            "tls_port": int(ports["7447"])}


def test_shipped_configs_load_and_certs_name_their_identities(profile, tmp_path):
    for p in sorted(SECURE.glob("*.json5")):
        zenoh.Config.from_file(str(p))  # what zenohd -c reads, with the same parser
    from cryptography import x509
    for name in ("ground", "airborne", "viewer"):
        cert = x509.load_pem_x509_certificate((profile["dir"] / "certs" / f"{name}.pem").read_bytes())
        assert cert.subject.get_attributes_for_oid(x509.NameOID.COMMON_NAME)[0].value == name
    assert run_cli("certs", "/proc/no/such").returncode == 2
    ca = (profile["dir"] / "certs" / "ca.pem").read_bytes()
    again = run_cli("certs", str(profile["dir"] / "certs"))  # would lock out whatever trusts the CA
    assert again.returncode == 2 and "already holds a CA" in again.stderr, again.stderr
    assert (profile["dir"] / "certs" / "ca.pem").read_bytes() == ca
    copy = tmp_path / "certs"
    shutil.copytree(profile["dir"] / "certs", copy)
    assert run_cli("certs", str(copy), "--force").returncode == 0 and (copy / "ca.pem").read_bytes() != ca


def _client(profile: dict, endpoint: str, tls: dict | None = None, user: str | None = None,
            password: str | None = None) -> zenoh.Config:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if tls is not None:
        conf.insert_json5("transport/link/tls", json.dumps(tls))
    if user:
        conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password}))
    return conf


def _opens(conf: zenoh.Config) -> bool:
    try:
        zenoh.open(conf).close()
        return True
    except zenoh.ZError:
        return False


def test_a_client_without_certificate_or_password_cannot_connect(profile):
    d = profile["dir"]
    router = flapstitch("router", "--config", str(d / "ground-router.json5"))
    try:
        wait_port(profile["tls_port"], router)
        ca = {"root_ca_certificate": str(d / "certs" / "ca.pem")}
        viewer = {**ca, "connect_certificate": str(d / "certs" / "viewer.pem"),
                  "connect_private_key": str(d / "certs" / "viewer-key.pem"), "enable_mtls": True}
        assert not _opens(_client(profile, profile["tls"], ca, "viewer", "viewer-dev-password"))  # no certificate
        assert not _opens(_client(profile, profile["local"]))  # loopback, no password
        assert not _opens(_client(profile, profile["local"], user="viewer", password="wrong"))
        # the same clients with their credentials get in: what refused them was the missing credential
        assert _opens(_client(profile, profile["tls"], viewer, "viewer", "viewer-dev-password"))
        assert _opens(zenoh.Config.from_file(str(d / "viewer-client.json5")))
    finally:
        router.terminate()
        router.communicate(timeout=10)


def _fly(profile: dict, run: str, intruders: list[zenoh.Session]) -> Path:
    """One flight of the sample through the secure airborne launch file to the running ground side; each
    intruder session publishes frames on the flight's capture key all the while. Returns the flight's folder."""
    d = profile["dir"]
    (d / f"{run}.toml").write_text((d / "airborne.toml").read_text().replace('run = "auto"', f'run = "{run}"'))
    jpeg = cv2.imencode(".jpg", np.full((240, 320, 3), 255, np.uint8))[1].tobytes()
    stop = threading.Event()

    def intrude() -> None:
        seq = 0
        while not stop.wait(0.02):
            msg = encode(Frame(stream="capture", seq=seq % 120, stamp_ns=seq, source="intruder",
                               image=Image(width=320, height=240, encoding="jpeg", data=jpeg)))
            for s in intruders:
                s.put(f"fs/{run}/main/capture/frame", msg)
            seq += 1
    thread = threading.Thread(target=intrude, daemon=True)
    thread.start()
    try:
        air = flapstitch("launch", str(d / f"{run}.toml"))
        _, air_err = air.communicate(timeout=120)
        assert air.returncode == 0, air_err
        summary = d / "ground" / run / "summary.json"
        deadline = time.monotonic() + 60
        while not summary.is_file() or json.loads(summary.read_text())["ended"] != "eos":
            assert time.monotonic() < deadline, f"flight {run} did not end"
            time.sleep(0.2)
    finally:
        stop.set()
        thread.join()
    return d / "ground" / run


def test_an_authenticated_client_without_publish_rights_reaches_no_stage(profile):
    """A viewer and a ground user (both logged in) publish frames on the capture key throughout a flight: the
    flight's outputs equal a clean flight's, and the ground router's log names each denial."""
    d = profile["dir"]
    log_file = d / "ground.log"
    with open(log_file, "w") as fh:  # Zenoh logs (the router's denials) go to stdout, the launcher's to stderr
        ground = flapstitch("launch", str(d / "ground.toml"), stdout=fh, stderr=subprocess.STDOUT)
    intruders = []
    try:
        clean = _fly(profile, "clean", [])
        intruders = [zenoh.open(zenoh.Config.from_file(str(d / c))) for c in ("viewer-client.json5",
                                                                              "ground-client.json5")]
        attacked = _fly(profile, "attacked", intruders)
    finally:
        for s in intruders:
            s.close()
        ground.send_signal(2)
        ground.wait(60)
    assert_same_outputs(clean, attacked)
    records = [json.loads(r) for r in (attacked / "transforms.jsonl").read_text().splitlines()]
    assert len(records) == 120 and all(r["source"] != "intruder" for r in records)
    summary = json.loads((attacked / "summary.json").read_text())
    assert summary["frames_in"] == 120 and summary["errors_reported"] == 0
    log = re.sub(r"\x1b\[[0-9;]*m", "", log_file.read_text(errors="replace"))
    for user in ("viewer", "ground"):
        assert re.search(rf"Username\({user}\).* is unauthorized to Put \(ingress\) on fs/attacked/main/capture/frame",
                         log), user
