"""Keyframe graph solve time: the graph's Levenberg-Marquardt (damped Gauss-Newton steps, each a direct sparse
solve of the normal equations) against the solver it replaced, scipy's ``least_squares`` (``trf`` + ``lsmr``,
30 evaluations at most) on the same residuals and analytic Jacobian. CPU seconds (``time.thread_time``).

Rings: a drifted ring of keyframes closed by one loop edge (what ``mosaic.loop_span`` keyframes cost when a loop
is found), both models, all but the first keyframe solved at once: time, evaluations, final cost, the worst
corner error against the truth and the largest corner difference between the two solvers' placements.

``--recording FILE.mcap`` (a ``--record full`` recording): the mosaic stage run in-process on its fused frames,
every graph solve done twice from the same graph, by each solver: CPU per solve and the largest corner
difference (canvas pixels) between the two solutions of one solve; the stage goes on with the graph's own.

Usage: .venv/bin/python bench/graph_solve.py [--nodes 16,65,200] [--recording FILE.mcap]
"""
from __future__ import annotations

import argparse
import copy
import os
import sys
import time
from pathlib import Path
from typing import Callable

os.environ.update({k: "1" for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")})

import numpy as np  # noqa: E402
from scipy.optimize import least_squares  # noqa: E402
from scipy.sparse import csr_matrix  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from stages.geometry import frame_corners  # noqa: E402
from stages.mosaic import loops  # noqa: E402
from stages.mosaic.graph import Edge, PoseGraph  # noqa: E402

SHAPE = (240, 320)


class TrustRegionGraph(PoseGraph):
    """The graph with the solver it had before: scipy's trust-region reflective method, LSMR inner solves."""

    def _minimise(self, residuals: Callable[[np.ndarray], np.ndarray], jacobian: Callable[[np.ndarray], csr_matrix],
                  x0: np.ndarray, max_nfev: int) -> tuple[np.ndarray, np.ndarray, int]:
        res = least_squares(residuals, x0, jac=jacobian, method="trf", tr_solver="lsmr", max_nfev=max_nfev,
                            x_scale=1.0, xtol=1e-10, ftol=1e-10)
        return res.x, res.fun, int(res.nfev)


def similarity(dx: float, dy: float, deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, -s, dx], [s, c, dy], [0, 0, 1.0]])


def drifted_ring(n: int, model: str, seed: int, cls: type[PoseGraph] = PoseGraph
                 ) -> tuple[PoseGraph, list[np.ndarray]]:
    """``n`` keyframes round a circle, chained with a small bias each (the chain drifts), one loop edge."""
    rng = np.random.default_rng(seed)
    truth = [similarity(40 * n / (2 * np.pi) * np.sin(a), 40 * n / (2 * np.pi) * (1 - np.cos(a)), np.degrees(a))
             for a in 2 * np.pi * np.arange(n) / n]
    truth = [np.linalg.inv(truth[0]) @ H for H in truth]
    drift = similarity(0.8, -0.5, 0.05 if model == "homography" else 0.0)
    placed = [np.linalg.matrix_power(drift, k) @ H for k, H in enumerate(truth)]
    g = cls(np.eye(3), SHAPE, model)
    for H in placed:
        g.add_node(H)

    def edge(poses: list[np.ndarray], i: int, j: int, kind: str) -> Edge:
        pts = loops.relation_points(np.linalg.inv(poses[i]) @ poses[j], SHAPE)
        assert pts is not None
        return Edge(i, j, pts[0] + rng.normal(0, 0.1, pts[0].shape), pts[1], kind, 0.1)

    for k in range(1, n):
        g.add_edge(edge(placed, k - 1, k, "next"))
    g.add_edge(edge(truth, 0, n - 1, "loop"))
    return g, truth


def corner_gap(a: list[np.ndarray], b: list[np.ndarray], S: np.ndarray, shape: tuple[int, int]) -> float:
    """The largest distance between the corners two lists of placements put on the canvas (``S``)."""
    c = np.column_stack([frame_corners(shape), np.ones(4)])
    gap = 0.0
    for A, B in zip(a, b):
        p, q = c @ (S @ A).T, c @ (S @ B).T
        gap = max(gap, float(np.linalg.norm(p[:, :2] / p[:, 2:] - q[:, :2] / q[:, 2:], axis=1).max()))
    return gap


