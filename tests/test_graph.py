"""The keyframe pose graph on known geometry: a loop edge pulls a drifted chain back, a wrong loop edge is
dropped instead of bending the map, the gyro's model keeps rotations, and edges come from real pixels."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.optimize import least_squares

from stages.capture.simulate import Flight, FlightConfig
from stages.geometry import frame_corners, intrinsics
from stages.mosaic import loops
from stages.mosaic.graph import Edge, PoseGraph


def shifted(dx: float, dy: float, deg: float = 0.0) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, -s, dx], [s, c, dy], [0, 0, 1.0]])


def apply(H: np.ndarray, p: np.ndarray) -> np.ndarray:
    q = np.column_stack([p, np.ones(len(p))]) @ H.T
    return q[:, :2] / q[:, 2:]


SHAPE = (240, 320)


def ring(n: int = 16, radius: float = 300.0) -> list[np.ndarray]:
    """Keyframes on a circle (each turned with the path): the last one overlaps the first, a closed loop."""
    out = []
    for k in range(n):
        a = 2 * np.pi * k / n
        out.append(shifted(radius * np.sin(a), radius * (1 - np.cos(a)), np.degrees(a)))
    return [np.linalg.inv(out[0]) @ H for H in out]


def edge(truth: list[np.ndarray], i: int, j: int, kind: str, sigma: float, rng, error: np.ndarray | None = None):
    """Points of frame j and where they are in frame i (``error``: a wrong relation, i <- j pixels)."""
    M = np.linalg.inv(truth[i]) @ truth[j]
    if error is not None:
        M = error @ M
    pts = loops.relation_points(M, SHAPE)
    assert pts is not None
    return Edge(i, j, pts[0] + rng.normal(0, sigma, pts[0].shape), pts[1], kind, sigma)


def worst_corner_error(g: PoseGraph, truth: list[np.ndarray]) -> float:
    c = frame_corners(SHAPE)
    return max(float(np.linalg.norm(apply(H, c) - apply(T, c), axis=1).max()) for H, T in zip(g.H, truth))


def crossing_error(g: PoseGraph, truth: list[np.ndarray]) -> float:
    """How far the last keyframe is from where the first one says it is (corners, pixels)."""
    c = frame_corners(SHAPE)
    a, b = np.linalg.inv(g.H[0]) @ g.H[-1], np.linalg.inv(truth[0]) @ truth[-1]
    return float(np.linalg.norm(apply(a, c) - apply(b, c), axis=1).max())


def drifted_chain(model: str, rng, truth: list[np.ndarray]) -> PoseGraph:
    """The ``truth`` keyframes as a chain that drifts, each registration a little off, and its edges."""
    drift = shifted(0.8, -0.5, 0.05 if model == "homography" else 0.0)
    placed = [np.linalg.matrix_power(drift, k) @ H for k, H in enumerate(truth)]  # the chain drifts away
    g = PoseGraph(np.eye(3), SHAPE, model)
    for H in placed:
        g.add_node(H)
    for k in range(1, len(truth)):
        g.add_edge(edge(placed, k - 1, k, "next", 0.1, rng))  # what the chain measured: consistent with it
    return g


@pytest.mark.parametrize("model", ["homography", "level"])
def test_a_loop_edge_pulls_a_drifted_chain_back_onto_the_truth(model):
    rng = np.random.default_rng(1)
    truth = ring()
    n = len(truth)
    g = drifted_chain(model, rng, truth)
    before, gap_before = worst_corner_error(g, truth), crossing_error(g, truth)
    g.add_edge(edge(truth, 0, n - 1, "loop", 0.1, rng))      # the revisit sees the truth
    report = g.solve(list(range(n)))
    after, gap_after = worst_corner_error(g, truth), crossing_error(g, truth)
    assert gap_before > 8 and gap_after < 1.5, (gap_before, gap_after)  # the two ends of the loop agree
    assert after < 0.6 * before, (before, after)                        # and the map as a whole is nearer
    assert np.allclose(g.H[0], truth[0])                        # the first keyframe holds the map
    assert report.rejected == 0 and max(report.moved.values()) > 5


@pytest.mark.parametrize("model", ["homography", "level"])
def test_a_solve_reaches_the_least_squares_optimum_in_a_few_steps(model):
    """The graph's Levenberg-Marquardt ends where MINPACK's (scipy's ``lm``, dense, run to tight tolerances on
    the same residuals) ends, within a thousandth of a pixel at every corner, and in a handful of evaluations."""
    rng = np.random.default_rng(4)
    truth = ring(16)
    n = len(truth)
    g = drifted_chain(model, rng, truth)
    g.add_edge(edge(truth, 0, n - 1, "loop", 0.1, rng))
    act = np.arange(1, n)
    residuals, jacobian, _ = g.problem(act, list(range(len(g.edges))))
    optimum = least_squares(residuals, np.zeros(g.dof * len(act)), jac=lambda x: jacobian(x).toarray(),
                            method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    H0 = np.stack([g.H[k] for k in act])
    best = g._posed(act, optimum.x, H0, g._centres(act))
    report = g.solve(list(range(n)))
    assert report.evaluations <= 8, report.evaluations
    c = frame_corners(SHAPE)
    gap = max(float(np.linalg.norm(apply(g.H[k], c) - apply(H / H[2, 2], c), axis=1).max()) for k, H in zip(act, best))
    assert gap < 1e-3, gap


@pytest.mark.parametrize("model", ["homography", "level", "plane"])
def test_the_analytic_jacobian_is_the_residuals_derivative(model):
    rng = np.random.default_rng(3)
    truth = ring(8)
    S = np.array([[0.9, 0.05, 30.0], [-0.04, 1.1, -12.0], [1e-4, -2e-4, 1.0]])  # a level view's rectifier
    plane = model == "plane"  # the homography model held to calibrated views of a plane
    g = PoseGraph(S, SHAPE, "homography" if plane else model, K=intrinsics(277.0, SHAPE) if plane else None)
    for k, H in enumerate(truth):
        g.add_node(H)
        if plane:
            g.add_view(k, shifted(5.0, -3.0, 1.0))
    for k in range(1, len(truth)):
        g.add_edge(edge(truth, k - 1, k, "next", 0.1, rng))
    g.add_edge(edge(truth, 0, len(truth) - 1, "loop", 0.1, rng))
    act = np.arange(1, len(truth))
    residuals, jacobian, _ = g.problem(act, list(range(len(g.edges))))
    x = rng.normal(0, 1e-3, g.dof * len(act) + (2 if plane else 0))
    J = jacobian(x).toarray()
    step = 1e-7
    numeric = np.column_stack([(residuals(x + step * e) - residuals(x - step * e)) / (2 * step)
                               for e in np.eye(len(x))])
    assert np.abs(J - numeric).max() < 1e-4 * max(1.0, np.abs(numeric).max())


def test_with_the_intrinsics_the_views_of_a_flight_are_a_fixed_point_and_give_the_ground_plane_tilt():
    """A simulated flight's exact placements are calibrated views of its ground: held to them (mosaic.focal_px)
    the graph keeps them where they are and finds frame 0's tilt to the ground from the views alone."""
    flight = Flight(FlightConfig(frames=120, seed=2))
    G0 = np.linalg.inv(flight.frame_to_map(0))
    truth = [G0 @ flight.frame_to_map(s) for s in range(120)]
    keys = [truth[s] for s in range(0, 120, 20)]
    g = PoseGraph(np.eye(3), SHAPE, "homography", K=flight.K)
    for k, s0 in enumerate(range(0, 120, 20)):
        g.add_node(truth[s0])
        for s in range(s0 + 5, s0 + 20, 5):
            g.add_view(k, np.linalg.inv(truth[s0]) @ truth[s])
        if k:  # exact points: only the plane's residuals could move anything
            g.add_edge(Edge(k - 1, k, *loops.relation_points(np.linalg.inv(keys[k - 1]) @ keys[k], SHAPE), "next", 0.1))
    g.solve(list(range(len(g.H))))
    assert worst_corner_error(g, keys) < 0.05
    normal = flight.pose(0.0)[1] @ np.array([0, 0, 1.0])  # the ground's normal in frame 0's camera
    c, s = np.cos(np.linalg.norm(g.tilt)), np.sin(np.linalg.norm(g.tilt))
    axis = np.array([*g.tilt, 0.0]) / np.linalg.norm(g.tilt)
    solved = c * np.array([0, 0, 1.0]) + s * np.cross(axis, [0, 0, 1.0])  # R(tilt) e3
    assert np.degrees(np.arccos(np.clip(solved @ normal, -1, 1))) < 0.05, (solved, normal)


