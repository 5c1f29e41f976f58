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
    runner_up_deg: float = float("inf")  # the least residual of any other convention or axis-aligned mounting

    def why_not(self, max_residual_deg: float, margin: float) -> str:
        """Empty if the fit can be used, else why not: axis-aligned, RMS residual within ``max_residual_deg``,
        and no other mounting or convention within ``margin`` times it (on a straight flight a wing beat's
        rotation fits a mounting turned 180 deg half a beat later, or the other convention, almost as well)."""
        if not self.axis_map:
            return "the fitted mounting is not axis-aligned"
        if self.residual_deg > max_residual_deg:
            return f"residual {self.residual_deg:.2f} deg is over {max_residual_deg:g}"
        if self.runner_up_deg < margin * self.residual_deg:
            return f"ambiguous: another mounting or convention fits within {self.runner_up_deg:.2f} deg"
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
                "residual_deg": self.residual_deg, "runner_up_deg": self.runner_up_deg, "pairs": self.pairs,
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


def estimate(pairs: list[tuple[int, int, np.ndarray]], log_t: np.ndarray, log_q: np.ndarray, focal_px: float,
             shape: tuple[int, int], *, max_offset_ms: float = 50.0, snap_deg: float = 10.0,
             min_angle_deg: float = 0.2) -> Mounting | None:
    """The mounting that best explains registrations ``pairs`` = (stamp_ref_ns, stamp_cur_ns, H cur -> ref)
    by the gyro log (``log_t`` ns, ``log_q`` w,x,y,z as logged): each convention and each offset within
    ``max_offset_ms`` (then 0.25 ms steps and a parabola through the best three), the mounting by ``kabsch``.
    Pairs whose camera turned less than ``min_angle_deg`` carry no axis and are left out. None when fewer
    than 8 pairs remain. Vectorised over the pairs (quaternions throughout): milliseconds per fit."""
    A = [visual_rotation(H, focal_px, shape) for _, _, H in pairs]
    keep = [i for i, a in enumerate(A) if np.degrees(np.linalg.norm(rotvec(a))) >= min_angle_deg]
    if len(keep) < 8:
        return None
    a_q = np.array([rotation_quaternion(A[i]) for i in keep])
    a_vec = _qrotvec(a_q)
    ref_t = np.array([pairs[i][0] for i in keep], np.int64)
    cur_t = np.array([pairs[i][1] for i in keep], np.int64)
    log_t = np.asarray(log_t, np.int64)
    log_q = np.asarray(log_q, float)

    def gyro(offset_ms: float, convention: Convention) -> np.ndarray:
        """The gyro's rotations ``A_ref A_cur^T`` (world -> IMU) as quaternions, the log read at stamp - offset."""
        d = int(round(offset_ms * 1e6))  # log time + offset = frame time: look the log up at stamp - offset
        qr, qc = slerp_at(log_t, log_q, ref_t - d), slerp_at(log_t, log_q, cur_t - d)
        conj = np.array([1.0, -1.0, -1.0, -1.0])
        if convention == "body_to_world":
            qr, qc = qr * conj, qc * conj
        return _qmul(qr, qc * conj)

    def fit(offset_ms: float, convention: Convention, M: np.ndarray | None = None) -> tuple[float, np.ndarray]:
        b = gyro(offset_ms, convention)
        if M is None:
            M = kabsch(a_vec, _qrotvec(b))
        mb = np.column_stack([b[:, 0], b[:, 1:] @ M.T])  # M B M^T: the same angle about M's image of the axis
        e = 2 * np.arccos(np.clip(np.abs(np.sum(a_q * mb, axis=1)), 0.0, 1.0))
        return float(np.degrees(np.sqrt(np.mean(e ** 2)))), M
    rivals: dict[tuple[str, str], float] = {}  # (convention, nearest axis map) -> the least residual seen

    def nearest(M: np.ndarray) -> np.ndarray:
        return min(axis_aligned(), key=lambda R: np.linalg.norm(rotvec(R @ M.T)))

    def search(convention: Convention) -> tuple[float, float, np.ndarray]:
        """(residual, offset, mounting) at the best offset: 4 ms steps over the range (the basin of a wing
        beat's rotation is tens of ms wide), then 1 ms steps around the best."""
        best = (float("inf"), 0.0, np.eye(3))
        for grid in (np.arange(-max_offset_ms, max_offset_ms + 2.0, 4.0), None):
            if grid is None:
                grid = best[1] + np.arange(-3.0, 3.5, 1.0)
            for off in grid:
                r, M = fit(float(off), convention)
                key = (convention, axis_map(nearest(M)))
                rivals[key] = min(r, rivals.get(key, np.inf))
                if r < best[0]:
                    best = (r, float(off), M)
        return best

    found = {c: search(c) for c in ("world_to_body", "body_to_world")}
    convention: Convention = min(found, key=lambda c: found[c][0])  # type: ignore[arg-type, assignment]
    _, off, M = found[convention]
    near = nearest(M)
    snapped = np.degrees(np.linalg.norm(rotvec(near @ M.T))) <= snap_deg
    runner_up = min((r for k, r in rivals.items() if k != (convention, axis_map(near))), default=np.inf)
    if snapped:
        M = near
    fine = np.arange(off - 1.5, off + 1.55, 0.25)  # the offset again at 0.25 ms with the mounting fixed
    res = np.array([fit(float(o), convention, M)[0] for o in fine])
    i = int(np.clip(np.argmin(res), 1, len(fine) - 2))
    y0, y1, y2 = res[i - 1: i + 2]
    den = y0 - 2 * y1 + y2
    off = float(fine[i] + (0.25 * 0.5 * (y0 - y2) / den if den > 0 else 0.0))
    return Mounting(convention=convention, imu_to_camera=M, axis_map=axis_map(M) if snapped else "",
                    offset_ms=round(off, 2), residual_deg=round(fit(off, convention, M)[0], 4), pairs=len(keep),
                    runner_up_deg=round(float(runner_up), 4))
