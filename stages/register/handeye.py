"""The gyro's mounting, convention and clock offset, estimated from the images: the camera's rotation between
frames, read off their registrations, against the gyro's rotation between the same instants. This is the
rotation part of hand-eye calibration, ``A_i = X B_i X^T`` (Park & Martin 1994, "Robot sensor calibration:
solving AX = XB on the Euclidean group"), solved on the rotation vectors, ``log A_i = X log B_i``, by the
SVD fit of Kabsch (1976) / Horn (1987); the convention and the time offset are the ones whose fit leaves the
smallest residual, and a fit within ``snap_deg`` of one of the 24 axis-aligned rotations is taken as that
mounting (IMUs are mounted square to the airframe).

Pure: numpy in, numpy out."""
from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from stages.geometry import intrinsics
from stages.register.core import rotation_quaternion

Convention = Literal["world_to_body", "body_to_world"]


@dataclass(frozen=True)
class Mounting:
    """``imu_to_camera`` takes IMU axes to camera axes (camera = M imu); ``offset_ms`` is what to add to the
    gyro log's times to put them on the frames' clock (``capture.attitude_offset_ms``)."""

    convention: Convention
    imu_to_camera: np.ndarray
    axis_map: str                   # "x=y,y=x,z=-z" when axis-aligned, else ""
    offset_ms: float
    residual_deg: float             # RMS angle between the visual rotations and the mounted gyro's
    pairs: int
    median_deg: float = 0.0         # their median angle
    scale_deg: float = 0.0          # the noise scale the likelihoods were taken in (per axis)
    evidence: float = 0.0           # log-likelihood ratio (nats) over the next best hypothesis or no gyro
    offset_limit_ms: float = float("inf")  # the largest |offset_ms| the fit may be used at

    def why_not(self, min_evidence: float, max_median_deg: float) -> str:
        """Empty if the fit can be used, else why not: axis-aligned, its median angle within ``max_median_deg``
        (the gyro explains the images' rotations), ``evidence`` of at least ``min_evidence`` nats over every
        other mounting, convention and offset basin, and the offset within its limit (on a straight flight a wing beat's
        rotation fits the mounting turned 180 deg about the optical axis half a beat later as well: only a turn
        tells them apart)."""
        if not self.axis_map:
            return "the fitted mounting is not axis-aligned"
        if self.median_deg > max_median_deg:
            return f"median residual {self.median_deg:.2f} deg is over {max_median_deg:g}"
        if self.evidence < min_evidence:
            return f"ambiguous: evidence {self.evidence:.1f} nats over the next hypothesis, under {min_evidence:g}"
        if abs(self.offset_ms) > self.offset_limit_ms:
            return (f"the gyro's clock is {self.offset_ms:+.1f} ms off the frames', beyond +-{self.offset_limit_ms:g}: "
                    "give capture.attitude_offset_ms roughly")
        return ""

    def agrees(self, other: "Mounting", offset_ms: float = 2.0) -> bool:
        """The same convention and mounting, the offset within ``offset_ms``."""
        return (self.convention, self.axis_map) == (other.convention, other.axis_map) and \
            abs(self.offset_ms - other.offset_ms) <= offset_ms

    def report(self, seq: int) -> dict[str, str | float | int]:
        """The fit as summary.json shows it; ``seq``: the first frame registered with it."""
        q = rotation_quaternion(self.imu_to_camera)
        return {"attitude_frame": self.convention, "imu_to_camera": self.axis_map,
                "imu_to_camera_quaternion": ",".join(f"{v:.6f}" for v in q), "attitude_offset_ms": self.offset_ms,
                "residual_deg": self.residual_deg, "median_deg": self.median_deg, "scale_deg": self.scale_deg,
                "evidence_nats": self.evidence, "pairs": self.pairs,
                "adopted_seq": seq}



