"""Starting stage processes: the command line and environment every launcher uses."""
from __future__ import annotations

import ctypes
import json
import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any, IO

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


def set_items(stage: str, values: dict[str, Any]) -> list[str]:
    """``--set`` arguments for a stage's parameter values."""
    out: list[str] = []
    for k, v in values.items():
        out += ["--set", f"{stage}.{k}={v if isinstance(v, str) else json.dumps(v)}"]
    return out


def stage_command(name: str, *, connect: str, ns: Namespace, input_variant: str | None = None,
                  instance: str = "0", index: int = 0, count: int = 1, values: dict[str, Any] | None = None,
                  wait_for: list[str] | None = None, config: str | None = None) -> list[str]:
    cmd = [sys.executable, "-m", "pipeline.cli", "stage", name, "--connect", connect, "--run", ns.run,
           "--variant", ns.variant, "--instance", instance, "--index", str(index), "--instances", str(count)]
    if input_variant:
        cmd += ["--input-variant", input_variant]
    if wait_for:
        cmd += ["--wait-for", ",".join(wait_for)]
    if config:
        cmd += ["--zenoh-config", config]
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
