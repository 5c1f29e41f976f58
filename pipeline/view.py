"""``flapstitch view``: a web page with the growing map of a running pipeline and its health, pushed over a
WebSocket; ``/api/status`` and ``/mosaic.jpg`` for other tools; optionally the same data to Foxglove.

The view is a bystander: every subscription is a ring channel (``pipeline.health.Drain``) that drops the
oldest sample when the view falls behind, so a slow browser never holds a stage's blocking publisher.
Previews are dropped freely (each client gets the latest); a dropped update shows as ``updates_missed``.
"""
from __future__ import annotations

import asyncio
import json
import signal
import socket
import subprocess
import sys
import threading
import time
from contextlib import ExitStack
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable

import zenoh

from pipeline.errors import UserError
from pipeline.health import Drain, HealthMonitor
from pipeline.keys import ROOT, check_chunk
from pipeline.livemap import RunMap
from pipeline.processes import spawn
from pipeline.session import open_session
from schemas import DecodeError, Frame, MosaicPreview, MosaicUpdate, Registration, decode
from schemas.messages import MosaicRevision

if TYPE_CHECKING:
    from aiohttp import web

WEB = Path(__file__).with_name("web")
PUSH_S = 0.1      # how often clients get what changed
STATUS_S = 1.0    # and the health table


def parse_listen(text: str) -> tuple[str, int]:
    """``HOST:PORT``, ``:PORT`` or ``PORT`` (host 127.0.0.1)."""
    host, _, port = text.rpartition(":")
    if not port.isdigit() or not 0 < int(port) < 65536:
        raise UserError(f"--listen/--view {text!r}: give HOST:PORT, e.g. 127.0.0.1:8080")
    return host.strip("[]") or "127.0.0.1", int(port)


