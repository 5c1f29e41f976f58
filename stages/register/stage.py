"""register stage adapter: pairs each frame with the previous readable one and registers the pair; when that
pair fails it tries up to ``fallback`` earlier frames (a blurred or glitched frame then costs one frame, not
the rest of the chain).

Instances share the work round-robin by seq; each keeps the recent frames so it can compute any pair."""
from __future__ import annotations

import dataclasses
import typing
from collections import deque
from typing import Iterable, Literal

import msgspec
import numpy as np

from pipeline.stage import Output, Stage
from schemas import Frame, Registration
from schemas.messages import Message
from stages.geometry import grey, matrix_list
from stages.imagemsg import image_of
from stages.register.core import (JUDGE, Model, RegisterConfig, attitude_prior, parse_rotation, quaternion_matrix,
                                  rectifier, register_pair, rotation_quaternion, source_seed, warm_up)


def _core_fields() -> list[tuple[str, typing.Any, typing.Any]]:
    """The core's RegisterConfig fields but its judge's thresholds, with their types and defaults."""
    hints = typing.get_type_hints(RegisterConfig)
    return [(f.name, hints[f.name], f.default) for f in dataclasses.fields(RegisterConfig) if f.name not in JUDGE]


CoreParams = msgspec.defstruct("CoreParams", _core_fields())


class RegisterParams(CoreParams, forbid_unknown_fields=True):
    """The core's options first (``RegisterConfig``: search, criterion, block, range, model, threshold, ...,
    features; their defaults are defined there only), then the stage's own. The field order is the encoding,
    which seeds RANSAC: new fields go last."""

    model: Literal[Model, "attitude"] = RegisterConfig.model
    fallback: int = 3
    focal_px: float = 0.0          # > 0: predict from the frames' attitude (camera focal length, pixels)
    # model "attitude": rotation from the gyro, scale and translation from the blocks (needs focal_px);
    # a frame without attitude falls back to a homography (counted as no_attitude)
    attitude_frame: Literal["world_to_camera", "camera_to_world"] = "world_to_camera"
    imu_to_camera: str = ""        # the IMU's mounting: a quaternion w,x,y,z or an axis map like x=y,y=x,z=-z

    def __post_init__(self) -> None:
        if self.block < 4 or self.range < 1:
            raise ValueError("register.block must be >= 4 and register.range >= 1")
        if self.fallback < 0:
            raise ValueError("register.fallback must be >= 0")
        if self.imu_to_camera:
            parse_rotation(self.imu_to_camera)
        if self.model == "attitude" and self.focal_px <= 0:
            raise ValueError("register.model=attitude needs the camera's focal length: set register.focal_px")


def core_config(params: RegisterParams) -> RegisterConfig:
    """The pure core's configuration from the stage parameters."""
    values = {name: getattr(params, name) for name in CoreParams.__struct_fields__}
    if values["model"] == "attitude":  # the core fits it given rectifiers; without attitude: a homography
        values["model"] = "homography"
    return RegisterConfig(**values)


def seed_of(params: RegisterParams, source: str) -> int:
    """RANSAC seed of a pair: from the configuration and the current frame's source identity only (see
    ``source_seed``): a replay gets the same draws, and so does a good frame whatever bad files sort before it."""
    return source_seed(source, msgspec.json.encode(params))


def _registration(frame_seq: int, stamp: int, ref_seq: int, H: np.ndarray | None, status: str, reason: str,
                  model: str, **extra) -> Registration:
    H = np.eye(3) if H is None else H
    return Registration(seq=frame_seq, stamp_ns=stamp, reference_seq=ref_seq, model=model,
                        H=matrix_list(H), status=status, reason=reason, **extra)


