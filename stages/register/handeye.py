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

from stages.capture.attitude import at
from stages.geometry import intrinsics
from stages.register.core import quaternion_matrix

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


def gyro_rotation(q_ref: np.ndarray, q_cur: np.ndarray, convention: Convention) -> np.ndarray:
    """The gyro's rotation between two of its attitudes, in the form of ``visual_rotation``, in IMU axes."""
    A, B = quaternion_matrix(q_ref), quaternion_matrix(q_cur)
    if convention == "body_to_world":
        A, B = A.T, B.T
    return A @ B.T


def rotvec(R: np.ndarray) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(R, np.float64))[0].ravel()


def kabsch(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The rotation M minimising sum |a_i - M b_i|^2 (rows of ``a`` and ``b``; Kabsch 1976)."""
    U, _, Vt = np.linalg.svd(a.T @ b)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    return U @ D @ Vt


def residual_deg(A: list[np.ndarray], B: list[np.ndarray], M: np.ndarray) -> float:
    """RMS angle (degrees) between each ``A_i`` and ``M B_i M^T``."""
    e = [np.linalg.norm(rotvec(a @ (M @ b @ M.T).T)) for a, b in zip(A, B)]
    return float(np.degrees(np.sqrt(np.mean(np.square(e))))) if e else float("inf")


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


def estimate(pairs: list[tuple[int, int, np.ndarray]], log_t: np.ndarray, log_q: np.ndarray, focal_px: float,
             shape: tuple[int, int], *, max_offset_ms: float = 50.0, snap_deg: float = 10.0,
             min_angle_deg: float = 0.2) -> Mounting | None:
    """The mounting that best explains registrations ``pairs`` = (stamp_ref_ns, stamp_cur_ns, H cur -> ref)
    by the gyro log (``log_t`` ns, ``log_q`` w,x,y,z as logged): each convention and each offset within
    ``max_offset_ms`` (then 0.25 ms steps and a parabola through the best three), the mounting by ``kabsch``.
    Pairs whose camera turned less than ``min_angle_deg`` carry no axis and are left out. None when fewer
    than 8 pairs remain."""
    A = [visual_rotation(H, focal_px, shape) for _, _, H in pairs]
    keep = [i for i, a in enumerate(A) if np.degrees(np.linalg.norm(rotvec(a))) >= min_angle_deg]
    if len(keep) < 8:
        return None
    A = [A[i] for i in keep]
    stamps = [(pairs[i][0], pairs[i][1]) for i in keep]
    a_vec = np.array([rotvec(x) for x in A])

    def gyro(offset_ms: float, convention: Convention) -> list[np.ndarray]:
        d = int(round(offset_ms * 1e6))  # log time + offset = frame time: look the log up at stamp - offset
        return [gyro_rotation(at(log_t, log_q, r - d)[0], at(log_t, log_q, c - d)[0], convention)
                for r, c in stamps]

    def fit(offset_ms: float, convention: Convention, M: np.ndarray | None = None) -> tuple[float, np.ndarray]:
        B = gyro(offset_ms, convention)
        if M is None:
            M = kabsch(a_vec, np.array([rotvec(b) for b in B]))
        return residual_deg(A, B, M), M

    def search(convention: Convention) -> tuple[float, float, np.ndarray]:
        """(residual, offset, mounting) at the best offset: 4 ms steps over the range (the basin of a wing
        beat's rotation is tens of ms wide), then 1 ms steps around the best."""
        best = (float("inf"), 0.0, np.eye(3))
        for grid in (np.arange(-max_offset_ms, max_offset_ms + 2.0, 4.0), None):
            if grid is None:
                grid = best[1] + np.arange(-3.0, 3.5, 1.0)
            for off in grid:
                r, M = fit(float(off), convention)
                if r < best[0]:
                    best = (r, float(off), M)
        return best

    found = {c: search(c) for c in ("world_to_body", "body_to_world")}
    convention: Convention = min(found, key=lambda c: found[c][0])  # type: ignore[arg-type, assignment]
    _, off, M = found[convention]
    nearest = min(axis_aligned(), key=lambda R: np.linalg.norm(rotvec(R @ M.T)))
    snapped = np.degrees(np.linalg.norm(rotvec(nearest @ M.T))) <= snap_deg
    if snapped:
        M = nearest
    fine = np.arange(off - 1.5, off + 1.55, 0.25)  # the offset again at 0.25 ms with the mounting fixed
    res = np.array([fit(float(o), convention, M)[0] for o in fine])
    i = int(np.clip(np.argmin(res), 1, len(fine) - 2))
    y0, y1, y2 = res[i - 1: i + 2]
    den = y0 - 2 * y1 + y2
    off = float(fine[i] + (0.25 * 0.5 * (y0 - y2) / den if den > 0 else 0.0))
    return Mounting(convention=convention, imu_to_camera=M, axis_map=axis_map(M) if snapped else "",
                    offset_ms=round(off, 2), residual_deg=round(fit(off, convention, M)[0], 4), pairs=len(A))
