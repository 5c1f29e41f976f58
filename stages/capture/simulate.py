"""A flapping-wing robot's downward camera flown over a map image, with exact ground truth.

The camera is a pinhole (horizontal field of view ``fov_deg``) at altitude ``altitude`` (in map pixels) above
the map plane, flying a path of straight legs and turns at ``speed`` map pixels per second. The wing beat at
``flap_hz`` rocks it in roll and pitch and bobs its altitude (amplitudes as parameters); the exposure
integrates that motion (blur that follows the beat); the sensor adds noise, vignetting, exposure flicker and,
optionally, JPEG artefacts. An oblique view (``tilt_deg`` off nadir, towards the top of the frame) sees the
ground fade into haze and, above the horizon, a smooth bright sky; ``climb`` raises the altitude over the
flight (a take-off); ``water`` lays a flat lake (radius as a fraction of the map's smaller side, at the map
centre) on which the sun's specular reflection moves with the camera. For every frame it returns the exact homography from frame pixels to map pixels
at mid-exposure and the camera attitude quaternion, and a gyro-rate attitude log.

Pure: numpy/OpenCV in, numpy out, no I/O; everything random comes from ``seed``.
"""
from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Iterator

import cv2
import numpy as np

from stages.geometry import intrinsics


@dataclass(frozen=True)
class FlightConfig:
    frames: int = 300
    width: int = 320
    height: int = 240
    fps: float = 25.0
    fov_deg: float = 60.0
    altitude: float = 300.0         # map pixels above the map plane
    speed: float = 150.0            # map pixels per second
    legs: str = "900/90/300/90/900"  # straight length / turn (deg) / length / ... (cycled)
    turn_rate_deg: float = 45.0     # degrees per second while turning
    flap_hz: float = 12.0
    roll_deg: float = 3.0           # wing-beat amplitudes
    pitch_deg: float = 2.0
    bob: float = 0.02               # altitude oscillation, fraction of altitude
    exposure_s: float = 0.004       # integration time: blur follows the wing beat
    blur_samples: int = 5
    noise: float = 2.0              # sensor noise sigma, grey levels
    vignetting: float = 0.25        # brightness loss at the corners
    flicker: float = 0.04           # exposure gain jitter (fraction)
    jpeg_quality: int = 0           # 0: no JPEG artefacts
    attitude_hz: float = 200.0      # rate of the attitude log
    gyro_noise_deg: float = 0.0     # white noise (per axis, degrees) on the attitude the robot reports
    gyro_drift_deg_s: float = 0.0   # yaw drift of the reported attitude (degrees per second)
    tilt_deg: float = 0.0           # camera pitched off nadir, towards the top of the frame
    climb: float = 0.0              # altitude rises by this fraction over the flight (take-off)
    water: float = 0.0              # lake radius, fraction of the map's smaller side (0: none)
    seed: int = 1
    map_size: int = 2400            # procedural map side (when no map image is given)


@dataclass(frozen=True)
class SimFrame:
    seq: int
    stamp_ns: int
    image: np.ndarray               # HxWx3 uint8
    H: np.ndarray                   # frame pixel -> map pixel at mid-exposure
    q: np.ndarray                   # camera attitude (w, x, y, z), world -> camera rotation


def parse_spec(spec: str) -> tuple[FlightConfig, str]:
    """``synthetic:key=value,...`` (``map=PATH`` names a map image) -> (config, map path or '')."""
    body = spec.split(":", 1)[1] if ":" in spec else ""
    cfg, map_path = FlightConfig(), ""
    types = {f.name: f.type for f in fields(FlightConfig)}
    changes: dict[str, object] = {}
    for item in filter(None, body.split(",")):
        key, sep, value = item.partition("=")
        if not sep:
            raise ValueError(f"synthetic source: {item!r} is not key=value")
        if key == "map":
            map_path = value
            continue
        if key not in types:
            raise ValueError(f"synthetic source: unknown key {key!r}; keys are map, " + ", ".join(types))
        try:
            changes[key] = value if types[key] == "str" else (int(value) if types[key] == "int" else float(value))
        except ValueError:
            kind = "a whole number" if types[key] == "int" else "a number"
            raise ValueError(f"synthetic source: {key}={value!r} is not {kind}") from None
    cfg = replace(cfg, **changes)
    for key, (low, high) in LIMITS.items():
        v = getattr(cfg, key)
        if not low <= v <= high:  # also false for nan
            raise ValueError(f"synthetic source: {key}={v} is outside {low:g}..{high:g}")
    return cfg, map_path