def test_one_wrong_loop_edge_is_dropped_not_allowed_to_bend_the_map():
    rng = np.random.default_rng(2)
    truth = ring()
    n = len(truth)
    g = PoseGraph(np.eye(3), SHAPE, "homography")
    for H in truth:
        g.add_node(H)
    for k in range(1, n):
        g.add_edge(edge(truth, k - 1, k, "next", 0.1, rng))
    g.add_edge(edge(truth, 0, n - 1, "loop", 0.1, rng))
    g.add_edge(edge(truth, 0, n - 1, "loop", 0.1, rng, error=shifted(14.0, -9.0, 1.0)))  # a confident mismatch
    report = g.solve(list(range(n)))
    assert report.rejected == 1
    assert worst_corner_error(g, truth) < 1.0


def test_the_level_model_moves_keyframes_by_scale_and_shift_only():
    g = PoseGraph(np.eye(3), SHAPE, "level")
    truth = [shifted(0, 0), shifted(80, 10), shifted(160, 0)]
    start = [truth[0], shifted(4, 3) @ truth[1], truth[2]]
    for H in start:
        g.add_node(H)
    rng = np.random.default_rng(3)
    for i, j in ((0, 1), (1, 2), (0, 2)):
        g.add_edge(edge(truth, i, j, "next" if j == i + 1 else "loop", 0.05, rng))
    g.solve([1, 2])
    for H in g.H:
        a = H[:2, :2] / H[2, 2]
        assert abs(a[0, 1]) < 1e-9 and abs(a[1, 0]) < 1e-9 and abs(a[0, 0] - a[1, 1]) < 1e-9  # no rotation
    assert worst_corner_error(g, truth) < 0.3


