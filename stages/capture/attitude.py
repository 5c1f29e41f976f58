"""Attitude logs: reading the two CSV layouts and interpolating quaternions at frame times (slerp).

Layouts (a header row is optional when the layout is the first one):
- ``t_ns,qw,qx,qy,qz``: time in nanoseconds, scalar part first;
- the gyro log of the flapping-wing robot papers, ``Time (ms), q_i, q_j, q_k, q_s``: milliseconds, scalar
  part last, e.g. ``621, 0.7094, -0.1968, 0.2120, 0.6427110``.
Quaternions come out as (w, x, y, z), unit length, with consecutive samples on the same hemisphere.
"""
from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np


class AttitudeError(ValueError):
    """An attitude file that cannot be used; the message says why."""


def read_csv(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(t_ns as int64 (n,), q as (n, 4) w,x,y,z), sorted by time."""
    p = Path(path)
    if not p.is_file():
        raise AttitudeError(f"attitude file {path} does not exist")
    with open(p, newline="") as fh:
        rows = [r for r in csv.reader(fh) if r and any(c.strip() for c in r)]
    if not rows:
        raise AttitudeError(f"attitude file {path} is empty")
    header = [c.strip().lower() for c in rows[0]]
    paper = any("q_s" in c for c in header) or (header and header[0].startswith("time (ms)"))
    has_header = not _is_number(rows[0][0])
    body = rows[1:] if has_header else rows
    for n, r in enumerate(body, 2 if has_header else 1):
        if len(r) < 5:
            raise AttitudeError(f"attitude file {path}, line {n}: {len(r)} columns where it needs five columns: "
                                "t_ns,qw,qx,qy,qz or Time (ms), q_i, q_j, q_k, q_s")
        if not all(_is_number(c) and math.isfinite(float(c)) for c in r[:5]):
            raise AttitudeError(f"attitude file {path}, line {n}: {','.join(r[:5])!r} is not five finite numbers")
    data = np.array([[float(c) for c in r[:5]] for r in body], float).reshape(-1, 5)
    if not len(data):
        raise AttitudeError(f"attitude file {path} holds a header and no samples")
    if paper:
        t = np.rint(data[:, 0] * 1e6).astype(np.int64)
        q = data[:, [4, 1, 2, 3]]
    else:
        t = data[:, 0].astype(np.int64)
        q = data[:, 1:5]
    norms = np.linalg.norm(q, axis=1)
    if np.any(norms < 1e-6):
        raise AttitudeError(f"attitude file {path} holds a zero quaternion")
    order = np.argsort(t, kind="stable")
    t, q = t[order], q[order] / norms[order, None]
    for i in range(1, len(q)):  # same hemisphere as the previous sample: slerp takes the short way
        if np.dot(q[i - 1], q[i]) < 0:
            q[i] = -q[i]
    return t, q


def _is_number(text: str) -> bool:
    try:
        float(text)
        return True
    except ValueError:
        return False


def slerp(q0: np.ndarray, q1: np.ndarray, u: float) -> np.ndarray:
    """Spherical linear interpolation (Shoemake 1985) between unit quaternions."""
    d = float(np.dot(q0, q1))
    if d < 0:
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + u * (q1 - q0)
        return q / np.linalg.norm(q)
    th = np.arccos(d)
    return (np.sin((1 - u) * th) * q0 + np.sin(u * th) * q1) / np.sin(th)


def at(t: np.ndarray, q: np.ndarray, stamp_ns: int) -> tuple[np.ndarray, bool]:
    """The attitude at ``stamp_ns`` and whether it lies inside the log (outside: the nearest sample)."""
    i = int(np.searchsorted(t, stamp_ns))
    if i == 0:
        return q[0], stamp_ns == t[0]
    if i >= len(t):
        return q[-1], False
    u = (stamp_ns - t[i - 1]) / max(1, t[i] - t[i - 1])
    return slerp(q[i - 1], q[i], float(u)), True


WINDOW_NS = 60_000_000  # the log around each frame: +-60 ms (the register stage estimates offsets up to +-50 ms)


def window(t: np.ndarray, q: np.ndarray, stamp_ns: int, half_ns: int = WINDOW_NS) -> dict[str, list]:
    """The log's samples within ``half_ns`` of ``stamp_ns`` and one beyond each end, as logged (a time the log
    repeats: its first sample): ``dt_ns`` (sample time - stamp) and ``q``, the fields of
    ``schemas.messages.AttitudeWindow``."""
    lo = max(0, int(np.searchsorted(t, stamp_ns - half_ns)) - 1)
    hi = min(len(t), int(np.searchsorted(t, stamp_ns + half_ns, side="right")) + 1)
    dt, first = np.unique(np.clip(t[lo:hi] - stamp_ns, -10**9, 10**9), return_index=True)  # a repeated time once
    return {"dt_ns": [int(v) for v in dt], "q": [[float(c) for c in r] for r in q[lo:hi][first]]}


def world_to_body(q: np.ndarray, frame: str) -> list[float]:
    """An attitude quaternion in the pipeline's convention (world -> body, as the simulator writes) from
    ``frame``: ``world_to_body`` as it is, ``body_to_world`` (ROS ``sensor_msgs/Imu``) conjugated."""
    q = np.asarray(q, float)
    if frame == "body_to_world":
        q = q * np.array([1.0, -1.0, -1.0, -1.0])
    return [float(v) for v in q]
