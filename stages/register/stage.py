"""register stage adapter: pairs each frame with the previous readable one and registers the pair; when that
pair fails it tries up to ``fallback`` earlier frames (a blurred or glitched frame then costs one frame, not
the rest of the chain).

With a gyro (``focal_px``) whose mounting is not given (``imu_to_camera`` empty) and frames that carry their
attitude log's samples, the mounting, convention and clock offset are estimated from the first frames
(``stages.register.handeye``): until the fit is confident the frames are registered without the gyro, after
it with the gyro as the fit reads it, each such registration carrying frame 0's rectifier as the fit reads
frame 0's log window (``first_rectifier``: the mosaic levels the flight with it). Every instance registers those
first pairs itself (``observe``), so the estimate, and the seq it is adopted at, are the same for any number of
instances.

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
from stages.register import handeye
from stages.register.core import (JUDGE, Model, PairResult, Prepared, RegisterConfig, attitude_prior,
                                  parse_rotation, prepare, quaternion_matrix, rectifier, register_pair,
                                  rotation_quaternion, source_seed, warm_up)

FIT_FIRST = 16      # pairs before the first mounting fit; then one fit every FIT_EVERY pairs
FIT_EVERY = 4
GYRO_DISAGREE_DEG = 1.0  # a registration whose rotation is this far from the gyro's is redone without it
FIT_EVIDENCE = 18.0  # a fit is used once its likelihood ratio over every other mounting and convention is
# e^18 (Ville: a wrong one gets there with chance under 47 e^-18 = 7e-7 per flight) in two fits running
FIT_MAX_MEDIAN_DEG = 1.0  # and the gyro explains the visual rotations to 1 deg (median; 0.1-0.4 simulated)
FIT_PAIRS = 150     # no confident fit from this many pairs: the gyro stays unused (counted gyro_unconfirmed)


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
    imu_to_camera: str = ""        # the IMU's mounting: a quaternion w,x,y,z or an axis map like x=y,y=x,z=-z;
    # empty, with an attitude log: mounting, convention and clock offset estimated from the first frames

    def __post_init__(self) -> None:
        if self.block < 4 or self.range < 1:
            raise ValueError("register.block must be >= 4 and register.range >= 1")
        if self.fallback < 0:
            raise ValueError("register.fallback must be >= 0")
        if self.imu_to_camera:
            parse_rotation(self.imu_to_camera)
        if not 0 <= self.focal_px < 1e6:
            raise ValueError(f"register.focal_px={self.focal_px:g}: give the camera's focal length in pixels "
                             "(> 0), or 0 if it is unknown")
        if self.model == "attitude" and self.focal_px == 0:
            raise ValueError("register.model=attitude needs the camera's focal length: set register.focal_px")


def core_config(params: RegisterParams) -> RegisterConfig:
    """The pure core's configuration from the stage parameters."""
    values = {name: getattr(params, name) for name in CoreParams.__struct_fields__}
    if values["model"] == "attitude":  # the core fits it given rectifiers; without attitude: a homography
        values["model"] = "homography"
    return RegisterConfig(**values)


Window = tuple[np.ndarray, np.ndarray]  # a frame's attitude log samples: (t - stamp ns, q as logged)


def estimates(params: RegisterParams) -> bool:
    """Whether the stage estimates the gyro's mounting (when the frames carry their attitude log)."""
    return params.focal_px > 0 and not params.imu_to_camera


GYRO_FIELDS = ("focal_px", "attitude_frame", "imu_to_camera")  # with ``model``: what only the gyro reads


