"""Starting stage processes: the command line and environment every launcher uses."""
from __future__ import annotations

import ctypes
import json
import os
import re
import signal
import subprocess
import sys
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, IO

from pipeline.keys import Namespace

# One compute thread per process: results must not depend on thread counts, and the stages already run
# as parallel processes.
PINNED_THREADS = {k: "1" for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
                                   "NUMEXPR_NUM_THREADS", "NUMBA_NUM_THREADS")}


def child_env() -> dict[str, str]:
    env = dict(os.environ)
    env.update(PINNED_THREADS)
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


def stop_on_signals(stop: threading.Event, signals: tuple[int, ...] = (signal.SIGINT, signal.SIGTERM)) -> None:
    """Set ``stop`` on any of ``signals``. The handler only writes a byte to a pipe and a thread sets the
    event: a handler that called ``stop.set()`` itself deadlocked a stage whose parent died, because the
    second signal (SIGTERM from the parent's death, after SIGINT) came while the first handler held the
    event's lock, and ``threading.Event`` is not reentrant."""
    r, w = os.pipe()
    os.set_blocking(w, False)

    def handler(signum: int, frame: object) -> None:
        try:
            os.write(w, b"!")
        except BlockingIOError:  # a byte is already waiting: the event is about to be set
            pass

    def relay() -> None:
        os.read(r, 1)
        stop.set()

    threading.Thread(target=relay, name="signals", daemon=True).start()
    for sig in signals:
        signal.signal(sig, handler)


def set_items(stage: str, values: dict[str, Any]) -> list[str]:
    """``--set`` arguments for a stage's parameter values."""
    out: list[str] = []
    for k, v in values.items():
        out += ["--set", f"{stage}.{k}={v if isinstance(v, str) else json.dumps(v)}"]
    return out


def stage_command(name: str, *, connect: str, ns: Namespace, node: Any = None, input_variant: str | None = None,
                  instance: str = "0", index: int = 0, count: int = 1, values: dict[str, Any] | None = None,
                  wait_for: list[str] | None = None, config: str | None = None, state_dir: Path | None = None,
                  rate: float | None = None, live: bool = False, linger: bool = True) -> list[str]:
    cmd = [sys.executable, "-m", "pipeline.cli", "stage", name, "--connect", connect, "--run", ns.run,
           "--variant", ns.variant, "--instance", instance, "--index", str(index), "--instances", str(count)]
    if node is not None:  # a graph's node (pipeline.graph.Node): its implementation and wiring
        cmd += ["--impl", node.impl] + [x for item in node.wiring() for x in ("--input", item)]
    if input_variant:
        cmd += ["--input-variant", input_variant]
    if wait_for:
        cmd += ["--wait-for", ",".join(wait_for)]
    if config:
        cmd += ["--zenoh-config", config]
    if state_dir:
        cmd += ["--state-dir", str(state_dir)]
    if rate:
        cmd += ["--rate", str(rate)]
    if live:
        cmd += ["--live"]
    if linger:  # the orchestrator stops the stages once the whole run has ended
        cmd += ["--linger"]
    return cmd + set_items(name, values or {})


def _die_with_parent() -> None:
    """In the child (Linux): get SIGTERM when the parent dies, even by SIGKILL, so no stage outlives the
    orchestrator and its embedded router."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def spawn(cmd: list[str], log: Path | None) -> tuple[subprocess.Popen, IO[bytes] | None]:
    """Start a child in its own process group (Ctrl-C reaches only the parent, which stops the children in
    order), stderr to ``log`` (or inherited)."""
    fh = open(log, "ab") if log else None
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=fh or None, stderr=fh or None, env=child_env(),
                            start_new_session=True, preexec_fn=_die_with_parent if sys.platform == "linux" else None)
    return proc, fh


def tail(path: Path, lines: int = 6) -> str:
    try:
        text = path.read_text(errors="replace").strip().splitlines()
    except OSError:
        return ""
    return "\n".join(text[-lines:])


ERROR_LINE = re.compile(r"\b\w*(Error|Exception)\b|\berror:|Traceback")


def last_error(path: Path | None) -> str:
    """The last line of log ``path`` that reports an error (an exception's own line, an ``error:``), else its
    last line; empty if there is no log."""
    lines = tail(path, 200).splitlines() if path else []
    return next((line for line in reversed(lines) if ERROR_LINE.search(line)), lines[-1] if lines else "")


@dataclass
class Child:
    """One supervised process: how to start it, the running process, and how often it was restarted. A
    restarted stage gets ``--resume`` (it rebuilds its state and goes on losslessly) and its restart count."""

    name: str
    cmd: list[str]
    log: Path | None
    proc: subprocess.Popen | None = None
    restarts: int = 0
    finished: bool = False
    handle: IO[bytes] | None = None

    @property
    def is_stage(self) -> bool:
        return "stage" in self.cmd[3:5]

    def start(self) -> None:
        if self.handle:
            self.handle.close()
        again = ["--resume", "--restarts", str(self.restarts)] if self.restarts and self.is_stage else []
        self.proc, self.handle = spawn(self.cmd + again, self.log)

    def why(self) -> str:
        """Why the process stopped, in one line: its exit code and the last error its log reports."""
        code = self.proc.returncode if self.proc else None
        return f"exited with code {code}: {last_error(self.log) or 'no output'}"

    def stop(self) -> None:
        if self.proc and self.proc.poll() is None:
            self.proc.terminate()

    def reap(self, timeout: float) -> None:
        """Wait for the process (killing it after ``timeout``) and close its log."""
        if self.proc:
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if self.handle:
            self.handle.close()
            self.handle = None


class Supervisor:
    """Restarts children that exit with an error, up to ``max_restarts`` each; ``poll`` says what changed."""

    def __init__(self, max_restarts: int, say: Callable[[str], None]) -> None:
        self.max_restarts = max_restarts
        self.say = say
        self.children: list[Child] = []

    def start(self, child: Child) -> Child:
        child.start()
        self.children.append(child)
        return child

    def poll(self) -> list[Child]:
        """Restart crashed children; returns those that exhausted their restarts (they stay down)."""
        gave_up = []
        for child in self.children:
            code = None if child.finished else child.proc.poll()
            if code is None:
                continue
            if code == 0:
                child.finished = True
            elif child.restarts < self.max_restarts:
                child.restarts += 1
                child.start()
                self.say(f"{child.name} exited with code {code}; restarted (pid {child.proc.pid}, "
                         f"restart {child.restarts} of {self.max_restarts})")
            else:
                child.finished = True
                gave_up.append(child)
                self.say(f"{child.name} exited with code {code} after {child.restarts} restarts; giving up on it"
                         + (f" (log: {child.log}: {last_error(child.log)})" if child.log else ""))
        return gave_up

    def restarts(self) -> dict[str, int]:
        return {c.name: c.restarts for c in self.children if c.restarts}

    def stop_all(self, timeout: float = 20.0) -> None:
        """SIGTERM to everyone (stages save their outputs), then wait; SIGKILL what does not exit."""
        for child in self.children:
            child.stop()
        for child in self.children:
            child.reap(timeout)
