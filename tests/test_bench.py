"""Every benchmark runs (a smoke run: a few frames each, results to a temporary file, not bench/results/);
that they call the project's public interfaces only is what keeps them running when the internals change."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest

from conftest import ROOT
from pipeline.processes import child_env

SMOKE = {  # bench -> its arguments for a run of a few frames
    "register.py": ["--pairs", "2"],
    "capture_denoise.py": ["--frames", "4"],
    "canvas_memory.py": ["--frames", "30"],
    "mosaic.py": ["--smoke"],
    "accuracy.py": ["--smoke"],
    "e2e.py": ["--smoke"],
    "record_replay.py": ["--smoke"],
    "link.py": ["--frames-raw", "1", "--frames-jpeg", "2"],
    "fusion.py": ["--smoke"],
    "graph_solve.py": ["--nodes", "8"],
    "handeye.py": ["--smoke"],
    "oblique.py": ["--smoke"],
    "profile_stages.py": ["--clip", "recordings/airplane01-120.mjpeg", "--set", "capture.max_frames=12"],
}


def test_every_bench_has_a_smoke_run():
    assert sorted(SMOKE) == sorted(p.name for p in (ROOT / "bench").glob("*.py"))


@pytest.mark.timeout(600)
@pytest.mark.parametrize("bench", sorted(SMOKE))
def test_bench_smoke(bench, tmp_path):
    if bench == "link.py" and os.environ.get("FLAPSTITCH_LINK_TEST") != "1":
        pytest.skip("bench/link.py shapes a link between network namespaces (root): FLAPSTITCH_LINK_TEST=1 runs it")
    args = list(SMOKE[bench])
    if bench not in ("e2e.py", "record_replay.py", "link.py", "graph_solve.py"):
        args += ["--out", str(tmp_path / "result.md")]
    r = subprocess.run([sys.executable, str(ROOT / "bench" / bench), *args], cwd=ROOT, env=child_env(),
                       capture_output=True, text=True, timeout=560)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "|" in r.stdout or "fps" in r.stdout, r.stdout[-2000:]
