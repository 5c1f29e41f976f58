"""``flapstitch launch FILE.toml``: start a router (optionally) and the stages a launch file lists, restart
whatever crashes (stages resume losslessly, a router comes back and everyone reconnects), and stop
everything on Ctrl-C.

A launch file::

    [pipeline]
    run = "flight01"               # key space fs/<run>/<variant>/...; "*": serve every run that appears on
                                   # the router (a ground station, flight after flight); "auto": a new run id
    variant = "main"
    connect = "tcp/127.0.0.1:7447" # router the stages join
    zenoh_config = "deploy/ground-client.json5"   # optional: credentials, TLS, ...
    max_restarts = 5               # per stage instance (and for the router)
    out = "out/ground"             # optional: per run, out/<run>/ gets logs, recording.mcap, summary.json
    record = "full"                # with out: what the recording holds (full, lean, off)

    [router]                       # optional: run a router here too
    config = "deploy/ground-router.json5"         # and/or listen = ["tcp/0.0.0.0:7447"]

    [stages.register]              # the stages this launcher starts, of the graph
    instances = 2                  # shardable stages only
    indexes = [1]                  # optional: only these of the instances run here (the rest elsewhere: another
                                   # launch file with the same instances, e.g. indexes = [0] on the relay)
    impl = "stages.register.stage:RegisterStage"  # optional: another implementation (A/B)
    set = { search = "diamond", block = 16 }      # "{out}" in a value is the run's output folder

    [graph]                        # optional: the dataflow graph, as in a graph file (pipeline/graph.py);
    base = "default"               # or pipeline.graph = "FILE.toml" (beside the launch file); default:
    sharpen = { impl = "sharpen:Sharpen", splice = "denoise/frame" }   # pipeline/default.toml
"""
from __future__ import annotations

import errno
import socket
import subprocess
import sys
import threading
import time
import tomllib
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Callable

from pipeline.errors import UserError
from pipeline.keys import Namespace, check_chunk, run_wildcard
from pipeline.params import parse_sets, resolve
from pipeline.processes import Child, Supervisor, stage_command, stop_on_signals
from pipeline.recorder import Recorder
from pipeline.router import config_endpoints
from pipeline.session import open_when_up
from pipeline.tap import Tap
from pipeline.view import check_listen, start_view, stop_view
from pipeline.graph import Graph, Node, lean_skip, load as load_graph, parse as parse_graph
from schemas import StageStatus

SECTIONS = {"pipeline", "router", "stages", "graph"}
PIPELINE_KEYS = {"run", "variant", "input_variant", "connect", "zenoh_config", "max_restarts", "log_dir", "out",
                 "record", "stall_s", "graph"}
ROUTER_KEYS = {"config", "listen"}
STAGE_KEYS = {"instances", "indexes", "impl", "set", "wait_for", "connect"}


@dataclass
class StageSpec:
    """One stage of a launch file: what to start for a run: ``indexes`` of its ``instances``."""

    name: str
    node: Node
    values: dict[str, Any]
    instances: int
    wait_for: list[str] | None
    connect: str
    config: str | None
    indexes: list[int]  # which of the instances this launch file runs


@dataclass
class Plan:
    run: str
    variant: str
    connect: str
    max_restarts: int
    input_variant: str | None = None
    router: list[str] | None = None
    router_listen: list[str] = field(default_factory=list)  # its endpoints, as far as the file and its config say
    specs: list[StageSpec] = field(default_factory=list)
    log_dir: Path | None = None
    out: Path | None = None
    record: str = "full"
    stall_s: float = 20.0
    zenoh_config: str | None = None  # the launcher's own session (recorder, progress) logs in as its stages do
    graph: Graph = field(default_factory=load_graph)

    @property
    def serves(self) -> bool:
        """A ground station: every run that appears on the router gets its stages."""
        return self.run == "*"

    def children(self, run: str) -> list[Child]:
        """The stage processes of one run, ``{out}`` in parameter values replaced by its output folder."""
        ns = Namespace(run, self.variant)
        out = self.run_dir(run)
        logs = (out / "logs") if out else self.log_dir
        if logs:
            logs.mkdir(parents=True, exist_ok=True)
        kids = []
        for spec in self.specs:
            values = {k: v.replace("{out}", str(out or ".")) if isinstance(v, str) else v
                      for k, v in spec.values.items()}
            for i in spec.indexes:
                cmd = stage_command(spec.name, node=spec.node, connect=spec.connect, ns=ns,
                                    input_variant=self.input_variant,
                                    instance=str(i), index=i, count=spec.instances, values=values,
                                    wait_for=spec.wait_for, config=spec.config,
                                    state_dir=(out or logs or Path(".")) / ".state")
                kids.append(Child(f"{spec.name}/{i}", cmd, logs / f"{spec.name}-{i}.log" if logs else None))
        return kids

    def run_dir(self, run: str) -> Path | None:
        return self.out / run if self.out and self.serves else self.out

    @property
    def stages(self) -> list[Child]:
        """The stage processes of a launch file with a fixed run (what ``--check`` and tests look at)."""
        return self.children(self.run if not self.serves else "check")