LIMITS: dict[str, tuple[float, float]] = {  # what a flight can be (the rest: any value)
    "frames": (1, 1_000_000), "width": (32, 4096), "height": (32, 4096), "fps": (0.1, 1000.0),
    "fov_deg": (1.0, 170.0), "altitude": (1.0, 1e6), "speed": (0.0, 1e6), "turn_rate_deg": (0.0, 3600.0),
    "flap_hz": (0.0, 1000.0), "exposure_s": (0.0, 10.0), "blur_samples": (1, 64), "noise": (0.0, 255.0),
    "vignetting": (0.0, 1.0), "flicker": (0.0, 1.0), "jpeg_quality": (0, 100), "attitude_hz": (0.1, 100_000.0),
    "gyro_noise_deg": (0.0, 180.0), "tilt_deg": (0.0, 89.0), "climb": (-0.9, 100.0), "water": (0.0, 1.0),
    "map_size": (64, 16384),
}


def procedural_map(size: int, seed: int) -> np.ndarray:
    """A textured colour map: multi-octave value noise for fields and terrain, plus roads and buildings for
    sharp corners. Deterministic in ``seed``."""
    rng = np.random.default_rng(seed)
    acc = np.zeros((size, size, 3), np.float32)
    for octave, amp in ((8, 1.0), (32, 0.5), (128, 0.35), (512, 0.3), (size // 2, 0.25)):
        small = rng.random((octave, octave, 3)).astype(np.float32)
        acc += amp * cv2.resize(small, (size, size), interpolation=cv2.INTER_CUBIC)
    img = acc - acc.min()
    img = (img / img.max() * 160 + 40).astype(np.uint8)
    fine = cv2.GaussianBlur(rng.normal(0, 40, (size, size)).astype(np.float32), (0, 0), 1.2)
    img = np.clip(img.astype(np.float32) + fine[..., None], 0, 255).astype(np.uint8)
    for _ in range(size // 60):  # buildings
        x, y = rng.integers(0, size, 2)
        w, h = rng.integers(10, 60, 2)
        cv2.rectangle(img, (int(x), int(y)), (int(x + w), int(y + h)), tuple(int(v) for v in rng.integers(0, 255, 3)), -1)
    for _ in range(size // 200):  # roads
        p = rng.integers(0, size, 4)
        cv2.line(img, (int(p[0]), int(p[1])), (int(p[2]), int(p[3])), (200, 200, 200), int(rng.integers(3, 9)))
    return img


def _rotation(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """World -> camera rotation (radians). The world is x right and y down the map, z into the ground
    (right-handed); with all angles zero the camera looks straight down with its axes on the world's."""
    cz, sz = np.cos(yaw), np.sin(yaw)
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    yaw_m = np.array([[cz, sz, 0], [-sz, cz, 0], [0, 0, 1]])
    roll_m = np.array([[cr, 0, -sr], [0, 1, 0], [sr, 0, cr]])    # about the camera's y axis
    pitch_m = np.array([[1, 0, 0], [0, cp, sp], [0, -sp, cp]])   # about the camera's x axis
    return roll_m @ pitch_m @ yaw_m


def quaternion(R: np.ndarray) -> np.ndarray:
    """(w, x, y, z) of a rotation matrix, w >= 0."""
    w = np.sqrt(max(0.0, 1 + R[0, 0] + R[1, 1] + R[2, 2])) / 2
    x = np.copysign(np.sqrt(max(0.0, 1 + R[0, 0] - R[1, 1] - R[2, 2])) / 2, R[2, 1] - R[1, 2])
    y = np.copysign(np.sqrt(max(0.0, 1 - R[0, 0] + R[1, 1] - R[2, 2])) / 2, R[0, 2] - R[2, 0])
    z = np.copysign(np.sqrt(max(0.0, 1 - R[0, 0] - R[1, 1] + R[2, 2])) / 2, R[1, 0] - R[0, 1])
    q = np.array([w, x, y, z])
    return q / np.linalg.norm(q)


class Flight:
    """The trajectory and camera of one simulated flight over ``map_img``."""

    def __init__(self, cfg: FlightConfig, map_img: np.ndarray | None = None) -> None:
        self.cfg = cfg
        self.map = procedural_map(cfg.map_size, cfg.seed) if map_img is None else map_img
        if self.map.ndim == 2:
            self.map = cv2.cvtColor(self.map, cv2.COLOR_GRAY2BGR)
        f = (cfg.width / 2) / np.tan(np.radians(cfg.fov_deg) / 2)
        self.K = intrinsics(f, (cfg.height, cfg.width))
        self.phase = np.random.default_rng(cfg.seed + 1).uniform(0, 2 * np.pi, 3)
        self._legs = [float(v) for v in cfg.legs.split("/") if v.strip()] or [1e9]
        self._path = self._plan()
        C0, R0 = self.pose(0.0)  # the sun's reflection: seen first just below the centre of frame 0
        g = np.array([cfg.width / 2, cfg.height * 0.65, 1.0]) @ np.linalg.inv(self.K).T @ R0
        self._glint = g / np.linalg.norm(g)

    def _plan(self) -> list[tuple[float, float, float, float, float]]:
        """Segments (t0, t1, x0, y0, heading0, turn rate) covering the whole flight, from the map centre."""
        c = self.cfg
        total = c.frames / c.fps + 1.0
        h_map, w_map = self.map.shape[:2]
        length = sum(self._legs[0::2]) or 1.0
        x, y, head, t = w_map / 2 - length / 4, h_map / 2, 0.0, 0.0
        segs, i = [], 0
        while t < total:
            value = self._legs[i % len(self._legs)]
            if i % 2 == 0:  # straight
                dt = value / c.speed
                segs.append((t, t + dt, x, y, head, 0.0))
                x, y = x + np.cos(head) * value, y + np.sin(head) * value
            else:           # turn (flying on at speed)
                rate = np.radians(c.turn_rate_deg) * np.sign(value)
                dt = abs(np.radians(value) / rate) if value else 0.0
                segs.append((t, t + dt, x, y, head, rate))
                if rate:
                    r = c.speed / rate
                    x, y = x + r * (np.sin(head + rate * dt) - np.sin(head)), y - r * (np.cos(head + rate * dt) - np.cos(head))
                head += rate * dt
            t += dt
            i += 1
        return segs

    def pose(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Camera centre (x, y, -altitude) in map pixels and world -> camera rotation at time ``t`` (s)."""
        c = self.cfg
        seg = self._path[0] if t < self._path[0][0] else \
            next((s for s in self._path if s[0] <= t < s[1]), self._path[-1])  # (before 0: the first leg)
        t0, _, x0, y0, h0, rate = seg
        dt = t - t0
        if rate:
            r = c.speed / rate
            x = x0 + r * (np.sin(h0 + rate * dt) - np.sin(h0))
            y = y0 - r * (np.cos(h0 + rate * dt) - np.cos(h0))
            head = h0 + rate * dt
        else:
            x, y, head = x0 + np.cos(h0) * c.speed * dt, y0 + np.sin(h0) * c.speed * dt, h0
        w = 2 * np.pi * c.flap_hz * t
        roll = np.radians(c.roll_deg) * np.sin(w + self.phase[0])
        pitch = np.radians(c.pitch_deg) * np.sin(w + self.phase[1] + np.pi / 3)
        alt = c.altitude * (1 + c.climb * t * c.fps / max(1, c.frames)) * (1 + c.bob * np.sin(w + self.phase[2]))
        bank = np.arctan2(c.speed * rate, 9.81 * 400) if rate else 0.0  # a little bank in the turns
        return np.array([x, y, -alt]), _rotation(roll + bank, pitch + np.radians(c.tilt_deg), head + np.pi / 2)

    def world_to_frame(self, t: float) -> np.ndarray:
        """Homography from map pixels (u, v) to frame pixels at time ``t``."""
        C, R = self.pose(t)
        P = self.K @ R
        H = np.column_stack([P[:, 0], P[:, 1], -P @ C])
        return H / H[2, 2]

    def reported(self, t: float, rng: np.random.Generator) -> np.ndarray:
        """The attitude quaternion the robot's AHRS reports at ``t``: the true one with ``gyro_noise_deg``
        white noise and ``gyro_drift_deg_s`` of yaw drift."""
        R = self.pose(t)[1]
        c = self.cfg
        if c.gyro_noise_deg or c.gyro_drift_deg_s:
            e = np.radians(rng.normal(0.0, c.gyro_noise_deg, 3)) if c.gyro_noise_deg else np.zeros(3)
            e[2] += np.radians(c.gyro_drift_deg_s) * t
            R = cv2.Rodrigues(e)[0] @ R
        return quaternion(R)

    def frame_to_map(self, seq: int) -> np.ndarray:
        """The ground truth of frame ``seq``: homography from its pixels to map pixels at mid-exposure."""
        Hf = np.linalg.inv(self.world_to_frame(seq / self.cfg.fps))
        return Hf / Hf[2, 2]

    def frames(self) -> Iterator[SimFrame]:
        c = self.cfg
        rng = np.random.default_rng(c.seed + 2)
        gyro = np.random.default_rng(c.seed + 3)
        yy, xx = np.mgrid[0:c.height, 0:c.width].astype(np.float32)
        r2 = ((xx - c.width / 2) ** 2 + (yy - c.height / 2) ** 2) / ((c.width / 2) ** 2 + (c.height / 2) ** 2)
        vignette = (1 - c.vignetting * r2)[..., None]
        ss = np.array([[2.0, 0, 0.5], [0, 2.0, 0.5], [0, 0, 1.0]])  # frame pixel -> 2x supersampled pixel
        n = max(1, c.blur_samples)
        for seq in range(c.frames):
            t_mid = seq / c.fps
            acc = np.zeros((c.height, c.width, 3), np.float32)
            for k in range(n):
                t = t_mid + (((k + 0.5) / n - 0.5) * c.exposure_s if n > 1 else 0.0)
                G = ss @ self.world_to_frame(t)
                big = cv2.warpPerspective(self.map, G, (2 * c.width, 2 * c.height), flags=cv2.INTER_LINEAR,
                                          borderMode=cv2.BORDER_REFLECT)
                acc += cv2.resize(big, (c.width, c.height), interpolation=cv2.INTER_AREA).astype(np.float32)
            img = self._oblique(acc / n, t_mid)
            gain = 1 + c.flicker * rng.standard_normal()
            img = img * vignette * gain
            if c.noise:
                img += rng.normal(0, c.noise, img.shape).astype(np.float32)
            img = np.clip(np.rint(img), 0, 255).astype(np.uint8)
            if c.jpeg_quality:
                ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(c.jpeg_quality)])
                img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
            yield SimFrame(seq, int(round(t_mid * 1e9)), img, self.frame_to_map(seq), self.reported(t_mid, gyro))

    def _oblique(self, img: np.ndarray, t: float) -> np.ndarray:
        """``img`` (the ground as the map shows it) with the lake and its glint, haze and the sky beyond the
        horizon, for the camera at ``t``; unchanged when the flight has none of them."""
        c = self.cfg
        if not (c.tilt_deg or c.water):
            return img
        C, R = self.pose(t)
        yy, xx = np.mgrid[0:c.height, 0:c.width].astype(np.float64)
        rays = np.stack([xx + 0.5, yy + 0.5, np.ones_like(xx)], -1) @ np.linalg.inv(self.K).T @ R  # world
        rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
        down = rays[..., 2]
        if c.water:
            h_map, w_map = self.map.shape[:2]
            lake = np.zeros((h_map, w_map), np.float32)
            cv2.circle(lake, (w_map // 2, h_map // 2), int(c.water * min(h_map, w_map)), 1.0, -1)
            lake = cv2.warpPerspective(lake, self.world_to_frame(t), (c.width, c.height), flags=cv2.INTER_LINEAR)
            lake *= down > 0.02
            glint = np.exp(-np.sum((rays - self._glint) ** 2, -1) / (2 * np.radians(5.0) ** 2))
            water = np.array([120.0, 95.0, 60.0]) + 150 * glint[..., None]
            img = img * (1 - lake[..., None]) + water * lake[..., None]
        if c.tilt_deg:
            dist = -C[2] / np.maximum(down, 1e-6)      # slant range to the ground
            haze = (1 - np.exp(-np.maximum(dist + C[2], 0) / (12 * -C[2])))[..., None]
            sky = (np.array([235.0, 215.0, 190.0]) - 40 * np.clip(-down, 0, 1)[..., None] * 3).clip(0, 255)
            ground = down[..., None] > 0.0
            img = np.where(ground, img * (1 - haze) + sky * haze, sky)
        return img.astype(np.float32)

    def attitude_log(self) -> Iterator[tuple[int, np.ndarray]]:
        """(t_ns, q) at ``attitude_hz`` over the flight: what the robot's gyro/AHRS would log."""
        c = self.cfg
        gyro = np.random.default_rng(c.seed + 4)
        for i in range(int(c.frames / c.fps * c.attitude_hz) + 1):
            t = i / c.attitude_hz
            yield int(round(t * 1e9)), self.reported(t, gyro)


def imu_log(flight: Flight, mount: np.ndarray, convention: str, clock_ms: float,
            rate_hz: float = 200.0) -> tuple[np.ndarray, np.ndarray]:
    """What an IMU mounted so that camera = ``mount`` imu logs (t_ns, q w,x,y,z) from 0.2 s before the flight
    to 0.2 s after it: its world -> IMU attitude (``world_to_body``) or the inverse (``body_to_world``, as
    ROS's ``sensor_msgs/Imu``), its clock ``clock_ms`` ahead of the frames'."""
    t = np.arange(-0.2, flight.cfg.frames / flight.cfg.fps + 0.2, 1 / rate_hz)
    qs = []
    for s in t:
        R = mount.T @ flight.pose(float(s))[1]
        qs.append(quaternion(R if convention == "world_to_body" else R.T))
    return np.round((t + clock_ms / 1000) * 1e9).astype(np.int64), np.array(qs)
