"""Keyframe graph solve time: the analytic sparse Jacobian against scipy's finite differences over the same
sparsity (``jac_sparsity``), on a drifted ring of keyframes closed by one loop edge (what ``mosaic.loop_span``
keyframes cost when a loop is found), both models. Prints a markdown table; same answer is checked.

Usage: .venv/bin/python bench/graph_solve.py [--nodes 16,65,200]
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from stages.geometry import frame_corners  # noqa: E402
from stages.mosaic import loops  # noqa: E402
from stages.mosaic.graph import Edge, PoseGraph  # noqa: E402

SHAPE = (240, 320)


def similarity(dx: float, dy: float, deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, -s, dx], [s, c, dy], [0, 0, 1.0]])


def drifted_ring(n: int, model: str, seed: int) -> tuple[PoseGraph, list[np.ndarray]]:
    """``n`` keyframes round a circle, chained with a small bias each (the chain drifts), one loop edge."""
    rng = np.random.default_rng(seed)
    truth = [similarity(40 * n / (2 * np.pi) * np.sin(a), 40 * n / (2 * np.pi) * (1 - np.cos(a)), np.degrees(a))
             for a in 2 * np.pi * np.arange(n) / n]
    truth = [np.linalg.inv(truth[0]) @ H for H in truth]
    drift = similarity(0.8, -0.5, 0.05 if model == "homography" else 0.0)
    placed = [np.linalg.matrix_power(drift, k) @ H for k, H in enumerate(truth)]
    g = PoseGraph(np.eye(3), SHAPE, model)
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


def timed(n: int, model: str, analytic: bool) -> tuple[float, int, float]:
    """(seconds, evaluations, worst corner error in px) of one solve of the whole ring."""
    g, truth = drifted_ring(n, model, seed=1)
    act = np.arange(1, n)
    ids = list(range(len(g.edges)))
    residuals, jacobian, _ = g.problem(act, ids)
    x0 = np.zeros(g.dof * len(act))
    opts = dict(method="trf", tr_solver="lsmr", max_nfev=30, x_scale=1.0, xtol=1e-10, ftol=1e-10)
    t = time.perf_counter()
    if analytic:
        res = least_squares(residuals, x0, jac=jacobian, **opts)
    else:
        res = least_squares(residuals, x0, jac_sparsity=(jacobian(x0) != 0).astype(float), **opts)
    dt = time.perf_counter() - t
    H0 = np.stack([g.H[k] for k in act])
    new = g._posed(act, res.x, H0, g._centres(act))
    c = np.column_stack([frame_corners(SHAPE), np.ones(4)])
    err = 0.0
    for k, H in zip(act, new):
        a, b = c @ H.T, c @ truth[k].T
        err = max(err, float(np.linalg.norm(a[:, :2] / a[:, 2:] - b[:, :2] / b[:, 2:], axis=1).max()))
    return dt, int(res.nfev + (res.njev or 0) * 0), err


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nodes", default="16,65,200")
    a = ap.parse_args()
    print("| model | keyframes | finite differences s | analytic s | speed-up | worst corner error px (fd / analytic) |")
    print("|---|---|---|---|---|---|")
    for model in ("homography", "level"):
        for n in map(int, a.nodes.split(",")):
            fd, _, e_fd = timed(n, model, analytic=False)
            an, _, e_an = timed(n, model, analytic=True)
            print(f"| {model} | {n} | {fd:.3f} | {an:.3f} | {fd / an:.1f}x | {e_fd:.2f} / {e_an:.2f} |", flush=True)


if __name__ == "__main__":
    main()