def _check_keys(where: str, table: Any, valid: set[str]) -> dict[str, Any]:
    if not isinstance(table, dict):
        raise UserError(f"{where} must be a table")
    unknown = sorted(set(table) - valid)
    if unknown:
        raise UserError(f"unknown key {where}.{unknown[0]}; valid: {', '.join(sorted(valid))}")
    return table


def load_plan(file: str, sets: list[str] | None) -> Plan:
    """Read and validate a launch file (and ``--set`` overrides) into the processes to start."""
    path = Path(file)
    if not path.is_file():
        raise UserError(f"launch file {file} does not exist; see deploy/ground.toml for an example")
    try:
        doc = tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise UserError(f"launch file {file} is not valid TOML: {exc}") from None
    _check_keys("launch file", doc, SECTIONS)
    pipe = _check_keys("pipeline", doc.get("pipeline", {}), PIPELINE_KEYS)
    run = str(pipe.get("run", "demo"))
    if run == "auto":
        run = datetime.now(timezone.utc).strftime("flight-%Y%m%d-%H%M%S")
    if run != "*":
        check_chunk("run", run)
    connect = str(pipe.get("connect", "tcp/127.0.0.1:7447"))
    record = str(pipe.get("record", "full"))
    if record not in ("full", "lean", "off"):
        raise UserError(f"pipeline.record = {record!r}: one of full, lean, off")
    plan = Plan(run=run, variant=check_chunk("variant", str(pipe.get("variant", "main"))), connect=connect,
                max_restarts=int(pipe.get("max_restarts", 5)), input_variant=pipe.get("input_variant"),
                log_dir=Path(pipe["log_dir"]) if "log_dir" in pipe else None,
                out=Path(pipe["out"]) if "out" in pipe else None, record=record,
                stall_s=float(pipe.get("stall_s", 20.0)))
    if "router" in doc:
        r = _check_keys("router", doc["router"], ROUTER_KEYS)
        plan.router = [sys.executable, "-m", "pipeline.cli", "router"]
        router_config = _beside(path, r["config"]) if "config" in r else None
        if router_config:
            plan.router += ["--config", router_config]
        listen = r.get("listen") or ([] if router_config else [connect.replace("127.0.0.1", "0.0.0.0")])
        for ep in listen:
            plan.router += ["--listen", str(ep)]
        plan.router_listen = [str(ep) for ep in listen] or config_endpoints(router_config)
    if "graph" in doc and "graph" in pipe:
        raise UserError(f"launch file {file}: give the graph once, as [graph] or as pipeline.graph")
    if "graph" in pipe:
        plan.graph = load_graph(_beside(path, pipe["graph"]))
    elif "graph" in doc:
        plan.graph = parse_graph(_check_keys("graph", doc["graph"], set(doc["graph"])), f"{file} [graph]", path.resolve().parent)
    stages = _check_keys("stages", doc.get("stages", {}), set(plan.graph.names))
    overrides = parse_sets(sets, list(stages))
    for name in stages:
        impl = _check_keys(f"stages.{name}", stages[name], STAGE_KEYS).get("impl")
        if impl is not None:
            plan.graph = plan.graph.with_impl(name, str(impl), path.resolve().parent)
    names = [s for s in plan.graph.names if s in stages]
    counts = {s: _instances(s, stages[s]) for s in names}
    config = plan.zenoh_config = _beside(path, pipe["zenoh_config"]) if "zenoh_config" in pipe else None
    for name in names:
        spec = stages[name]
        node = plan.graph[name]
        cls = node.cls
        values = dict(spec.get("set", {}))
        values.update(overrides.get(name, {}))
        resolve(name, cls.Params, {k: v.replace("{out}", ".") if isinstance(v, str) else v for k, v in values.items()})
        n = counts[name]
        if n > 1 and not cls.shardable:
            raise UserError(f"stages.{name}.instances = {n}: stage {name} is sequential, run one instance")
        wait_for = spec.get("wait_for", [f"{s}/{i}" for s in names if s != name for i in range(counts[s])]
                            if not cls.inputs else None)  # every instance, so none misses the first frames
        plan.specs.append(StageSpec(name, node, values, n, wait_for,
                                    str(spec.get("connect", connect)), config, _indexes(name, spec, n)))
    if not plan.specs and not plan.router:
        raise UserError(f"launch file {file} starts nothing: add a [router] or [stages.<name>] table")
    return plan