class ViewSource:
    """What the view knows from the bus: health (``HealthMonitor``) and one ``RunMap`` per run/variant."""

    def __init__(self, session: zenoh.Session, run: str | None = None, foxglove=None) -> None:
        self.session = session
        self.run = run
        self.monitor = HealthMonitor(session)
        self.lock = self.monitor.lock  # one lock: the model is small and every access is short
        self.maps: dict[str, RunMap] = {}
        self.foxglove = foxglove
        self.undecodable = 0
        base = f"{ROOT}/{run or '*'}/*"
        sub = session.declare_subscriber
        self._sized: dict[str, Drain] = {}  # a run's capture frames, until one has told the frame size
        self._drains = [
            Drain(lambda h: sub(f"{base}/mosaic/update", h), 8192, self._on_update, "view updates"),
            Drain(lambda h: sub(f"{base}/mosaic/revision", h), 256, self._on_revision, "view revisions"),
            Drain(lambda h: sub(f"{base}/mosaic/preview", h), 2, self._on_preview, "view previews"),
            Drain(lambda h: sub(f"{base}/register/registration", h), 64, self._on_registration, "view regs"),
        ]
        if foxglove is not None:
            self._drains.append(Drain(lambda h: sub(f"{base}/*/*/*", h), 1024, self._forward, "view foxglove"))

    def _map(self, key: str) -> tuple[str, RunMap]:
        run, variant = key.split("/")[1:3]
        name = f"{run}/{variant}"
        m = self.maps.get(name)
        if m is None:
            m = self.maps[name] = RunMap()
            self._sized[name] = Drain(lambda h: self.session.declare_subscriber(
                f"{ROOT}/{name}/capture/frame", h), 1, self._on_frame, "view frame size")
        return name, m

    def _decode(self, payload: bytes, t):
        try:
            return decode(payload, t)
        except DecodeError:
            self.undecodable += 1
            return None

    def _on_update(self, sample: zenoh.Sample) -> None:
        self._apply(sample, MosaicUpdate, RunMap.on_update)

    def _on_revision(self, sample: zenoh.Sample) -> None:
        self._apply(sample, MosaicRevision, RunMap.on_revision)

    def _apply(self, sample: zenoh.Sample, t: type, apply: Callable[[RunMap, Any], None]) -> None:
        """Decode a map message, apply it to its run's map, and forward it to Foxglove."""
        key, payload = str(sample.key_expr), sample.payload.to_bytes()
        msg = self._decode(payload, t)
        if msg is not None:
            with self.lock:
                apply(self._map(key)[1], msg)
        if self.foxglove is not None:
            self.foxglove.forward(key, payload)

    def _on_preview(self, sample: zenoh.Sample) -> None:
        key, payload = str(sample.key_expr), sample.payload.to_bytes()
        p = self._decode(payload, MosaicPreview)
        if p is None or p.image.encoding != "jpeg":
            return
        with self.lock:
            name, m = self._map(key)
            m.on_preview(p, p.image.width, p.image.height)
            m.set_level(self._mosaic_level(name))
        if self.foxglove is not None:
            self.foxglove.forward(key, payload)

    def _on_registration(self, sample: zenoh.Sample) -> None:
        r = self._decode(sample.payload.to_bytes(), Registration)
        if r is not None and r.reference_seq < 0 and r.status == "ok" and r.rectifier is not None:
            with self.lock:
                self._map(str(sample.key_expr))[1].set_rectifier(r.rectifier)

    def _on_frame(self, sample: zenoh.Sample) -> None:
        f = self._decode(sample.payload.to_bytes(), Frame)
        if f is None or f.image is None:
            return
        with self.lock:
            name, m = self._map(str(sample.key_expr))
            m.set_size(f.image.width, f.image.height)
            drain = self._sized.pop(name, None)
        if drain is not None:
            threading.Thread(target=drain.close, daemon=True).start()  # not from its own thread

    def _forward(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if key.endswith(("/status", "/error")):
            self.foxglove.forward(key, sample.payload.to_bytes())

    def _mosaic_level(self, name: str) -> bool:
        """Whether the run's mosaic draws a level canvas (``mosaic.frame``, from its heartbeat's config)."""
        run, variant = name.split("/")
        inst = self.monitor.health.instances.get((run, variant, "mosaic", "0"))
        if inst is None or inst.status is None:
            return True
        try:
            return json.loads(inst.status.config).get("frame", "level") == "level"
        except (ValueError, AttributeError):
            return True

    def status(self) -> dict[str, Any]:
        """Health of every run (of ``--run`` only, if given) and each map's summary: ``/api/status``."""
        snap = self.monitor.snapshot()
        if self.run:
            snap["runs"] = {k: v for k, v in snap["runs"].items() if v["run"] == self.run}
        with self.lock:
            for name, m in self.maps.items():
                run = snap["runs"].setdefault(name, {"run": name.split("/")[0], "variant": name.split("/")[1],
                                                     "graph": [], "instances": [], "active": False})
                run["map"] = m.summary()
        snap["view"] = {"undecodable": self.undecodable + self.monitor.health.undecodable}
        return snap

    def close(self) -> None:
        for d in [*self._drains, *self._sized.values()]:
            d.close()
        self.monitor.close()


def _default_run(source: ViewSource, status: dict[str, Any]) -> str | None:
    """The run a new page shows: an active one with a map, else any with a map, else any."""
    runs = status["runs"]
    ranked = sorted(runs, key=lambda k: (not runs[k].get("active"), "map" not in runs[k], k))
    return ranked[0] if ranked else None


class Client:
    """One page's WebSocket: what it has been sent of its run's map."""

    def __init__(self, ws: web.WebSocketResponse, run: str | None) -> None:
        self.ws = ws
        self.run = run
        self.reset()

    def reset(self) -> None:
        self.points = 0
        self.failed = 0
        self.preview_seq = -1
        self.revision = -1


async def _push(source: ViewSource, client: Client) -> None:
    """Send what changed, every ``PUSH_S``, until the page goes away."""
    try:
        await _push_changes(source, client)
    except ConnectionResetError:
        return


async def _push_changes(source: ViewSource, client: Client) -> None:
    """A slow page only gets fewer, later previews (each send is awaited, so nothing piles up); the bus
    never waits for it."""
    last_status = 0.0
    while not client.ws.closed:
        now = time.monotonic()
        if now - last_status >= STATUS_S:
            status = source.status()
            if client.run not in status["runs"]:
                client.run = _default_run(source, status)
                client.reset()
            await client.ws.send_json({"t": "status", "run": client.run, "status": status})
            last_status = now
        msg, jpeg = None, None
        with source.lock:
            m = source.maps.get(client.run or "")
            if m is not None:
                if m.revision != client.revision:
                    client.reset()
                    client.revision = m.revision
                geo = m.geometry(client.points)
                if geo is not None:
                    failed = m.failed_marks(client.failed)
                    msg = {"t": "map", "run": client.run, "reset": client.points == 0, **geo, "failed": failed,
                           "summary": m.summary()}
                    client.points += len(geo["points"])
                    client.failed += len(failed)
                if m.preview is not None and m.preview.seq != client.preview_seq:
                    jpeg = m.preview
                    client.preview_seq = m.preview.seq
        if msg is not None and (msg["points"] or msg["failed"] or msg["reset"]):
            await client.ws.send_json(msg)
        if jpeg is not None:
            await client.ws.send_json({"t": "preview", "run": client.run, "seq": jpeg.seq, "rect": jpeg.rect})
            await client.ws.send_bytes(jpeg.jpeg)
        await asyncio.sleep(PUSH_S)


def make_app(source: ViewSource) -> web.Application:
    from aiohttp import WSMsgType, web  # here: `stitch` imports this module and need not wait for aiohttp

    async def index(_: web.Request) -> web.Response:
        return web.FileResponse(WEB / "index.html")

    async def api_status(_: web.Request) -> web.Response:
        return web.json_response(source.status())

    async def mosaic_jpg(request: web.Request) -> web.Response:
        run = request.query.get("run") or _default_run(source, source.status())
        with source.lock:
            m = source.maps.get(run or "")
            preview = m.preview if m else None
        if preview is None:
            return web.Response(status=404, text=f"no mosaic preview of run {run} yet\n")
        return web.Response(body=preview.jpeg, content_type="image/jpeg")

    async def websocket(request: web.Request) -> web.WebSocketResponse:
        ws = web.WebSocketResponse(heartbeat=20)
        await ws.prepare(request)
        client = Client(ws, request.query.get("run"))
        pusher = asyncio.create_task(_push(source, client))
        try:
            async for msg in ws:
                if msg.type == WSMsgType.TEXT:
                    try:
                        wanted = json.loads(msg.data).get("run")
                    except (ValueError, AttributeError):
                        continue
                    if wanted and wanted != client.run:
                        client.run = wanted
                        client.reset()
        finally:
            pusher.cancel()
        return ws

    app = web.Application()
    app.add_routes([web.get("/", index), web.get("/api/status", api_status), web.get("/mosaic.jpg", mosaic_jpg),
                    web.get("/ws", websocket)])
    return app


def serve(connect: str, listen: str, run: str | None = None, foxglove_port: int | None = None,
          zenoh_config: str | None = None) -> int:
    """Run the view until Ctrl-C/SIGTERM."""
    host, port = parse_listen(listen)
    if run:
        check_chunk("run", run)
    with ExitStack() as stack:  # closed in reverse: the view's source, the session, the Foxglove bridge
        bridge = None
        if foxglove_port is not None:
            from pipeline.foxglove import LiveBridge
            bridge = LiveBridge(host, foxglove_port)
            stack.callback(bridge.close)
        session = stack.enter_context(open_session("client", connect=[connect], config_file=zenoh_config))
        source = ViewSource(session, run, bridge)
        stack.callback(source.close)

        async def main() -> None:
            from aiohttp import web
            runner = web.AppRunner(make_app(source), access_log=None)
            await runner.setup()
            try:
                await web.TCPSite(runner, host, port).start()
            except OSError as exc:
                raise UserError(f"cannot listen on {host}:{port}: {exc.strerror}; pick another with --listen") \
                    from None
            print(f"view: http://{host}:{port}/ (run {run or 'any'} on {connect})"
                  + (f"; foxglove ws://{host}:{foxglove_port}" if bridge else ""), file=sys.stderr, flush=True)
            stop = asyncio.Event()
            loop = asyncio.get_running_loop()
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.add_signal_handler(sig, stop.set)
            try:
                await stop.wait()
            finally:
                await runner.cleanup()

        asyncio.run(main())
    return 0


def check_listen(text: str) -> tuple[str, int]:
    """``parse_listen``, and the port free there now (before a run starts, not in the view's log)."""
    host, port = parse_listen(text)
    with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET) as s:
        try:
            s.bind((host, port))
        except OSError as exc:
            raise UserError(f"--view {text}: cannot listen there ({exc.strerror}); pick another port") from None
    return host, port


def start_view(endpoint: str, run: str | None, listen: str, log: Path | None) -> subprocess.Popen:
    """Start ``flapstitch view`` as a child process on a router endpoint (for ``stitch``/``launch --view``);
    ``run`` None: every run (a ground station serving flight after flight); the callers ``check_listen``
    first, before anything of theirs starts."""
    cmd = [sys.executable, "-m", "pipeline.cli", "view", "--connect", endpoint, "--listen", listen] + \
        (["--run", run] if run else [])
    proc, fh = spawn(cmd, log)
    if fh is not None:
        fh.close()  # the child holds its own descriptor
    host, port = parse_listen(listen)
    print(f"view: http://{host}:{port}/", file=sys.stderr, flush=True)
    return proc


def stop_view(proc: subprocess.Popen | None) -> None:
    if proc is None or proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(5)
    except subprocess.TimeoutExpired:
        proc.kill()
