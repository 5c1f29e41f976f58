"""A keyframe pose graph for the mosaic, optimised incrementally: sparse non-linear least squares over a
window of recent keyframes plus whatever a new loop edge spans, the rest held fixed.

Nodes are keyframe placements (keyframe pixels -> frame-0 pixels). Edges are point correspondences between
two keyframes (from their registration, or keypoint matches that a homography confirmed), each with the
error expected of its points (block registration is several times more precise than keypoints, and the
chain's perspective terms are so weakly held that an edge weighted beyond its precision bends the whole
map); an edge asks that both placements put its points at the same canvas position. The unknown per
keyframe is a correction of its placement: a homography (8 parameters, in the keyframe's own normalised
pixels), or with the gyro (``level``) a scale and translation in the level canvas, so the rotation stays
the gyro's; without it a weak prior (``warp_sigma``) keeps each correction close to a similarity, since
the chain cannot tell a slow projective bend of the whole map from a small residual.

That bend is what a flapping flight without the gyro drifts by: each keyframe edge's perspective terms are
off by ~1e-5 per pixel (0.1-0.4 px at the corners; frames blurred differently by the wing beat), the error
integrates twice along the flight (scale, then position), and 300 frames end 8-16 px off while the edges
and the frames placed on their keyframes stay within 0.1-0.5 px. When the camera's intrinsics ``K`` are
known, the placements must also be calibrated views of one plane: for frame-0 placement T and the plane's
tilt R0 in frame 0, T^-1 K R0 = K [r1 r2 t] with r1, r2 orthonormal (Zhang 2000, "A flexible new technique
for camera calibration"; Triggs 1998, "Autocalibration from planar scenes"). Two residuals per frame, over
every keyframe and every frame placed on one (``add_view``), in units of ``metric_sigma``: the cosine
between the columns and the relative difference of their lengths; the tilt (2 parameters) is solved with
the nodes. Each solve minimises the squared residuals (canvas pixels over each edge's sigma) by damped
Gauss-Newton steps, Levenberg 1944 ("A method for the solution of certain non-linear problems in least
squares") with Marquardt's 1963 scaling ("An algorithm for least-squares estimation of nonlinear
parameters"): each step solves (J^T J + lambda diag(J^T J)) delta = -J^T r directly, a sparse LU of the
block-banded normal equations (a keyframe's block touches its neighbours' and a loop's), lambda divided by
10 after a step that lowers the cost and multiplied by 10 after one that does not. The Jacobian is sparse
and analytic but for the metric rows' central differences; no threads (SuperLU runs on the caller's), no
randomness; the problem is nearly linear, so a solve takes a handful of steps. Robustness is by rejection
rather than an M-estimator: a loop closed after a long drift is rightly many of its own sigmas off, and a
Huber or Cauchy loss would discount exactly the edges that matter. After a solve, the loop edge whose median
residual is worst, if beyond ``reject`` sigmas, is dropped and the solve repeated, so one wrong edge cannot
keep the map bent.

After the graph formulation of Lu & Milios 1997 ("Globally consistent range scan alignment for environment
mapping"), solved incrementally over the affected part only as in Kaess et al. 2012 ("iSAM2: incremental
smoothing and mapping using the Bayes tree"). Pure: numpy/scipy in and out.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy.sparse import coo_matrix, csr_matrix, diags
from scipy.sparse.linalg import splu

from stages.geometry import denominators, frame_corners, in_front, local_scale


@dataclass
class Edge:
    i: int
    j: int
    p_i: np.ndarray     # Nx2, keyframe i pixels
    p_j: np.ndarray     # Nx2, keyframe j pixels: the same ground points
    kind: str           # "next" (consecutive registration) or "loop" (keypoints confirmed by a homography)
    sigma: float        # expected error of a point (keyframe pixels): its residual's unit


@dataclass
class SolveReport:
    moved: dict[int, float]     # node -> largest corner shift in canvas pixels
    rejected: int               # edges dropped for a large residual
    evaluations: int


def _apply(H: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Points ``p`` (N x 2) through homographies ``H`` (N x 3 x 3 or 3 x 3)."""
    q = np.concatenate([p, np.ones((len(p), 1))], axis=1)
    r = np.einsum("...ij,...j->...i", H, q)
    return r[:, :2] / r[:, 2:]