def visual_rotation(H: np.ndarray, focal_px: float, shape: tuple[int, int]) -> np.ndarray:
    """The camera's rotation ``R_ref R_cur^T`` (world -> camera rotations) from a registration ``H`` (cur ->
    ref pixels) of a camera looking at the ground: for a plane whose normal is the optical axis
    ``K^-1 H K = s (R + t n^T / d)`` differs from a rotation only in its third column, so the first two
    columns, normalised and made orthonormal, and their cross product give ``R``."""
    K = intrinsics(focal_px, shape)
    G = np.linalg.solve(K, H @ K)
    c = G[:, :2] / np.sqrt(np.linalg.norm(G[:, 0]) * np.linalg.norm(G[:, 1]))
    u, _, vt = np.linalg.svd(c, full_matrices=False)  # the nearest pair of orthonormal columns
    c = u @ vt
    return np.column_stack([c, np.cross(c[:, 0], c[:, 1])])


def rotvec(R: np.ndarray) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(R, np.float64))[0].ravel()


def kabsch(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The rotation M minimising sum |a_i - M b_i|^2 (rows of ``a`` and ``b``; Kabsch 1976)."""
    U, _, Vt = np.linalg.svd(a.T @ b)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    return U @ D @ Vt


def axis_aligned() -> list[np.ndarray]:
    """The 24 rotations that map each axis onto a signed axis."""
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            R = np.zeros((3, 3))
            R[range(3), perm] = signs
            if np.linalg.det(R) > 0:
                out.append(R)
    return out


def axis_map(R: np.ndarray) -> str:
    """``register.imu_to_camera`` text of an axis-aligned rotation (each camera axis as a signed IMU axis)."""
    items = []
    for i, cam in enumerate("xyz"):
        j = int(np.argmax(np.abs(R[i])))
        items.append(f"{cam}={'-' if R[i, j] < 0 else ''}{'xyz'[j]}")
    return ",".join(items)


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton products of quaternions (rows w, x, y, z)."""
    aw, ax, ay, az = a.T
    bw, bx, by, bz = b.T
    return np.column_stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw])


def _qrotvec(q: np.ndarray) -> np.ndarray:
    """Rotation vectors of quaternions (rows)."""
    q = np.where(q[:, :1] < 0, -q, q)
    s = np.linalg.norm(q[:, 1:], axis=1)
    angle = 2 * np.arctan2(s, q[:, 0])
    return q[:, 1:] * np.where(s > 1e-12, angle / np.maximum(s, 1e-12), 2.0)[:, None]


def slerp_at(t: np.ndarray, q: np.ndarray, stamps: np.ndarray) -> np.ndarray:
    """``stages.capture.attitude.at`` for many stamps at once (the nearest sample outside the log)."""
    i = np.clip(np.searchsorted(t, stamps), 1, len(t) - 1) if len(t) > 1 else np.zeros(len(stamps), int)
    if len(t) == 1:
        return np.repeat(q[:1], len(stamps), axis=0)
    t0, t1 = t[i - 1], t[i]
    u = np.clip((stamps - t0) / np.maximum(1, t1 - t0), 0.0, 1.0)[:, None]
    q0, q1 = q[i - 1], q[i]
    d = np.sum(q0 * q1, axis=1, keepdims=True)
    q1 = np.where(d < 0, -q1, q1)
    d = np.abs(d)
    th = np.arccos(np.clip(d, -1.0, 1.0))
    sin = np.sin(th)
    near = d > 0.9995
    w0 = np.where(near, 1 - u, np.sin((1 - u) * th) / np.where(near, 1.0, sin))
    w1 = np.where(near, u, np.sin(u * th) / np.where(near, 1.0, sin))
    out = w0 * q0 + w1 * q1
    return out / np.linalg.norm(out, axis=1, keepdims=True)


MAXWELL_MEDIAN = 1.5382  # the median of |e| for e ~ N(0, s^2 I_3), in units of s
HUBER_K = 2.8            # Huber's corner, in units of s: 95 % of such |e| fall below it


def huber(r: np.ndarray) -> np.ndarray:
    """Huber's (1964) loss of residuals ``r`` in units of the noise scale: the Gaussian's negative log-likelihood
    ``r^2 / 2`` up to ``HUBER_K``, linear beyond (a visual rotation gone wrong costs in proportion, not squared)."""
    return np.where(r <= HUBER_K, 0.5 * r * r, HUBER_K * r - 0.5 * HUBER_K ** 2)