def recording_cost(g: PoseGraph) -> list[float]:
    """The squared residuals (edges and prior) each of ``g``'s solves ends at: what its solver minimised."""
    costs: list[float] = []
    inner = g._minimise

    def minimise(*args):  # type: ignore[no-untyped-def]
        x, fun, evaluations = inner(*args)
        costs.append(float(fun @ fun))
        return x, fun, evaluations

    g._minimise = minimise  # type: ignore[method-assign]
    return costs


def ring_row(n: int, model: str) -> str:
    out = {}
    for name, cls in (("trf", TrustRegionGraph), ("lm", PoseGraph)):
        g, truth = drifted_ring(n, model, seed=1, cls=cls)
        costs = recording_cost(g)
        t = time.thread_time()
        report = g.solve(list(range(n)))
        out[name] = (time.thread_time() - t, report.evaluations, costs[-1], corner_gap(g.H, truth, g.S, SHAPE), g.H)
    (t0, e0, c0, err0, H0), (t1, e1, c1, err1, H1) = out["trf"], out["lm"]
    return (f"| {model} | {n} | {t0:.3f} ({e0}) | {t1:.3f} ({e1}) | {t0 / t1:.1f}x | {c0:.3f} / {c1:.3f} | "
            f"{err0:.2f} / {err1:.2f} | {corner_gap(H0, H1, np.eye(3), SHAPE):.4f} |")


def recording_rows(path: str) -> list[str]:
    """Each graph solve of the mosaic stage on a recording's fused frames, by both solvers from one graph."""
    from pipeline import recording
    from pipeline.testing import run_stage
    from schemas import decode
    from stages.mosaic.stage import MosaicStage

    port = next(iter(MosaicStage.inputs))
    msgs = [(port, decode(m.data, MosaicStage.inputs[port])) for m in recording.read(path).messages
            if m.topic.endswith("fuse/frame")]
    solve = PoseGraph.solve
    rows: list[tuple[int, float, float, int, int, float]] = []

    def both(self: PoseGraph, active: list[int], max_nfev: int = 30):
        other = copy.deepcopy(self)
        other.__class__ = TrustRegionGraph
        t = time.thread_time()
        before = solve(other, active, max_nfev)
        t_trf = time.thread_time() - t
        t = time.thread_time()
        report = solve(self, active, max_nfev)
        t_lm = time.thread_time() - t
        moved = sorted(report.moved)
        rows.append((len(moved), t_trf, t_lm, before.evaluations, report.evaluations,
                     corner_gap([other.H[k] for k in moved], [self.H[k] for k in moved], self.S, self.shape)))
        return report

    PoseGraph.solve = both  # type: ignore[method-assign]
    try:
        run_stage(MosaicStage, {}, msgs)
    finally:
        PoseGraph.solve = solve  # type: ignore[method-assign]
    a = np.array(rows)
    return [f"{len(rows)} solves, each moving {int(a[:, 0].min())}-{int(a[:, 0].max())} keyframes "
            f"(load {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)", "",
            "| solver | CPU ms per solve, mean | p50 | max | total s | evaluations, mean |", "|---|---|---|---|---|---|",
            *(f"| {name} | {1000 * a[:, c].mean():.1f} | {1000 * np.median(a[:, c]):.1f} | "
              f"{1000 * a[:, c].max():.1f} | {a[:, c].sum():.2f} | {a[:, c + 2].mean():.1f} |"
              for name, c in (("trf + lsmr", 1), ("lm", 2))),
            "", f"largest corner difference between the two solutions of one solve: {a[:, 5].max():.4f} canvas px "
            f"(median {np.median(a[:, 5]):.4f})"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nodes", default="16,65,200")
    ap.add_argument("--recording", help="a --record full recording: its mosaic stage's solves, by both solvers")
    a = ap.parse_args()
    if a.recording:
        print("\n".join(recording_rows(a.recording)))
        return
    print(f"load {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores\n")
    print("| model | keyframes | trf + lsmr CPU s (evaluations) | lm CPU s (evaluations) | speed-up | cost (trf / lm) "
          "| worst corner error px (trf / lm) | largest corner difference trf - lm px |")
    print("|---|---|---|---|---|---|---|---|")
    for model in ("homography", "level"):
        for n in map(int, a.nodes.split(",")):
            print(ring_row(n, model), flush=True)


if __name__ == "__main__":
    main()
