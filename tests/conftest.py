"""Shared fixtures: a real Zenoh router (the CI one, or one started here), stage processes, real data."""
from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.processes import child_env
from pipeline.session import free_tcp_port

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("FLAPSTITCH_DATA", ROOT.parent / "shared" / "data"))
SAMPLE = ROOT / "recordings" / "airplane01-120.mjpeg"
AIRPLANE = DATA / "video" / "airplane01.mjpeg"


def need(path: Path) -> Path:
    """Skip the test cleanly when a file of ../shared/data is absent."""
    if not path.exists():
        pytest.skip(f"test data {path} is not present")
    return path


def wait_port(port: int, proc: subprocess.Popen | None = None, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"router exited with {proc.returncode}: {proc.stderr.read() if proc.stderr else ''}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return
        except OSError:
            time.sleep(0.1)
    raise RuntimeError(f"nothing listens on port {port}")


def flapstitch(*args: str, **kw) -> subprocess.Popen:
    """Start ``flapstitch ARGS`` as a process (the installed CLI module, this interpreter)."""
    return subprocess.Popen([sys.executable, "-m", "pipeline.cli", *args], env=child_env(), cwd=ROOT,
                            stdout=kw.pop("stdout", subprocess.PIPE), stderr=kw.pop("stderr", subprocess.PIPE),
                            text=True, start_new_session=True, **kw)


def run_cli(*args: str, timeout: float = 240.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pipeline.cli", *args], env=child_env(), cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="session")
def router() -> str:
    """Endpoint of a running Zenoh router: $FLAPSTITCH_TEST_ROUTER (CI starts one), else our own."""
    given = os.environ.get("FLAPSTITCH_TEST_ROUTER")
    if given:
        wait_port(int(given.rsplit(":", 1)[1]))
        yield given
        return
    port = free_tcp_port()
    proc = flapstitch("router", "--listen", f"tcp/127.0.0.1:{port}")
    try:
        wait_port(port, proc)
        yield f"tcp/127.0.0.1:{port}"
    finally:
        proc.terminate()
        proc.wait(10)


@pytest.fixture(scope="session")
def sample_frames() -> list[np.ndarray]:
    """The bundled sample's frames (real video, grey)."""
    cap = cv2.VideoCapture(str(SAMPLE))
    out = []
    while True:
        ok, img = cap.read()
        if not ok:
            break
        out.append(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY))
    assert len(out) == 120
    return out