def _instances(name: str, spec: dict[str, Any]) -> int:
    n = spec.get("instances", 1)
    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
        raise UserError(f"stages.{name}.instances = {n!r}: give a whole number >= 1")
    return n


def _indexes(name: str, spec: dict[str, Any], n: int) -> list[int]:
    """Which of a stage's ``n`` instances this launch file runs (``indexes``; all by default)."""
    idx = spec.get("indexes", list(range(n)))
    if not isinstance(idx, list) or not idx or len(set(idx)) != len(idx) or \
            not all(isinstance(i, int) and not isinstance(i, bool) and 0 <= i < n for i in idx):
        raise UserError(f"stages.{name}.indexes = {idx!r}: give a list of distinct instance numbers in 0..{n - 1} "
                        f"(stages.{name}.instances = {n}), those this launch file runs")
    return idx


def _beside(launch_file: Path, name: Any) -> str:
    """A config path from a launch file, relative to the launch file's folder."""
    p = Path(str(name))
    p = p if p.is_absolute() else launch_file.parent / p
    if not p.is_file():
        raise UserError(f"{launch_file}: config file {p} does not exist")
    return str(p)


def _check_free(endpoint: str) -> None:
    """Fail in one line if something already listens on a TCP (or TLS) endpoint the router is to listen on
    (the router would fail on it only after the launcher had taken that listener for its router). An address
    this host does not have, or another protocol, is left to the router to report."""
    protocol, _, address = endpoint.partition("/")
    host, _, port = address.split("?")[0].split("#")[0].rpartition(":")
    if protocol not in ("tcp", "tls") or not port.isdigit():
        return
    try:
        family, kind, proto, _, addr = socket.getaddrinfo(host.strip("[]") or None, int(port),
                                                          type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)[0]
    except OSError:
        return
    with socket.socket(family, kind, proto) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # TIME_WAIT (a router just stopped) is not in use
        try:
            probe.bind(addr)
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise UserError(f"the router cannot listen on {endpoint}: the port is already in use; stop what "
                                "holds it (another launch or router?) or give the router another port, and "
                                "pipeline.connect with it") from None


def _never_up(proc: subprocess.Popen) -> UserError:
    return UserError(f"the router exited with code {proc.returncode} before it was up (its error is above)")


def _wait_port(endpoint: str, proc: subprocess.Popen, timeout: float = 20.0) -> None:
    """Wait until something accepts TCP connections on ``endpoint`` (tcp/host:port), while the router lives."""
    host, _, port = endpoint.split("/", 1)[-1].rpartition(":")
    host = "127.0.0.1" if host in ("0.0.0.0", "[::]", "") else host.strip("[]")
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise _never_up(proc)
        try:
            with socket.create_connection((host, int(port)), timeout=0.5):
                return
        except OSError:
            time.sleep(0.1)
    raise UserError(f"the router did not open {endpoint} within {timeout:.0f} s")