def seed_of(params: RegisterParams, source: str, gyro: bool = False) -> int:
    """RANSAC seed of a pair: from the configuration and the current frame's source identity only (see
    ``source_seed``): a replay gets the same draws, and so does a good frame whatever bad files sort before it.
    A pair registered without the frames' attitude (``gyro`` false) is salted without the gyro's parameters
    (``model=attitude`` counting as the homography the core then fits): a frame the gyro does not reach (before
    its log starts, before its mounting is adopted) is registered with the very draws of the flight without the
    gyro, so a gyro can only change what it sees."""
    if not gyro:
        plain = RegisterParams()
        params = msgspec.structs.replace(params, model=core_config(params).model,
                                         **{name: getattr(plain, name) for name in GYRO_FIELDS})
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
        # (seq, grey prepared, camera attitude, stamp, attitude log window or None), oldest first
        self.history: deque[tuple[int, Prepared, list[float] | None, int, Window | None]] = \
            deque(maxlen=1 + params.fallback)
        self.log: dict[int, list[float]] = {}       # the gyro log's samples seen so far (estimating)
        self.pairs: list[tuple[int, int, np.ndarray]] = []  # consecutive frames' stamps and free registration
        self.fit: handeye.Mounting | None = None
        self.candidate: handeye.Mounting | None = None  # the last fit, if confident: the next must agree
        self.fit_seq = -1                           # the first seq registered with the fit
        self.first: Window | None = None            # the first frame's log window (estimating) ...
        self.first_rect: np.ndarray | None = None   # ... and its rectifier, read by the fit once adopted

    @classmethod
    def memory(cls, params: RegisterParams) -> int | None:
        """The pair and its fallbacks reach back over the last readable frames: a generous bound; but a gyro
        whose mounting is estimated makes every later pair depend on the first frames (checkpointed)."""
        return None if estimates(params) else 8 * (1 + params.fallback)

    def failed(self, seq: int, inputs: dict[str, Message], reason: str) -> Registration:
        self.count("failed")
        stamp = inputs["frame"].stamp_ns if "frame" in inputs else 0
        return _registration(seq, stamp, self.history[-1][0] if self.history else -1, None, "failed", reason,
                             "identity")

    def observe(self, seq: int, inputs: dict[str, Message]) -> None:
        self._take(seq, inputs["frame"])

    def _take(self, seq: int, frame: Frame) -> tuple[Prepared, list[float] | None, list, PairResult | None]:
        """The frame's grey pixels (prepared for registration) and camera attitude, the earlier frames to pair
        it with (newest first), and,
        while the gyro's mounting is being estimated, the pair with the newest one registered without the
        gyro (the estimate's input); the frame joins the history."""
        cur = prepare(grey(image_of(frame)), self.cfg)  # once: it is the reference of the next frame too
        window = None
        if estimates(self.params) and frame.attitude_log is not msgspec.UNSET:
            window = (np.asarray(frame.attitude_log.dt_ns, np.int64), np.asarray(frame.attitude_log.q, float))
        q = frame.attitude if window is None else self._camera(frame.stamp_ns, window)
        if window is None and q is not None and self.mount is not None:  # the IMU's attitude -> the camera's
            R = quaternion_matrix(np.asarray(q))
            R = self.mount @ R if self.params.attitude_frame == "world_to_camera" else R @ self.mount.T
            q = [float(v) for v in rotation_quaternion(R)]
        refs = list(reversed(self.history))
        if not refs:  # the flight's frame 0 (the mosaic's): kept so the fit can read its attitude once adopted
            self.first = window
        self.history.append((seq, cur, q, frame.stamp_ns, window))
        free = None
        if window is not None and self.fit is None and len(self.pairs) < FIT_PAIRS:
            free = self._learn(seq, frame, cur, window, refs)
        return cur, q, refs, free

    def _camera(self, stamp: int, window: Window) -> list[float] | None:
        """The camera's world -> camera attitude at ``stamp`` from the frame's log window, by the fit (None
        before there is one)."""
        if self.fit is None:
            return None
        qi = handeye.slerp_at(window[0], window[1], np.array([-int(round(self.fit.offset_ms * 1e6))]))[0]
        R = quaternion_matrix(qi)
        if self.fit.convention == "body_to_world":
            R = R.T
        return [float(v) for v in rotation_quaternion(self.fit.imu_to_camera @ R)]

    def _learn(self, seq: int, frame: Frame, cur: Prepared, window: Window, refs: list) -> PairResult | None:
        """Register the frame against the previous one without the gyro, keep the pair and the log's samples,
        and fit the mounting when it is time; a confident fit is used from the next seq on (the history's
        attitudes are read by it). Returns the free registration (the pair ``process`` tries first)."""
        stamp = frame.stamp_ns
        for dt, q in zip(window[0].tolist(), window[1].tolist()):
            self.log.setdefault(stamp + dt, q)
        if not refs or refs[0][1].grey.shape != cur.grey.shape or refs[0][4] is None:
            return None
        res = register_pair(refs[0][1], cur, self.cfg, seed=seed_of(self.params, frame.source or f"#{seq}"))
        if res.status != "ok":
            return res
        self.pairs.append((refs[0][3], stamp, res.H))
        n = len(self.pairs)
        if n >= FIT_FIRST and (n - FIT_FIRST) % FIT_EVERY == 0:
            t = np.array(sorted(self.log), np.int64)
            fit = handeye.estimate(self.pairs, t, np.array([self.log[k] for k in t.tolist()]), self.params.focal_px,
                                   cur.grey.shape)
            limits = FIT_EVIDENCE, FIT_MAX_MEDIAN_DEG
            why = fit.why_not(*limits) if fit else "too few pairs turned the camera"
            seen, self.candidate = self.candidate, None if why else fit
            if not why and not (seen and seen.agrees(fit)):
                why = "confident once: waiting for the next fit to agree"
            if not why:
                self.fit, self.fit_seq = fit, seq + 1
                self.log, self.pairs = {}, []
                self.history = deque(((s_, g, self._camera(st, w) if w is not None else q, st, w)
                                      for s_, g, q, st, w in self.history), maxlen=self.history.maxlen)
                self.reports["gyro"] = fit.report(seq + 1)
                if self.first is not None:
                    self.first_rect = rectifier(np.asarray(self._camera(0, self.first)), self.params.focal_px,
                                                cur.grey.shape)
            else:  # the latest attempt, and why the gyro is not used yet
                self.reports["gyro"] = dict(fit.report(-1) if fit else {"adopted_seq": -1, "pairs": n}, why=why)
                if n + FIT_EVERY > FIT_PAIRS:
                    self.count("gyro_unconfirmed")
        return res

    def process(self, seq: int, inputs: dict[str, Message]) -> Iterable[Output]:
        frame = inputs["frame"]
        stamp = frame.stamp_ns
        prepared, q, refs, learned = self._take(seq, frame)
        cur = prepared.grey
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
        for ref_seq, ref, q_ref, _, _ in refs:
            if ref.grey.shape != cur.shape:
                tried.append(f"vs {ref_seq}: frame size changed")
                continue
            prior = rect = None
            p = self.params
            if p.focal_px > 0 and q is not None and q_ref is not None:
                w2c = p.attitude_frame == "world_to_camera" or self.fit is not None  # the fit's: world -> camera
                prior = attitude_prior(np.asarray(q_ref), np.asarray(q), p.focal_px, cur.shape, w2c)
                self.count("attitude_priors")
                if p.model == "attitude":
                    rect = (rectifier(np.asarray(q_ref), p.focal_px, cur.shape, w2c),
                            rectifier(np.asarray(q), p.focal_px, cur.shape, w2c))
            seed = seed_of(p, frame.source or f"#{seq}", prior is not None)
            if learned is not None and ref_seq == refs[0][0] and prior is None:
                res = learned  # registered already, for the mounting estimate
            else:
                res = register_pair(ref, prepared, self.cfg, seed=seed, prior=prior, rectify=rect)
            if res.status != "ok" and prior is not None:  # a gyro must never make a pair fail: ask the images
                free = register_pair(ref, prepared, self.cfg, seed=seed)
                if free.status == "ok":
                    self.count("gyro_ignored")
                    res, rect = free, None
            if res.status == "ok" and prior is not None and rect is None and \
                    self._disagreement(res.H, q_ref, q, w2c, cur.shape) > GYRO_DISAGREE_DEG:
                alone = register_pair(ref, prepared, self.cfg, seed=seed)  # the images say otherwise: ask them alone
                if alone.status == "ok":
                    self.count("gyro_disagreed")
                    res = alone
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
        yield "registration", self._result(seq, stamp, refs[0][0], res if refs[0][1].grey.shape == cur.shape else None,
                                           "; ".join(tried))

    def _disagreement(self, H: np.ndarray, q_ref, q_cur, w2c: bool, shape: tuple[int, int]) -> float:
        """Degrees between the camera's rotation read off registration ``H`` and the gyro's."""
        A, B = quaternion_matrix(np.asarray(q_ref)), quaternion_matrix(np.asarray(q_cur))
        if not w2c:
            A, B = A.T, B.T
        V = handeye.visual_rotation(H, self.params.focal_px, shape)
        return float(np.degrees(np.linalg.norm(handeye.rotvec(V @ (A @ B.T).T))))

    def _result(self, seq: int, stamp: int, ref_seq: int, res, reason: str, rectifier: np.ndarray | None = None
                ) -> Registration:
        if res is None:
            return _registration(seq, stamp, ref_seq, None, "failed", reason, "identity")
        return _registration(seq, stamp, ref_seq, res.H, "failed" if reason else "ok", reason,
                             "attitude" if rectifier is not None else self.cfg.model,
                             rectifier=None if rectifier is None else matrix_list(rectifier),
                             **({} if rectifier is None or self.first_rect is None else
                                {"first_rectifier": matrix_list(self.first_rect)}),
                             inliers=res.inliers, blocks=res.blocks, residual=res.residual,
                             confidence=res.confidence, search_points=res.search_points)