class RegisterStage(Stage):
    name = "register"
    Params = RegisterParams
    inputs = {"frame": Frame}
    outputs = {"registration": Registration}
    stream_output = "registration"
    shardable = True

    def __init__(self, params: RegisterParams, ctx) -> None:
        super().__init__(params, ctx)
        self.cfg = core_config(params)
        warm_up(self.cfg)
        self.mount = parse_rotation(params.imu_to_camera) if params.imu_to_camera else None
        self.history: deque[tuple[int, np.ndarray, list[float] | None]] = deque(maxlen=1 + params.fallback)

    @classmethod
    def memory(cls, params: RegisterParams) -> int:
        """The pair and its fallbacks reach back over the last readable frames: a generous bound."""
        return 8 * (1 + params.fallback)

    def failed(self, seq: int, inputs: dict[str, Message], reason: str) -> Registration:
        self.count("failed")
        stamp = inputs["frame"].stamp_ns if "frame" in inputs else 0
        return _registration(seq, stamp, self.history[-1][0] if self.history else -1, None, "failed", reason,
                             "identity")

    def observe(self, seq: int, inputs: dict[str, Message]) -> None:
        self._take(seq, inputs["frame"])

    def _take(self, seq: int, frame: Frame) -> tuple[np.ndarray, list[float] | None, list]:
        """The frame's grey pixels and camera attitude, and the earlier frames to pair it with (newest
        first); the frame joins the history."""
        cur = grey(image_of(frame))
        q = frame.attitude
        if q is not None and self.mount is not None:  # the IMU's attitude -> the camera's
            R = quaternion_matrix(np.asarray(q))
            R = self.mount @ R if self.params.attitude_frame == "world_to_camera" else R @ self.mount.T
            q = [float(v) for v in rotation_quaternion(R)]
        refs = list(reversed(self.history))
        self.history.append((seq, cur, q))
        return cur, q, refs

    def process(self, seq: int, inputs: dict[str, Message]) -> Iterable[Output]:
        frame = inputs["frame"]
        stamp = frame.stamp_ns
        cur, q, refs = self._take(seq, frame)
        if not refs:
            p = self.params
            rect = rectifier(np.asarray(q), p.focal_px, cur.shape, p.attitude_frame == "world_to_camera") \
                if p.model == "attitude" and q is not None else None
            yield "registration", _registration(seq, stamp, -1, None, "ok", "first frame", "identity",
                                                confidence=1.0,
                                                rectifier=None if rect is None else matrix_list(rect))
            return
        tried, first = [], None
        if self.params.model == "attitude" and q is None:
            self.count("no_attitude")  # frames registered by a homography for want of their attitude
        for ref_seq, ref, q_ref in refs:
            if ref.shape != cur.shape:
                tried.append(f"vs {ref_seq}: frame size changed")
                continue
            prior = rect = None
            p = self.params
            if p.focal_px > 0 and q is not None and q_ref is not None:
                w2c = p.attitude_frame == "world_to_camera"
                prior = attitude_prior(np.asarray(q_ref), np.asarray(q), p.focal_px, cur.shape, w2c)
                self.count("attitude_priors")
                if p.model == "attitude":
                    rect = (rectifier(np.asarray(q_ref), p.focal_px, cur.shape, w2c),
                            rectifier(np.asarray(q), p.focal_px, cur.shape, w2c))
            seed = seed_of(p, frame.source or f"#{seq}")
            res = register_pair(ref, cur, self.cfg, seed=seed, prior=prior, rectify=rect)
            if res.status != "ok" and prior is not None:  # a gyro must never make a pair fail: ask the images
                free = register_pair(ref, cur, self.cfg, seed=seed)
                if free.status == "ok":
                    self.count("gyro_ignored")
                    res, rect = free, None
            if res.status == "ok":
                if tried:
                    self.count("fallbacks")
                if res.method == "features":
                    self.count("feature_fits")
                yield "registration", self._result(seq, stamp, ref_seq, res, "", rect[1] if rect else None)
                return
            tried.append(f"vs {ref_seq}: {res.reason}")
            first = first or res
        self.count("failed")
        self.count(f"rejected_{first.kind or 'unknown'}" if first else "rejected_size_changed")
        yield "registration", self._result(seq, stamp, refs[0][0], res if refs[0][1].shape == cur.shape else None,
                                           "; ".join(tried))

    def _result(self, seq: int, stamp: int, ref_seq: int, res, reason: str, rectifier: np.ndarray | None = None
                ) -> Registration:
        if res is None:
            return _registration(seq, stamp, ref_seq, None, "failed", reason, "identity")
        return _registration(seq, stamp, ref_seq, res.H, "failed" if reason else "ok", reason,
                             "attitude" if rectifier is not None else self.cfg.model,
                             rectifier=None if rectifier is None else matrix_list(rectifier),
                             inliers=res.inliers, blocks=res.blocks, residual=res.residual,
                             confidence=res.confidence, search_points=res.search_points)