def stuck(statuses: dict[str, StageStatus]) -> str:
    """The instance furthest behind and what it waits for (from the heartbeats, by "stage/instance")."""
    running = {k: v for k, v in statuses.items() if v.state in ("starting", "running")}
    if not running:
        return "no stage is running"
    resuming = sorted(k for k, v in running.items() if "position" not in v.counters)
    if resuming:  # a restarted instance tells its position once it has resumed (pipeline.stage)
        return f"{', '.join(resuming)} {'is' if len(resuming) == 1 else 'are'} resuming after a restart"
    name, behind = min(running.items(), key=lambda kv: kv[1].counters["position"])
    ahead = max(v.counters["position"] for v in running.values())
    return (f"{name} waits at seq {behind.counters['position']} while the furthest stage is at {ahead}"
            if ahead > behind.counters["position"] else f"every stage waits at seq {ahead} for input")


class Flight:
    """One run's stages, supervised; with ``out``, also its recording, progress and summary.json."""

    def __init__(self, plan: Plan, run: str, session, say: Callable[[str], None]) -> None:
        from pipeline.stitch import Watch  # the orchestrator's view of a run: statuses, progress, the end
        self.run = run
        self.say = say
        self.ns = Namespace(run, plan.variant)
        self.out = plan.run_dir(run)
        self.stall_s = plan.stall_s
        self.t0 = time.monotonic()
        self.sup = Supervisor(plan.max_restarts, lambda text: say(f"{self._label}{text}"))
        self.watch = Watch(self.ns, plan.graph)
        self.recorder = Recorder(self.out / "recording.mcap", skip=lean_skip(plan.graph)
                                 if plan.record == "lean" else ()) if self.out and plan.record != "off" else None
        if self.recorder:
            self.recorder.add_metadata("graph", {"toml": plan.graph.dump()})
        # a recording takes the whole run through one ordered tap; a launcher that records nothing (the relay's,
        # across the radio link) takes only what its watch reads, one tap per key
        keys = [run_wildcard(run)] if self.recorder else self.watch.key_exprs()
        self._lock = threading.Lock()  # several taps call _on_message from their own threads
        self.taps = [Tap(session, key, self._on_message) for key in keys] if session is not None else []
        self.failed = False
        self._shown = -1
        self._progress_at = self._summary_at = self._moved_at = time.monotonic()
        for child in plan.children(run):
            self.sup.start(child)
            say(f"{self._label}started {child.name} (pid {child.proc.pid})")

    @property
    def _label(self) -> str:
        return f"{self.run}: " if self.out and self.out.name == self.run else ""

    def _on_message(self, key: str, payload: bytes) -> None:
        with self._lock:
            if self.recorder:
                self.recorder.write(key, payload)
            self.watch.on_message(key, payload)

    def poll(self) -> bool:
        """Restart what crashed, show progress, say what is stuck; True once every stage has finished."""
        for child in self.sup.poll():
            self.failed = True
        now = time.monotonic()
        if self.watch.updates != self._shown:
            self._shown, self._moved_at = self.watch.updates, now
        if now - self._progress_at > 2.0 and self.watch.updates:
            self._progress_at = now
            self.say(f"{self._label}{self.watch.updates} frames placed")
        if now - self._moved_at > self.stall_s and self.watch.statuses:
            self._moved_at = now
            self.say(f"{self._label}no progress for {self.stall_s:.0f} s: {self._stuck()}")
        if self.out and now - self._summary_at > 2.0:
            self._summary_at = now
            self.write_summary("running")
        st = self.watch.statuses
        return bool(self.sup.children) and all(
            c.finished or (c.name in st and st[c.name].state == "finished") for c in self.sup.children)

    def _stuck(self) -> str:
        return stuck(self.watch.statuses)

    def write_summary(self, ended: str) -> dict[str, Any]:
        """The run's summary as it stands (in ``summary.json`` too, with an output folder)."""
        from pipeline.stitch import summarise, write_json
        summary = summarise(self.watch, time.monotonic() - self.t0, self.sup, self.recorder)
        summary.update(run=self.run, ended=ended)
        if self.out:
            self.out.mkdir(parents=True, exist_ok=True)
            write_json(self.out / "summary.json", summary)
        return summary

    def close(self, ended: str) -> None:
        self.sup.stop_all()
        for tap in self.taps:
            tap.close()
        if self.recorder:
            self.recorder.close()
        summary = self.write_summary(ended)  # the last progress line may be seconds old: the end's counts
        restarts = self.sup.restarts()
        self.say(f"run {self.run} ended: {ended}; placed {summary['frames_placed']}/{summary['frames_in']} frames"
                 + (f"; restarts: {restarts}" if restarts else ""))