def test_keyframes_of_two_passes_over_the_same_ground_share_points_of_the_same_ground():
    """Two simulated frames a lap apart (the racetrack's 200 frames: the same place, the same wing-beat
    phase): their keypoints, kept without the pixels, give points that the true relation confirms."""
    flight = Flight(FlightConfig(frames=205, seed=1, legs="300/180/300/180", turn_rate_deg=90.0))
    frames = {f.seq: f for f in flight.frames() if f.seq in (3, 203)}
    grey = {s: cv2.cvtColor(f.image, cv2.COLOR_BGR2GRAY) for s, f in frames.items()}
    kp = {s: loops.describe(g) for s, g in grey.items()}
    assert all(len(k[0]) > 200 and k[1].dtype == np.uint8 for k in kp.values())
    truth = np.linalg.inv(frames[3].H) @ frames[203].H  # 203 pixels -> 3 pixels
    found = loops.shared_points(kp[3], kp[203], shifted(12, -8) @ truth, 320)  # a prediction 14 px off
    assert found is not None
    p_i, p_j, M = found
    err = np.linalg.norm(apply(truth, p_j) - p_i, axis=1)
    assert len(p_i) >= 15 and np.median(err) < 0.5, np.median(err)
    assert loops.shared_points(kp[3], kp[203], shifted(60, 0) @ truth, 320) is None  # not where the map says


def test_candidates_are_the_overlapping_keyframes_most_overlapping_first():
    A = [shifted(0, 0), shifted(200, 0), shifted(400, 0), shifted(0, 200), shifted(40, 10)]
    assert loops.candidates(A, 4, SHAPE, 0.1, 6) == [0, 1, 3]
    assert loops.candidates(A, 4, SHAPE, 0.1, 1) == [0]