def levenberg_marquardt(residuals: Callable[[np.ndarray], np.ndarray], jacobian: Callable[[np.ndarray], csr_matrix],
                        x0: np.ndarray, max_evaluations: int = 30, xtol: float = 1e-8, lam: float = 1e-4
                        ) -> tuple[np.ndarray, np.ndarray, int]:
    """Minimise |residuals(x)|^2 from ``x0`` (Levenberg 1944, Marquardt 1963): per step the damped normal
    equations (J^T J + lam D) delta = -J^T r, D the diagonal of J^T J (floored, so a parameter that no row
    sees stays where it is), solved by a sparse LU; a step is taken if it lowers the cost (then lam / 10),
    else lam * 10 and the step is solved again. Stops when a step would move no parameter by more than
    ``xtol`` (the graph's parameters are in frame half widths: 1e-8 is ~1e-6 px), or after ``max_evaluations``
    residual evaluations. Returns x, its residuals and the evaluations."""
    x = np.asarray(x0, float).copy()
    r = residuals(x)
    cost, evaluations = float(r @ r), 1
    while evaluations < max_evaluations:
        J = jacobian(x)
        A = (J.T @ J).tocsc()
        g = J.T @ r
        D = A.diagonal()
        D = np.maximum(D, 1e-12 * max(float(D.max()), 1.0))
        while evaluations < max_evaluations:
            delta = splu((A + diags(lam * D)).tocsc(), permc_spec="MMD_AT_PLUS_A").solve(-g)
            if np.abs(delta).max() <= xtol:
                return x, r, evaluations
            trial = x + delta
            r_new = residuals(trial)
            evaluations += 1
            new = float(r_new @ r_new)
            if np.isfinite(new) and new < cost:
                x, r, cost, lam = trial, r_new, new, max(lam / 10, 1e-12)
                break
            lam *= 10
    return x, r, evaluations


