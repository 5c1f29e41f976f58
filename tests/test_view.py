"""``flapstitch view``: a paced stitch with ``--view`` seen in a real headless Chromium (the map grows, the
health panel lists every stage), its HTTP endpoints during the run, and ``--foxglove`` read with a plain
WebSocket client speaking Foxglove's protocol."""
from __future__ import annotations

import asyncio
import os
import json
import shutil
import struct
import time
import urllib.error
import urllib.request
import warnings
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import pytest
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

from conftest import flapstitch, run_cli
from pipeline.session import free_tcp_port
from schemas import MosaicPreview, decode
from test_status import STAGES, Launched, synthetic_launch

CHROMIUM, DRIVER = shutil.which("chromium"), shutil.which("chromedriver")


def http_get(url: str, timeout: float = 5.0) -> tuple[int, bytes]:
    try:
        with urllib.request.urlopen(url, timeout=timeout) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read()


def wait_http(url: str, proc, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()
        try:
            if http_get(url, 1.0)[0] == 200:
                return
        except OSError:
            pass
        time.sleep(0.2)
    raise AssertionError(f"{url} never answered")


def browser():
    if not (CHROMIUM and DRIVER):
        pytest.skip("chromium and chromium-driver are not installed (apt-get install chromium chromium-driver)")
    webdriver = pytest.importorskip("selenium.webdriver")
    from selenium.webdriver.chrome.service import Service
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--window-size=1400,800"):
        opts.add_argument(arg)
    return webdriver.Chrome(service=Service(DRIVER), options=opts)


def page_state(driver) -> dict:
    return driver.execute_script("const s = window.flapview; return {previews: s.previews, seq: s.previewSeq, "
                                 "points: s.points.length, box: s.box, rect: s.rect, drawn: s.drawn}")


def wait_page(driver, until, proc, timeout: float = 60.0) -> dict:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        st = page_state(driver)
        if until(st):
            return st
        assert proc.poll() is None, f"{proc.args[3]} ended before the page showed what was expected"
        time.sleep(0.2)
    raise AssertionError(f"the page never got there: {page_state(driver)}")


def test_a_stitch_with_view_shows_the_map_growing_and_every_stage_in_chromium(tmp_path):
    driver = browser()
    shots = tmp_path / "screenshots"
    shots.mkdir()
    port = free_tcp_port()
    base = f"http://127.0.0.1:{port}"
    proc = flapstitch("stitch", "synthetic:frames=600,seed=5", "-o", str(tmp_path / "out"), "--record", "off",
                      "--view", f"127.0.0.1:{port}")
    try:
        wait_http(f"{base}/api/status", proc)
        driver.get(base + "/")
        first = wait_page(driver, lambda s: s["previews"] >= 1 and s["drawn"] > 0 and s["points"] > 0, proc)
        driver.save_screenshot(str(shots / "view-1.png"))
        code, jpeg = http_get(f"{base}/mosaic.jpg")
        assert code == 200
        img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
        assert img is not None and img.shape[0] > 16 and img.shape[1] > 16
        status = json.loads(http_get(f"{base}/api/status")[1])
        run = status["runs"]["stitch/main"]
        assert [g["stage"] for g in run["graph"]] == STAGES
        assert run["map"]["placed"] > 0 and run["map"]["preview_seq"] is not None

        def area(b):
            return (b[2] - b[0]) * (b[3] - b[1])
        second = wait_page(driver, lambda s: s["seq"] >= first["seq"] + 100 and area(s["box"]) > area(first["box"]),
                           proc)
        driver.save_screenshot(str(shots / "view-2.png"))
        assert proc.poll() is None, "the map must be seen growing while the stitch runs"
        assert second["points"] > first["points"]
        a, b = (cv2.imread(str(shots / f"view-{i}.png")) for i in (1, 2))
        assert a.shape == b.shape and np.abs(a.astype(int) - b.astype(int)).mean() > 0.5
        panel = driver.find_element("id", "health").text
        assert all(f"{s}/0" in panel for s in STAGES), panel
        map_px = b[40:-40, :700]  # the map's side of the page: drawn, not the empty background
        assert (map_px.max(axis=2) > 40).mean() > 0.05
        _, err = proc.communicate(timeout=180)
        assert proc.returncode == 0, err
        print(f"screenshots: {shots}")
    finally:
        driver.quit()
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    with pytest.raises(OSError):  # the view stopped with the stitch
        http_get(f"{base}/api/status", 1.0)


async def _foxglove_topics(url: str, wanted: set[str], timeout: float,
                           done: Callable[[dict[str, list[bytes]]], bool]
                           ) -> tuple[dict[str, list[bytes]], dict[str, dict], dict[str, list[str]]]:
    """Connect as a Foxglove client, subscribe to the ``wanted`` channels once advertised, and collect their
    messages until ``done(messages)`` holds (or ``timeout``); return them, every advertised channel, and notes.
    A subscription that stays silent while another wanted channel has had three messages is made again, once
    (seen under load: one of two subscriptions, made as the channels were created, got nothing in 90 s). The
    notes (the server's status messages, the subscriptions made again) are for an assertion's text."""
    import aiohttp
    got: dict[str, list[bytes]] = {}
    by_sub: dict[int, str] = {}  # subscription id -> topic
    subscribed: dict[str, int] = {}  # topic -> its subscription id
    channels: dict[str, dict] = {}
    ids: dict[str, int] = {}
    statuses: list[str] = []
    renewed: set[str] = set()

    async def subscribe(ws, topics: list[str]) -> None:
        subs = []
        for topic in topics:
            sub_id = len(by_sub) + 1
            by_sub[sub_id] = topic
            subscribed[topic] = sub_id
            subs.append({"id": sub_id, "channelId": ids[topic]})
        await ws.send_json({"op": "subscribe", "subscriptions": subs})

    async with aiohttp.ClientSession() as http:
        async with http.ws_connect(url, protocols=("foxglove.sdk.v1", "foxglove.websocket.v1"),
                                   timeout=aiohttp.ClientWSTimeout(ws_close=5)) as ws:
            deadline = time.monotonic() + timeout
            while not done(got) and time.monotonic() < deadline:
                try:
                    msg = await ws.receive(timeout=max(0.1, deadline - time.monotonic()))
                except asyncio.TimeoutError:
                    break
                if msg.type == aiohttp.WSMsgType.TEXT:
                    m = json.loads(msg.data)
                    if m.get("op") == "advertise":  # a channel made as the client connects may come twice
                        fresh = [c["topic"] for c in m["channels"] if c["topic"] in wanted
                                 and c["topic"] not in subscribed]
                        channels.update({c["topic"]: c for c in m["channels"]})
                        ids.update({c["topic"]: c["id"] for c in m["channels"]})
                        if fresh:
                            await subscribe(ws, fresh)
                    elif m.get("op") == "status":
                        statuses.append(str(m.get("message")))
                elif msg.type == aiohttp.WSMsgType.BINARY and msg.data[0] == 1:  # message data
                    sub_id = struct.unpack_from("<I", msg.data, 1)[0]
                    got.setdefault(by_sub[sub_id], []).append(bytes(msg.data[13:]))
                    silent = [t for t in subscribed if t not in got and t not in renewed]
                    if silent and max(len(v) for v in got.values()) >= 3:
                        await ws.send_json({"op": "unsubscribe", "subscriptionIds": [subscribed[t] for t in silent]})
                        renewed.update(silent)
                        await subscribe(ws, silent)
                elif msg.type in (aiohttp.WSMsgType.CLOSED, aiohttp.WSMsgType.ERROR):
                    break
    return got, channels, {"status": statuses, "renewed": sorted(renewed)}


def _same_preview_pair(got: dict[str, list[bytes]], preview: str) -> tuple[MosaicPreview, CompressedImage] | None:
    """A preview and its Foxglove twin with the same capture stamp (the two channels interleave freely)."""
    images = []
    for raw in got.get(preview + "/foxglove", []):
        image = CompressedImage()
        image.ParseFromString(raw)
        images.append(image)
    for raw in got.get(preview, []):
        msg = decode(raw, MosaicPreview)
        for image in images:
            if image.timestamp.ToNanoseconds() == msg.stamp_ns:
                return msg, image
    return None


def test_view_serves_the_mosaic_channels_to_a_foxglove_client(router, tmp_path):
    run = "t-foxglove"
    port, fox = free_tcp_port(), free_tcp_port()
    view = flapstitch("view", "--connect", router, "--run", run, "--listen", f"127.0.0.1:{port}",
                      "--foxglove", str(fox))
    launched = None
    try:
        wait_http(f"http://127.0.0.1:{port}/api/status", view)
        launched = Launched(synthetic_launch(tmp_path, router, run, 300))
        preview = f"fs/{run}/main/mosaic/preview"
        got, channels, notes = asyncio.run(_foxglove_topics(f"ws://127.0.0.1:{fox}", {preview, preview + "/foxglove"},
                                                     90.0, lambda got: _same_preview_pair(got, preview) is not None))
        assert set(got) == {preview, preview + "/foxglove"}, (got.keys(), notes, launched.lines)
        if notes["renewed"]:  # passed, but say so: a silent subscription is worth a look when it recurs
            warnings.warn(f"Foxglove subscriptions made again after silence: {notes}")
        # as the recorder names and types them (pipeline/recorder.py)
        assert (channels[preview]["encoding"], channels[preview]["schemaName"], channels[preview]["schemaEncoding"]) \
            == ("msgpack", "flapstitch.MosaicPreview/1", "jsonschema")
        fox_ch = channels[preview + "/foxglove"]
        assert (fox_ch["encoding"], fox_ch["schemaName"]) == ("protobuf", "foxglove.CompressedImage")
        pair = _same_preview_pair(got, preview)  # the recording's msgpack, byte for byte, and its twin
        assert pair is not None, "no Foxglove image carries the stamp of a preview"
        msg, image = pair
        assert image.format == "jpeg" and image.frame_id == "mosaic" and image.data == msg.image.data
        jpeg = cv2.imdecode(np.frombuffer(image.data, np.uint8), cv2.IMREAD_COLOR)
        assert jpeg is not None and jpeg.shape[:2] == (msg.image.height, msg.image.width)
        assert launched.proc.wait(120) == 0, launched.lines
    finally:
        if launched is not None:
            launched.stop()
        view.terminate()
        view.wait(10)


def test_view_mistakes_are_one_line(router, tmp_path):
    res = run_cli("view", "--listen", "nowhere", timeout=30)
    assert res.returncode == 2 and res.stderr.strip().count("\n") == 0, res.stderr
    assert "give HOST:PORT" in res.stderr
    res = run_cli("stitch", "synthetic:frames=5", "-o", str(tmp_path), "--view", "127.0.0.1:99999", timeout=60)
    assert res.returncode == 2 and "give HOST:PORT" in res.stderr, res.stderr
    port = free_tcp_port()
    first = flapstitch("view", "--connect", router, "--listen", f"127.0.0.1:{port}")
    try:
        wait_http(f"http://127.0.0.1:{port}/api/status", first)
        res = run_cli("view", "--connect", router, "--listen", f"127.0.0.1:{port}", timeout=30)
        assert res.returncode == 2 and res.stderr.strip().count("\n") == 0, res.stderr
        assert "cannot listen on" in res.stderr
    finally:
        first.terminate()
        first.wait(10)


@pytest.mark.parametrize("sets", [[], ["--set", "register.model=attitude", "--set", "register.focal_px=277.13"]],
                         ids=["first-frame canvas", "level canvas (gyro)"])
def test_the_live_map_puts_every_frame_centre_where_mosaic_png_has_it(tmp_path, sets):
    """The view's geometry, fed a real run's recorded messages, against the run's transforms.jsonl."""
    from pipeline.livemap import RunMap
    from pipeline.recording import read
    from schemas import Frame, MosaicUpdate, Registration
    from schemas.messages import MosaicRevision
    res = run_cli("stitch", "synthetic:frames=120,seed=4", "-o", str(tmp_path), *sets, timeout=240)
    assert res.returncode == 0, res.stderr
    m, box = RunMap(), None
    m.set_level(True)
    for r in read(tmp_path / "recording.mcap").messages:
        kind = r.topic.split("/", 3)[3]
        if kind == "mosaic/update":
            u = decode(r.data, MosaicUpdate)
            m.on_update(u)
            box = u.canvas
        elif kind == "mosaic/revision":  # the keyframe graph moved earlier frames
            v = decode(r.data, MosaicRevision)
            m.on_revision(v)
            box = v.canvas if any(v.canvas) else box
        elif kind == "mosaic/preview":
            p = decode(r.data, MosaicPreview)
            m.on_preview(p, p.image.width, p.image.height)
        elif kind == "capture/frame" and m.size is None:
            f = decode(r.data, Frame)
            m.set_size(f.image.width, f.image.height)
        elif kind == "register/registration":
            g = decode(r.data, Registration)
            if g.reference_seq < 0 and g.rectifier is not None:
                m.set_rectifier(g.rectifier)
    assert (m.P0 is not None) == bool(sets)
    live = {p[0]: p[1:3] for p in m.geometry(0)["points"]}
    w, h = m.size
    final = {}
    for line in (tmp_path / "transforms.jsonl").read_text().splitlines():
        rec = json.loads(line)
        c = np.reshape(rec["H"], (3, 3)) @ [w / 2, h / 2, 1]
        final[rec["seq"]] = c[:2] / c[2] + box[:2]  # mosaic.png pixels -> canvas pixels
    assert sorted(live) == sorted(final) == list(range(120))
    err = max(float(np.hypot(*(np.asarray(live[s]) - final[s]))) for s in final)
    assert err < 2.0, err


def test_failed_frames_are_marked_where_the_flight_was_and_missed_updates_counted():
    from pipeline.livemap import RunMap
    from schemas import MosaicUpdate
    from stages.imagemsg import from_array
    m = RunMap()

    def ok(seq: int, tx: float) -> MosaicUpdate:
        return MosaicUpdate(seq=seq, stamp_ns=seq, source="s", status="ok", H=[1, 0, tx, 0, 1, 0, 0, 0, 1],
                            canvas=[0, 0, int(100 + tx), 60])
    m.on_update(MosaicUpdate(seq=0, stamp_ns=0, source="s", status="failed", reason="unreadable"))
    m.on_update(ok(1, 0.0))
    m.on_update(ok(2, 10.0))
    m.on_update(MosaicUpdate(seq=3, stamp_ns=3, source="s", status="failed", reason="registration failed"))
    m.on_update(ok(6, 20.0))  # 4 and 5 never reached the view
    assert m.geometry(0) is None  # no scale before a preview, no size before a frame
    m.set_size(100, 60)
    preview = MosaicPreview(seq=6, stamp_ns=6, image=from_array(np.zeros((30, 60, 3), np.uint8), "jpeg", 80),
                            scale=0.25)
    m.on_preview(preview, 60, 30)
    assert m.k == pytest.approx(0.25 * 120 / 60)  # canvas px per frame px
    assert [p[:3] for p in m.geometry(0)["points"]] == [[1, 25.0, 15.0], [2, 30.0, 15.0], [6, 35.0, 15.0]]
    assert m.failed_marks(0) == [[0, None, None, "unreadable"], [3, 30.0, 15.0, "registration failed"]]
    assert m.summary()["updates_missed"] == 2 and m.summary()["failed"] == 2
    assert m.preview.rect == (0, 0, 120, 60.0)


def test_the_run_picker_shows_each_run_on_the_router(router, tmp_path):
    """Two flights one after the other on one router: the page lists both, shows the active one, and the
    picker brings back the first one's map."""
    port = free_tcp_port()
    driver = browser()
    view = flapstitch("view", "--connect", router, "--listen", f"127.0.0.1:{port}")
    try:
        wait_http(f"http://127.0.0.1:{port}/api/status", view)
        for run in ("t-pick-a", "t-pick-b"):
            launched = Launched(synthetic_launch(tmp_path, router, run, 100))
            assert launched.proc.wait(180) == 0, launched.lines
        status = json.loads(http_get(f"http://127.0.0.1:{port}/api/status")[1])
        for run in ("t-pick-a", "t-pick-b"):
            assert status["runs"][f"{run}/main"]["map"]["placed"] == 100, status["runs"].keys()
        driver.get(f"http://127.0.0.1:{port}/")
        wait_page(driver, lambda s: s["previews"] >= 1 and s["points"] == 100, view)
        options = driver.execute_script("return [...document.getElementById('run').options].map(o => o.value)")
        assert {"t-pick-a/main", "t-pick-b/main"} <= set(options)
        shown = driver.execute_script("return window.flapview.run")
        other = "t-pick-a/main" if shown != "t-pick-a/main" else "t-pick-b/main"
        driver.execute_script(f"const s = document.getElementById('run'); s.value = '{other}'; s.onchange();")
        # the preview counter is the page's total, so the switch is done once the other run's own preview is in
        wait_page(driver, lambda s: driver.execute_script("return window.flapview.run") == other
                  and s["rect"] is not None and s["points"] == 100, view)
    finally:
        driver.quit()
        view.terminate()
        view.wait(10)


def test_a_frozen_view_does_not_hold_the_pipeline(tmp_path):
    """SIGSTOP the view as soon as it answers: the stages publish with blocking congestion control, and the
    run must still complete, all frames placed: a stalled watcher (here even its socket) never holds it."""
    import signal
    port = free_tcp_port()
    proc = flapstitch("stitch", "synthetic:frames=300,seed=6", "-o", str(tmp_path), "--record", "off",
                      "--view", f"127.0.0.1:{port}")
    view_pid = None
    try:
        wait_http(f"http://127.0.0.1:{port}/api/status", proc)
        children = Path(f"/proc/{proc.pid}/task/{proc.pid}/children").read_text().split()
        view_pid = next(int(c) for c in children if b"\0view\0" in Path(f"/proc/{c}/cmdline").read_bytes())
        os.kill(view_pid, signal.SIGSTOP)
        _, err = proc.communicate(timeout=240)
        assert proc.returncode == 0, err
        summary = json.loads((tmp_path / "summary.json").read_text())
        assert summary["frames_placed"] == 300
    finally:
        if view_pid is not None:
            try:
                os.kill(view_pid, signal.SIGCONT)
            except ProcessLookupError:
                pass
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
