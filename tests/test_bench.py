"""Every benchmark runs (a smoke run: a few frames each, results to a temporary file, not bench/results/);
that they call the project's public interfaces only is what keeps them running when the internals change."""
from __future__ import annotations

import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor

import pytest

from conftest import ROOT
from pipeline.processes import child_env

SMOKE = {  # bench -> its arguments for a run of a few frames
    "register.py": ["--pairs", "2"],
    "capture_denoise.py": ["--frames", "4"],
    "canvas_memory.py": ["--frames", "30"],
    "chaos.py": ["--smoke"],
    "mosaic.py": ["--smoke"],
    "drift.py": ["--smoke"],
    "accuracy.py": ["--smoke"],
    "e2e.py": ["--smoke"],
    "cpu.py": ["--smoke"],
    "stage_phases.py": ["--smoke"],
    "record_replay.py": ["--smoke"],
    "link.py": ["--frames-raw", "1", "--frames-jpeg", "2"],
    "fusion.py": ["--smoke"],
    "graph_solve.py": ["--nodes", "8"],
    "handeye.py": ["--smoke"],
    "oblique.py": ["--smoke"],
    "seams.py": ["--limit", "3", "--scale", "0.2"],
    "profile_stages.py": ["--clip", "recordings/airplane01-120.mjpeg", "--set", "capture.max_frames=12",
                          "--rate", "25"],
}


def test_every_bench_has_a_smoke_run():
    assert sorted(SMOKE) == sorted(p.name for p in (ROOT / "bench").glob("*.py"))


def skipped(bench: str) -> str | None:
    if bench == "link.py" and os.environ.get("FLAPSTITCH_LINK_TEST") != "1":
        return "bench/link.py shapes a link between network namespaces (root): FLAPSTITCH_LINK_TEST=1 runs it"
    return None


@pytest.fixture(scope="module")
def smoke_runs(tmp_path_factory) -> dict[str, subprocess.CompletedProcess]:
    """Every bench's smoke run, two at a time: each is mostly a pipeline starting up (imports, sessions,
    liveliness), which leaves a core idle; run one after another they took 4.6 min of the suite."""
    def args(bench: str) -> list[str]:
        if bench in ("e2e.py", "cpu.py", "stage_phases.py", "record_replay.py", "link.py", "graph_solve.py"):
            return list(SMOKE[bench])
        return [*SMOKE[bench], "--out", str(tmp_path_factory.mktemp(bench.removesuffix(".py")) / "result.md")]

    def run(bench_args: tuple[str, list[str]]) -> subprocess.CompletedProcess:
        bench, a = bench_args
        return subprocess.run([sys.executable, str(ROOT / "bench" / bench), *a], cwd=ROOT, env=child_env(),
                              capture_output=True, text=True, timeout=560)
    # the folders are made here, not in the threads: pytest's temporary folders are not made thread-safely
    todo = [(b, args(b)) for b in sorted(SMOKE) if skipped(b) is None]
    with ThreadPoolExecutor(max_workers=2) as pool:
        return dict(zip((b for b, _ in todo), pool.map(run, todo)))


@pytest.mark.timeout(1200)
@pytest.mark.parametrize("bench", sorted(SMOKE))
def test_bench_smoke(bench, smoke_runs):
    if skipped(bench):
        pytest.skip(skipped(bench))
    r = smoke_runs[bench]
    assert r.returncode == 0, r.stderr[-3000:]
    assert "|" in r.stdout or "fps" in r.stdout, r.stdout[-2000:]
