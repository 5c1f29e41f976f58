"""``flapstitch launch FILE.toml``: start a router (optionally) and the stages a launch file lists, restart
stages that crash, and stop everything on Ctrl-C.

A launch file::

    [pipeline]
    run = "flight01"               # key space fs/<run>/<variant>/...
    variant = "main"
    connect = "tcp/127.0.0.1:7447" # router the stages join
    zenoh_config = "deploy/ground-client.json5"   # optional: credentials, TLS, ...
    max_restarts = 5               # per stage instance

    [router]                       # optional: run a router here too
    config = "deploy/ground-router.json5"         # and/or listen = ["tcp/0.0.0.0:7447"]

    [stages.register]
    instances = 2                  # shardable stages only
    impl = "stages.register.stage:RegisterStage"  # optional: another implementation (A/B)
    set = { search = "diamond", block = 16 }
"""
from __future__ import annotations

import signal
import socket
import subprocess
import sys
import threading
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline.errors import UserError
from pipeline.keys import Namespace
from pipeline.params import parse_sets, resolve
from pipeline.processes import spawn, stage_command
from pipeline.view import start_view, stop_view
from stages.registry import ORDER, load

SECTIONS = {"pipeline", "router", "stages"}
PIPELINE_KEYS = {"run", "variant", "input_variant", "connect", "zenoh_config", "max_restarts", "log_dir"}
ROUTER_KEYS = {"config", "listen"}
STAGE_KEYS = {"instances", "impl", "set", "wait_for", "connect"}


@dataclass
class Child:
    """One supervised process: how to start it, the running process, and how often it was restarted."""

    name: str
    cmd: list[str]
    log: Path | None
    proc: subprocess.Popen | None = None
    restarts: int = 0
    finished: bool = False
    handle: Any = None

    def start(self) -> None:
        """Start (or restart: a restarted stage resumes at the first seq it sees, see ``--resume``)."""
        if self.handle:
            self.handle.close()
        cmd = self.cmd + (["--resume"] if self.restarts and "stage" in self.cmd else [])
        self.proc, self.handle = spawn(cmd, self.log)


@dataclass
class Plan:
    ns: Namespace
    connect: str
    max_restarts: int
    router: list[str] | None = None
    stages: list[Child] = field(default_factory=list)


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
    ns = Namespace(str(pipe.get("run", "demo")), str(pipe.get("variant", "main")))
    connect = str(pipe.get("connect", "tcp/127.0.0.1:7447"))
    log_dir = Path(pipe["log_dir"]) if "log_dir" in pipe else None
    if log_dir:
        log_dir.mkdir(parents=True, exist_ok=True)
    plan = Plan(ns=ns, connect=connect, max_restarts=int(pipe.get("max_restarts", 5)))
    if "router" in doc:
        r = _check_keys("router", doc["router"], ROUTER_KEYS)
        plan.router = [sys.executable, "-m", "pipeline.cli", "router"]
        if "config" in r:
            plan.router += ["--config", _beside(path, r["config"])]
        listen = r.get("listen") or ([] if "config" in r else [connect.replace("127.0.0.1", "0.0.0.0")])
        for ep in listen:
            plan.router += ["--listen", str(ep)]
    stages = _check_keys("stages", doc.get("stages", {}), set(ORDER))
    overrides = parse_sets(sets, list(stages))
    names = [s for s in ORDER if s in stages]
    counts = {s: _instances(s, _check_keys(f"stages.{s}", stages[s], STAGE_KEYS)) for s in names}
    for name in names:
        spec = _check_keys(f"stages.{name}", stages[name], STAGE_KEYS)
        cls, impl = load(str(spec.get("impl", name)))
        values = dict(spec.get("set", {}))
        values.update(overrides.get(name, {}))
        resolve(name, cls.Params, values)
        n = counts[name]
        if n > 1 and not cls.shardable:
            raise UserError(f"stages.{name}.instances = {n}: stage {name} is sequential, run one instance")
        wait_for = spec.get("wait_for", [f"{s}/{i}" for s in names if s != name for i in range(counts[s])]
                            if not cls.inputs else None)  # every instance, so none misses the first frames
        for i in range(n):
            cmd = stage_command(spec.get("impl", name), connect=str(spec.get("connect", connect)), ns=ns,
                                input_variant=pipe.get("input_variant"), instance=str(i), index=i, count=n,
                                values=values, wait_for=wait_for,
                                config=_beside(path, pipe["zenoh_config"]) if "zenoh_config" in pipe else None)
            plan.stages.append(Child(f"{name}/{i}", cmd, log_dir / f"{name}-{i}.log" if log_dir else None))
    if not plan.stages and not plan.router:
        raise UserError(f"launch file {file} starts nothing: add a [router] or [stages.<name>] table")
    return plan