def _runs_appearing(session, plan: Plan, known: set[str]) -> list[str]:
    """Runs on the router with a live stage that is not one of ours (the airborne capture)."""
    ours = {spec.name for spec in plan.specs}
    replies = session.liveliness().get(f"fs/*/{plan.variant}/alive/*/*", timeout=1.0)
    runs = []
    for r in replies:
        if r.ok is None:
            continue
        parts = str(r.ok.key_expr).split("/")
        if parts[4] not in ours and parts[1] not in known and parts[1] not in runs:
            runs.append(parts[1])
    return sorted(runs)


def supervise(plan: Plan, stop: threading.Event, out=sys.stderr, view: str | None = None) -> int:
    """Start everything, restart what crashes, return when every stage has finished its stream (a fixed
    run) or ``stop`` is set. Exit code 0, or 1 when a stage gave up. ``view`` (HOST:PORT) starts
    ``flapstitch view`` alongside."""
    def say(text: str) -> None:
        print(f"launch: {text}", file=out, flush=True)

    router: Child | None = None
    router_restarts = 0
    flights: dict[str, Flight] = {}
    done: set[str] = set()
    failed = False
    session = viewer = None
    try:
        if plan.router:
            router = Child("router", plan.router, None)
            router.start()
            _wait_port(plan.connect, router.proc)
        # up once the launcher's session is open: a listener on plan.connect may be another program's
        session = open_when_up("client", [plan.connect], say, stop, config_file=plan.zenoh_config,
                               alive=(lambda: router.proc.poll() is None) if router else None)
        if session is None and router and router.proc.poll() is not None:
            raise _never_up(router.proc)
        if session is None:
            return 0
        if router:
            say(f"router up on {plan.connect}")
        if view:
            viewer = start_view(plan.connect, None if plan.serves else plan.run, view, None)
        if not plan.serves and plan.specs:
            flights[plan.run] = Flight(plan, plan.run, session, say)
        elif plan.serves:
            say(f"serving every run on {plan.connect}; waiting for a flight (start the airborne side)")
        last_look = 0.0
        while not stop.wait(0.2):
            if router and router.proc.poll() is not None:
                if router_restarts >= plan.max_restarts:
                    say(f"the router exited with code {router.proc.returncode} after {router_restarts} "
                        "restarts; stopping")
                    return 1
                router_restarts += 1
                code = router.proc.returncode
                router.start()
                say(f"the router exited with code {code}; restarted (pid {router.proc.pid}); the stages reconnect")
            if plan.serves and time.monotonic() - last_look > 0.5:
                last_look = time.monotonic()
                for run in _runs_appearing(session, plan, done | set(flights)):
                    say(f"flight {run} appeared; starting its stages")
                    flights[run] = Flight(plan, run, session, say)
            for run, flight in list(flights.items()):
                if flight.poll():
                    failed |= flight.failed
                    flight.close("eos" if not flight.failed else "failed: a stage gave up")
                    done.add(run)
                    del flights[run]
            if not plan.serves and not flights and plan.specs:
                break
    finally:
        stop_view(viewer)
        for flight in flights.values():
            flight.close("interrupted")
        if router:
            router.stop()
            router.reap(10)
        if session is not None:
            session.close()
        if router_restarts:
            say(f"router restarts: {router_restarts}")
        say("stopped")
    return 1 if failed else 0


def launch(file: str, sets: list[str] | None, view: str | None = None) -> int:
    plan = load_plan(file, sets)
    if view:
        check_listen(view)  # before the router and the stages start, not after
    for endpoint in plan.router_listen:
        _check_free(endpoint)  # a busy port in one line now, not a router dying after the launcher waits for it
    stop = threading.Event()
    stop_on_signals(stop)
    return supervise(plan, stop, view=view)