def _corners(H: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Points ``c`` (k x 2) through each of homographies ``H`` (m x 3 x 3): m x k x 2."""
    r = np.einsum("mij,kj->mki", H, np.column_stack([c, np.ones(len(c))]))
    return r[..., :2] / r[..., 2:]


def _medians(values: np.ndarray, group: np.ndarray, n: int) -> list[float]:
    """The median of ``values`` in each of groups 0..n-1 (``group``: each value's; nan for an empty group)."""
    order = np.lexsort((values, group))
    v = np.append(values[order], np.nan)
    start = np.searchsorted(group[order], np.arange(n))
    count = np.bincount(group, minlength=n)
    lo, hi = np.where(count > 0, start + (count - 1) // 2, len(values)), start + count // 2
    return ((v[lo] + v[np.where(count > 0, hi, len(values))]) / 2).tolist()


def _rotation(tilt: np.ndarray) -> np.ndarray:
    """The rotation of rotation vector (tilt x, tilt y, 0) (Rodrigues' formula)."""
    w = np.array([tilt[0], tilt[1], 0.0])
    a = float(np.linalg.norm(w))
    if a < 1e-12:
        return np.eye(3)
    k = w / a
    X = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(a) * X + (1 - np.cos(a)) * X @ X


class PoseGraph:
    """Keyframe placements and the edges between them; ``S`` maps frame-0 pixels to canvas pixels (the
    residuals are measured there), ``shape`` is the frames' size, ``model`` ``homography`` or ``level``."""

    def __init__(self, S: np.ndarray, shape: tuple[int, int], model: str, reject: float = 8.0,
                 warp_sigma: float = 1e-2, K: np.ndarray | None = None, metric_sigma: float = 5e-4) -> None:
        self.S = S
        self.Sinv = np.linalg.inv(S)
        self.shape = shape
        self.model = model
        self.reject = reject    # a loop edge whose median residual stays beyond this many sigmas is dropped
        self.warp_sigma = warp_sigma  # homography model: the prior's sigma on a correction's non-similar part
        # homography model with the camera's intrinsics K: each placement must be a calibrated view of one
        # plane (``metric``), whose tilt in frame 0 (a rotation vector, x and y) is solved with the nodes
        self.K = K if model == "homography" else None
        self.Kinv = None if K is None else np.linalg.inv(K)
        self.metric_sigma = metric_sigma  # its residuals' unit (shear; relative difference of the axes' scales)
        self.tilt = np.zeros(2)
        self.views: dict[int, list[np.ndarray]] = {}  # node -> its frames' placements relative to it (metric rows)
        self.H: list[np.ndarray] = []
        self.edges: list[Edge] = []
        self.by_node: dict[int, list[int]] = {}
        h, w = shape
        u = w / 2.0
        self.N = np.array([[1 / u, 0, -w / 2 / u], [0, 1 / u, -h / 2 / u], [0, 0, 1.0]])
        self.Ninv = np.linalg.inv(self.N)
        self.unit = u * float(np.sqrt(abs(np.linalg.det(S[:2, :2]))))  # a frame's half width, canvas pixels

    @property
    def dof(self) -> int:
        return 3 if self.model == "level" else 8

    def add_node(self, H: np.ndarray) -> int:
        self.H.append(H / H[2, 2])
        self.by_node[len(self.H) - 1] = []
        return len(self.H) - 1

    def add_view(self, k: int, M: np.ndarray) -> None:
        """A frame placed on keyframe ``k`` by ``M`` (its pixels -> k's pixels): with ``K``, its view of the plane
        must be calibrated too, which measures the plane's tilt from every frame, not only the keyframes."""
        self.views.setdefault(k, []).append(M / M[2, 2])

    def add_edge(self, edge: Edge) -> None:
        self.edges.append(edge)
        self.by_node[edge.i].append(len(self.edges) - 1)
        self.by_node[edge.j].append(len(self.edges) - 1)

    def canvas(self, k: int) -> np.ndarray:
        return self.S @ self.H[k]

    def _posed(self, active: np.ndarray, x: np.ndarray, H0: np.ndarray, centres: np.ndarray) -> np.ndarray:
        """Placements of the ``active`` nodes (frame-0 pixels) for corrections ``x``."""
        n = len(active)
        v = x[:n * self.dof].reshape(n, self.dof)
        C = np.zeros((n, 3, 3))
        if self.model == "level":  # scale about the keyframe's canvas centre, then shift (canvas pixels)
            s = 1.0 + v[:, 0]
            t = v[:, 1:] * self.unit
            C[:, 0, 0] = C[:, 1, 1] = s
            C[:, :2, 2] = centres * (1 - s)[:, None] + t
            C[:, 2, 2] = 1.0
            return self.Sinv @ C @ self.S @ H0
        C[:, 0, :] = v[:, 0:3]
        C[:, 1, :] = v[:, 3:6]
        C[:, 2, :2] = v[:, 6:8]
        C += np.eye(3)
        return H0 @ self.Ninv @ C @ self.N

    def solve(self, active: list[int], max_nfev: int = 30) -> SolveReport:
        """Re-solve the placements of the ``active`` nodes (node 0 never moves) against every edge touching
        them, the other nodes held where they are; updates ``H`` and reports who moved how far."""
        act = np.array(sorted(k for k in set(active) if k != 0), int)
        if not len(act):
            return SolveReport({}, 0, 0)
        rejected, evaluations = 0, 0
        while True:
            ids = sorted({e for k in act for e in self.by_node[k]})
            if not ids:
                return SolveReport({}, rejected, evaluations)
            x, nfev, per_edge = self._solve_once(act, ids, max_nfev)
            evaluations += nfev
            bad = [e for e, r in zip(ids, per_edge) if r > self.reject and self.edges[e].kind == "loop"]
            if not bad:
                break
            worst = max(bad, key=lambda e: (per_edge[ids.index(e)], e))  # one at a time: the worst first
            self._drop(worst)
            rejected += 1
        H0 = np.stack([self.H[k] for k in act])
        new = self._posed(act, x, H0, self._centres(act))
        if self.K is not None:
            self.tilt = x[self.dof * len(act):].copy()
        new = new / new[:, 2:, 2:]
        c = frame_corners(self.shape)
        shift = np.linalg.norm(_corners(self.S @ new, c) - _corners(self.S @ H0, c), axis=2).max(axis=1)
        for k, H in zip(act.tolist(), new):
            self.H[k] = H
        return SolveReport(dict(zip(act.tolist(), shift.tolist())), rejected, evaluations)

    def _metric(self, T: np.ndarray, tilt: np.ndarray) -> np.ndarray:
        """Per placement ``T`` (m x 3 x 3, frame pixels -> frame-0 pixels): how far the view it implies of the
        plane, tilted by ``tilt`` in frame 0, is from a calibrated camera's (the first two columns of
        K^-1 T^-1 K R0 orthogonal and of one length), in units of ``metric_sigma`` (m x 2)."""
        assert self.K is not None and self.Kinv is not None
        R0 = _rotation(tilt)
        Q = self.Kinv @ np.linalg.inv(T) @ (self.K @ R0)
        q1, q2 = Q[:, :, 0], Q[:, :, 1]
        n1, n2 = np.linalg.norm(q1, axis=1), np.linalg.norm(q2, axis=1)
        return np.column_stack([np.sum(q1 * q2, axis=1) / (n1 * n2), 2 * (n1 - n2) / (n1 + n2)]) / self.metric_sigma

    def _centres(self, act: np.ndarray) -> np.ndarray:
        h, w = self.shape
        return _corners(self.S @ np.stack([self.H[k] for k in act]), np.array([[w / 2, h / 2]]))[:, 0]

    def _drop(self, e: int) -> None:
        edge = self.edges[e]
        self.by_node[edge.i].remove(e)
        self.by_node[edge.j].remove(e)

    def _solve_once(self, act: np.ndarray, ids: list[int], max_nfev: int) -> tuple[np.ndarray, int, list[float]]:
        residuals, jacobian, owner = self.problem(act, ids)
        x0 = np.zeros(self.dof * len(act))
        if self.K is not None:
            x0 = np.concatenate([x0, self.tilt])
        x, fun, evaluations = self._minimise(residuals, jacobian, x0, max_nfev)
        r = np.linalg.norm(fun[:2 * len(owner)].reshape(-1, 2), axis=1)
        return x, evaluations, _medians(r, owner, len(ids))

    def _minimise(self, residuals: Callable[[np.ndarray], np.ndarray], jacobian: Callable[[np.ndarray], csr_matrix],
                  x0: np.ndarray, max_nfev: int) -> tuple[np.ndarray, np.ndarray, int]:
        """The solver of one solve: x, its residuals and the evaluations it took."""
        return levenberg_marquardt(residuals, jacobian, x0, max_nfev)

    def _magnification(self, nodes: np.ndarray, p: np.ndarray) -> np.ndarray:
        """Canvas pixels per frame pixel at points ``p`` of keyframes ``nodes`` where they are placed (the
        square root of the area change there); infinite for a point beyond the frame's horizon in the canvas
        (its denominator's sign not that of the frame's bottom middle, its nearest ground)."""
        keys, at = np.unique(nodes, return_inverse=True)
        Hc = np.stack([in_front(self.S @ self.H[k], self.shape) for k in keys])[at]
        return np.where(denominators(Hc, p) > 0, local_scale(Hc, p), np.inf)

    def problem(self, act: np.ndarray, ids: list[int]) -> tuple[Callable[[np.ndarray], np.ndarray],
                                                                  Callable[[np.ndarray], csr_matrix], np.ndarray]:
        """The least-squares problem of moving nodes ``act`` against edges ``ids``: residuals(x), their
        Jacobian(x) (sparse, analytic) and each point's edge (an index into ``ids``)."""
        index = np.full(len(self.H), -1)  # node -> its place in ``act`` (-1: held)
        index[act] = np.arange(len(act))
        edges = [self.edges[e] for e in ids]
        count = np.array([len(e.p_i) for e in edges])
        pi = np.vstack([e.p_i for e in edges])
        pj = np.vstack([e.p_j for e in edges])
        ei = np.repeat([e.i for e in edges], count)
        ej = np.repeat([e.j for e in edges], count)
        owner = np.repeat(np.arange(len(ids)), count)
        scale = self.unit / (self.shape[1] / 2.0)  # canvas pixels per keyframe pixel
        weight = np.repeat([1.0 / (e.sigma * scale) for e in edges], count)[:, None]
        if self.model == "level":  # the level canvas magnifies an oblique frame's far ground: count frame pixels
            weight *= scale / np.maximum(self._magnification(ei, pi), self._magnification(ej, pj))[:, None]
        nodes = np.unique(np.concatenate([ei, ej, act]))
        si, sj = np.searchsorted(nodes, ei), np.searchsorted(nodes, ej)
        moving = np.searchsorted(nodes, act)
        H0, centres = np.stack([self.H[k] for k in act]), self._centres(act)
        d = self.dof

        nv = d * len(act)
        metric = self.K is not None
        base = np.stack([self.S @ self.H[k] for k in nodes])
        held = np.stack([self.H[k] for k in nodes])  # frame-0 placements of the nodes the metric rows hold
        views = [np.stack([np.eye(3)] + self.views.get(int(k), [])) for k in nodes] if metric else []
        n_metric = sum(len(v) for v in views)
        view_row = np.cumsum([0] + [len(v) for v in views])  # each node's first metric row pair

        def placements(x: np.ndarray) -> np.ndarray:
            T = held.copy()
            T[moving] = self._posed(act, x, H0, centres)
            return T

        def residuals(x: np.ndarray) -> np.ndarray:
            Hc = base.copy()
            posed = self._posed(act, x, H0, centres)
            Hc[moving] = self.S @ posed
            r = ((_apply(Hc[si], pi) - _apply(Hc[sj], pj)) * weight).ravel()
            if self.model == "level":
                return r
            v = x[:nv].reshape(len(act), d)  # what no similarity does: shear, aspect and perspective, held small
            prior = np.column_stack([v[:, 0] - v[:, 4], v[:, 1] + v[:, 3], v[:, 6:8] * 10.0]) / self.warp_sigma
            out = [r, prior.ravel()]
            if metric:
                T = held.copy()
                T[moving] = posed
                out.append(self._metric(np.concatenate([T[m] @ w for m, w in enumerate(views)]), x[nv:]).ravel())
            return np.concatenate(out)

        # per side of the edges (i: +, j: -), the points whose node moves, and that node's parameter columns
        sides = []
        for which, pts, sign in ((ei, pi, 1.0), (ej, pj, -1.0)):
            r = np.nonzero(index[which] >= 0)[0]
            n = index[which[r]]
            q = np.concatenate([pts[r], np.ones((len(r), 1))], axis=1)
            if self.model == "level":  # the point in the level canvas before the correction
                q = np.einsum("nij,nj->ni", self.S @ H0[n], q)
                q = q[:, :2] / q[:, 2:]
            else:  # the point in its keyframe's normalised pixels, and what maps the corrected one to the canvas
                q = q @ self.N.T
            sides.append((r, n, q, sign * weight[r, 0]))
        A = self.S @ H0 @ self.Ninv  # per moving node: what maps its corrected normalised pixels to the canvas
        n_rows = 2 * len(pi) + (0 if self.model == "level" else 4 * len(act)) + 2 * n_metric
        n_cols = nv + (2 if metric else 0)
        prior_J = None
        if self.model != "level":  # the prior rows: 4 per active node, constant derivatives
            row, col = np.array([0, 0, 1, 1, 2, 3]), np.array([0, 4, 1, 3, 6, 7])  # a node's entries
            at = np.arange(len(act))[:, None]
            prior_J = ((2 * len(pi) + 4 * at + row).ravel(), (d * at + col).ravel(),
                       np.tile(np.array([1.0, -1.0, 1.0, 1.0, 10.0, 10.0]) / self.warp_sigma, len(act)))

        structure: list[np.ndarray] = []  # the Jacobian's CSR indices and its entries' order in them (fixed)

        def jacobian(x: np.ndarray) -> csr_matrix:
            v = x[:nv].reshape(len(act), d)
            rows, cols, vals = [], [], []
            if self.model != "level":
                C = np.zeros((len(act), 3, 3))
                C[:, 0, :], C[:, 1, :], C[:, 2, :2] = v[:, 0:3], v[:, 3:6], v[:, 6:8]
                AC = A @ (C + np.eye(3))
            for r, n, q, w in sides:
                J = np.zeros((len(r), 2, d))
                if self.model == "level":  # canvas = s (q - centre) + centre + t: linear in the parameters
                    J[:, :, 0] = q - centres[n]
                    J[:, 0, 1] = J[:, 1, 2] = self.unit
                else:  # canvas = proj(A (I + V) q): the projection's derivative, through A, times dV q
                    y = np.einsum("nij,nj->ni", AC[n], q)
                    An = A[n]  # the projection's derivative (rows 1/y2, 0, -y0/y2^2 and 0, 1/y2, -y1/y2^2) times A
                    PA = (An[:, :2, :] - (y[:, :2] / y[:, 2:])[:, :, None] * An[:, 2:3, :]) / y[:, 2, None, None]
                    J[:, :, 0:3] = PA[:, :, 0:1] * q[:, None, :]
                    J[:, :, 3:6] = PA[:, :, 1:2] * q[:, None, :]
                    J[:, :, 6:8] = PA[:, :, 2:3] * q[:, None, :2]
                rows.append(np.broadcast_to((2 * r)[:, None, None] + np.arange(2)[None, :, None], J.shape).ravel())
                cols.append(np.broadcast_to((n * d)[:, None, None] + np.arange(d)[None, None, :], J.shape).ravel())
                vals.append((J * w[:, None, None]).ravel())
            if prior_J is not None:
                rows.append(prior_J[0]), cols.append(prior_J[1]), vals.append(prior_J[2])
            if metric:  # central differences: 2 rows per node, of its own 8 parameters and the shared tilt
                first = 2 * len(pi) + 4 * len(act)
                T, tilt, eps = placements(x), x[nv:], 1e-6
                steps = np.concatenate([np.eye(d), -np.eye(d)]) * eps  # +eps then -eps on each parameter
                for n, m in enumerate(moving.tolist()):
                    r0 = first + 2 * view_row[m] + np.arange(2 * len(views[m]))
                    P = self._posed(np.repeat(act[n], 2 * d), (v[n] + steps).ravel(), np.repeat(H0[n:n + 1], 2 * d, 0),
                                    np.repeat(centres[n:n + 1], 2 * d, 0))
                    r = self._metric((P[:, None] @ views[m][None]).reshape(-1, 3, 3), tilt).reshape(2, d, -1)
                    g = (r[0] - r[1]) / (2 * eps)  # d x (2 per view)
                    rows.append(np.tile(r0, d)), cols.append(np.repeat(n * d + np.arange(d), len(r0)))
                    vals.append(g.ravel())
                every = np.concatenate([T[m] @ w for m, w in enumerate(views)])
                for c in range(2):
                    dt = np.zeros(2)
                    dt[c] = eps
                    g = ((self._metric(every, tilt + dt) - self._metric(every, tilt - dt)) / (2 * eps)).ravel()
                    rows.append(first + np.arange(2 * n_metric)), cols.append(np.full(2 * n_metric, nv + c))
                    vals.append(g)
            values = np.concatenate(vals)
            if not structure:  # no entry repeats a (row, column): the first call's order holds for every call
                order = coo_matrix((np.arange(1.0, len(values) + 1), (np.concatenate(rows), np.concatenate(cols))),
                                   shape=(n_rows, n_cols)).tocsr()
                assert order.nnz == len(values)
                structure.extend([order.data.astype(int) - 1, order.indices, order.indptr])
            return csr_matrix((values[structure[0]], structure[1], structure[2]), shape=(n_rows, n_cols))

        return residuals, jacobian, owner