def _instances(name: str, spec: dict[str, Any]) -> int:
    n = spec.get("instances", 1)
    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
        raise UserError(f"stages.{name}.instances = {n!r}: give a whole number >= 1")
    return n


def _beside(launch_file: Path, name: Any) -> str:
    """A config path from a launch file, relative to the launch file's folder."""
    p = Path(str(name))
    p = p if p.is_absolute() else launch_file.parent / p
    if not p.is_file():
        raise UserError(f"{launch_file}: config file {p} does not exist")
    return str(p)


def _wait_port(endpoint: str, proc: subprocess.Popen, timeout: float = 20.0) -> None:
    """Wait until the router accepts TCP connections on ``endpoint`` (tcp/host:port)."""
    host, _, port = endpoint.split("/", 1)[-1].rpartition(":")
    host = "127.0.0.1" if host in ("0.0.0.0", "[::]", "") else host.strip("[]")
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise UserError(f"the router exited with code {proc.returncode} (is the port in use?)")
        try:
            with socket.create_connection((host, int(port)), timeout=0.5):
                return
        except OSError:
            time.sleep(0.1)
    raise UserError(f"the router did not open {endpoint} within {timeout:.0f} s")


def supervise(plan: Plan, stop: threading.Event, out=sys.stderr, view: str | None = None) -> int:
    """Start everything, restart crashed stages (up to ``max_restarts`` each), return when every stage has
    finished its stream or ``stop`` is set. Exit code 0, or 1 when a stage gave up. ``view`` (HOST:PORT)
    starts ``flapstitch view`` alongside."""
    router = None
    viewer = None
    failed = False
    try:
        if plan.router:
            router = Child("router", plan.router, None)
            router.start()
            _wait_port(plan.connect, router.proc)
            print(f"launch: router up on {plan.connect}", file=out, flush=True)
        if view:
            viewer = start_view(plan.connect, plan.ns.run, view, None)  # its messages on this stderr
        for child in plan.stages:
            child.start()
            print(f"launch: started {child.name} (pid {child.proc.pid})", file=out, flush=True)
        while not stop.wait(0.2):
            if router and router.proc.poll() is not None:
                print(f"launch: the router exited with code {router.proc.returncode}; stopping", file=out)
                return 1
            for child in plan.stages:
                code = None if child.finished else child.proc.poll()
                if code is None:
                    continue
                if code == 0:
                    child.finished = True
                    print(f"launch: {child.name} finished", file=out, flush=True)
                elif child.restarts < plan.max_restarts:
                    child.restarts += 1
                    child.start()
                    print(f"launch: {child.name} exited with code {code}; restarted (pid {child.proc.pid}, "
                          f"restart {child.restarts} of {plan.max_restarts})", file=out, flush=True)
                else:
                    child.finished, failed = True, True
                    print(f"launch: {child.name} exited with code {code} after {child.restarts} restarts; "
                          "giving up on it", file=out, flush=True)
            if plan.stages and all(c.finished for c in plan.stages):
                break
    finally:
        stop_view(viewer)
        for child in plan.stages + ([router] if router else []):
            if child.proc and child.proc.poll() is None:
                child.proc.terminate()
        for child in plan.stages + ([router] if router else []):
            if child.proc:
                try:
                    child.proc.wait(5)
                except subprocess.TimeoutExpired:
                    child.proc.kill()
            if child.handle:
                child.handle.close()
        restarts = {c.name: c.restarts for c in plan.stages if c.restarts}
        print("launch: stopped" + (f"; restarts: {restarts}" if restarts else ""), file=out, flush=True)
    return 1 if failed else 0


def launch(file: str, sets: list[str] | None, view: str | None = None) -> int:
    plan = load_plan(file, sets)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return supervise(plan, stop, view=view)