def estimate(pairs: list[tuple[int, int, np.ndarray]], log_t: np.ndarray, log_q: np.ndarray, focal_px: float,
             shape: tuple[int, int], *, max_offset_ms: float = 50.0, beyond_ms: float = 100.0,
             snap_deg: float = 10.0, min_angle_deg: float = 0.2) -> Mounting | None:
    """The mounting that best explains registrations ``pairs`` = (stamp_ref_ns, stamp_cur_ns, H cur -> ref)
    by the gyro log (``log_t`` ns, ``log_q`` w,x,y,z as logged). Every one of the 48 hypotheses (each
    convention, each axis-aligned mounting) at every offset within ``max_offset_ms`` + ``beyond_ms`` (2 ms steps) is
    scored
    by its robust negative log-likelihood: the angle between each visual rotation and the mounted gyro's, in
    units of a noise scale estimated from the data (the best hypothesis's median angle, as the median of a
    Maxwell distribution), through ``huber``. ``evidence`` is the log-likelihood ratio of the best hypothesis
    over the next best one, the same mounting at another offset basin included (or over a gyro that says
    nothing, whichever is less): a decision by it is a
    sequential probability ratio test (Wald 1945) whose chance of ever favouring a given wrong hypothesis by
    ``e^evidence`` is at most ``e^-evidence`` (Ville's inequality), at any number of looks. The free mounting
    (a Huber-weighted ``kabsch`` fit at the best offset) must lie within ``snap_deg`` of the best axis-aligned
    one, else ``axis_map`` is empty. Offsets are refined off the grid (Brent's bounded search, 0.01 ms) by branch
    and bound.
    The search reaches ``beyond_ms`` past the offsets a fit may be used at (``offset_limit_ms``): a wing beat
    repeats, so a clock beyond the range would otherwise be taken for a mounting and offset that fits the
    beat half or a whole period later. Pairs whose camera turned less than ``min_angle_deg`` carry no axis,
    and pairs whose log lookups leave the log at some offset searched, are left out. None when fewer than
    8 pairs remain. Vectorised over pairs and mountings (quaternions throughout): milliseconds per fit."""
    from scipy.optimize import minimize_scalar  # here, not at the top: its import costs every start 0.4 s
    A = [visual_rotation(H, focal_px, shape) for _, _, H in pairs]
    reach = int(round((max_offset_ms + beyond_ms) * 1e6))
    keep = [i for i, a in enumerate(A) if np.degrees(np.linalg.norm(rotvec(a))) >= min_angle_deg and
            len(log_t) and pairs[i][0] - reach >= log_t[0] and pairs[i][1] + reach <= log_t[-1]]
    if len(keep) < 8:
        return None
    a_q = np.array([rotation_quaternion(A[i]) for i in keep])
    a_q = np.where(a_q[:, :1] < 0, -a_q, a_q)
    a_vec = _qrotvec(a_q)
    ref_t = np.array([pairs[i][0] for i in keep], np.int64)
    cur_t = np.array([pairs[i][1] for i in keep], np.int64)
    log_t = np.asarray(log_t, np.int64)
    log_q = np.asarray(log_q, float)
    mounts = np.array(axis_aligned())                          # (24, 3, 3)
    conventions: tuple[Convention, ...] = ("world_to_body", "body_to_world")

    def gyro(offset_ms: float | np.ndarray, convention: Convention) -> np.ndarray:
        """The gyro's rotations ``A_ref A_cur^T`` (world -> IMU) as quaternions, the log read at stamp - offset:
        (pairs, 4), or (offsets, pairs, 4) for an array of offsets."""
        d = np.rint(np.asarray(offset_ms, float) * 1e6).astype(np.int64)[..., None]  # log time + offset = frame time
        shape = np.broadcast_shapes(d.shape, ref_t.shape)
        qr = slerp_at(log_t, log_q, np.broadcast_to(ref_t - d, shape).ravel())
        qc = slerp_at(log_t, log_q, np.broadcast_to(cur_t - d, shape).ravel())
        conj = np.array([1.0, -1.0, -1.0, -1.0])
        if convention == "body_to_world":
            qr, qc = qr * conj, qc * conj
        return _qmul(qr, qc * conj).reshape(shape + (4,))

    def angles(b: np.ndarray, M: np.ndarray) -> np.ndarray:
        """Degrees between the visual rotations and ``M B M^T`` for gyro rotations ``b`` (..., pairs, 4) and
        mountings ``M`` (3, 3) or (m, 3, 3): (..., pairs) or (..., m, pairs)."""
        if M.ndim == 3:
            b = b[..., None, :, :]
        v = b[..., 1:] @ np.swapaxes(M, -1, -2)                # M B M^T: the same angle about M's image of the axis
        dot = np.abs(a_q[:, 0] * b[..., 0] + np.sum(a_q[:, 1:] * v, axis=-1))
        return np.degrees(2 * np.arccos(np.clip(dot, 0.0, 1.0)))

    span = max_offset_ms + beyond_ms
    offsets = np.arange(-span, span + 1.0, 2.0)
    err = np.stack([angles(gyro(offsets, c), mounts) for c in conventions])
    # err: (convention, offset, mounting, pair) degrees
    med = np.median(err, axis=-1)
    scale = max(float(med.min()) / MAXWELL_MEDIAN, 0.01)      # the noise of a visual rotation, degrees per axis
    cost = huber(err / scale).sum(axis=-1)                     # (convention, offset, mounting)
    # Every local minimum of each hypothesis's cost over the grid is a candidate (a hypothesis is a convention,
    # a mounting and a basin of the offset: the same mounting a whole wing beat later is a rival too). The cost
    # is convex within a basin, so the secants through a minimum and its neighbours bound what lies between:
    # branch and bound refines (Brent) candidates in the order of that bound until no other can beat the
    # runner-up.
    pad = np.pad(cost, ((0, 0), (1, 1), (0, 0)), constant_values=np.inf)
    y0, y1, y2 = pad[:, :-2], pad[:, 1:-1], pad[:, 2:]
    c_, o_, m_ = np.nonzero((y1 <= y0) & (y1 < y2))
    rise = np.maximum(np.where(np.isfinite(y0), y0, -np.inf), np.where(np.isfinite(y2), y2, -np.inf))[c_, o_, m_]
    bound = y1[c_, o_, m_] - np.maximum(rise - y1[c_, o_, m_], 0.0)
    found: list[tuple[float, float, int, int]] = []            # refined (cost, offset, convention, mounting)
    for j in np.argsort(bound):
        if len(found) >= 2 and bound[j] > found[1][0]:
            break
        c, o, m = int(c_[j]), float(offsets[o_[j]]), int(m_[j])
        r = minimize_scalar(lambda x: float(huber(angles(gyro(x, conventions[c]), mounts[m]) / scale).sum()),
                            bounds=(max(o - 2.0, -span), min(o + 2.0, span)), method="bounded",
                            options={"xatol": 0.01})
        found = sorted(found + [(float(r.fun), float(r.x), c, m)])
    best, off, ci, mi = found[0]
    rival = found[1][0] if len(found) > 1 else np.inf
    convention, M = conventions[ci], mounts[mi]
    null = float(huber(np.degrees(np.linalg.norm(a_vec, axis=1)) / scale).sum())  # a gyro that says nothing
    e = angles(gyro(off, convention), M)
    w = np.where(e / scale <= HUBER_K, 1.0, HUBER_K * scale / np.maximum(e, 1e-12))  # Huber's IRLS weights
    free = kabsch(a_vec * w[:, None], _qrotvec(gyro(off, convention)))
    snapped = np.degrees(np.linalg.norm(rotvec(M @ free.T))) <= snap_deg
    return Mounting(convention=convention, imu_to_camera=M if snapped else free,
                    axis_map=axis_map(M) if snapped else "", offset_ms=round(off, 2),
                    residual_deg=round(float(np.sqrt(np.mean(e ** 2))), 4), pairs=len(keep),
                    median_deg=round(float(np.median(e)), 4), scale_deg=round(scale, 4),
                    evidence=round(min(rival, null) - best, 2), offset_limit_ms=max_offset_ms)
