"""Message types. Each is a tagged msgspec Struct; the tag ``flapstitch.<Name>/<version>`` names its schema
version, so a message of the wrong type or version fails to decode with a clear error.

Every stream message carries ``seq`` (0-based input index) and ``stamp_ns`` (capture time). Every stage
emits exactly one stream message per input seq (a frame it could not use still gets one, with a status and
reason), so counting against the end-of-stream message tells a consumer when it has everything.
"""
from __future__ import annotations

from typing import Annotated, Literal

import msgspec

from msgspec import Meta, Struct

MAX_WIDTH = 8192
MAX_HEIGHT = 8192
MAX_PIXELS = 40_000_000
MAX_JPEG_BYTES = 64 << 20

Seq = Annotated[int, Meta(ge=0)]
Stamp = Annotated[int, Meta(ge=0)]
Width = Annotated[int, Meta(ge=1, le=MAX_WIDTH)]
Height = Annotated[int, Meta(ge=1, le=MAX_HEIGHT)]
Finite = Annotated[float, Meta(ge=-1e9, le=1e9, description="finite (no placement is 1e9 px away)")]
Matrix3 = Annotated[list[Finite], Meta(min_length=9, max_length=9)]
Quaternion = Annotated[list[Finite], Meta(min_length=4, max_length=4, description="w, x, y, z")]
Encoding = Literal["mono8", "bgr8", "jpeg"]
FrameStatus = Literal["ok", "unreadable", "dropped", "failed"]
Name = Annotated[str, Meta(min_length=1, max_length=128)]

_CHANNELS = {"mono8": 1, "bgr8": 3}


class Message(Struct, tag_field="type", forbid_unknown_fields=True, kw_only=True):
    """Base of every message; the subclass tag is its schema name and version."""


class Image(Struct, forbid_unknown_fields=True, kw_only=True):
    """An image payload: raw ``mono8``/``bgr8`` rows, or a JPEG. Sizes are checked before any allocation."""

    width: Width
    height: Height
    encoding: Encoding
    data: bytes

    def __post_init__(self) -> None:
        if self.width * self.height > MAX_PIXELS:
            raise ValueError(f"image {self.width}x{self.height} exceeds {MAX_PIXELS} pixels")
        if self.encoding == "jpeg":
            if not 0 < len(self.data) <= MAX_JPEG_BYTES:
                raise ValueError(f"jpeg payload of {len(self.data)} bytes is out of range")
        elif len(self.data) != self.width * self.height * _CHANNELS[self.encoding]:
            raise ValueError(
                f"{self.encoding} {self.width}x{self.height} needs "
                f"{self.width * self.height * _CHANNELS[self.encoding]} bytes, got {len(self.data)}")


class AttitudeWindow(Struct, forbid_unknown_fields=True, kw_only=True):
    """The attitude log's samples around a frame's stamp as logged (the source's convention, no clock offset
    applied): what the register stage estimates an IMU's mounting, convention and clock offset from."""

    dt_ns: Annotated[list[Annotated[int, Meta(ge=-10**9, le=10**9)]], Meta(max_length=4096)]  # sample - stamp
    q: Annotated[list[Quaternion], Meta(max_length=4096)]

    def __post_init__(self) -> None:
        if len(self.dt_ns) != len(self.q) or not self.q:
            raise ValueError("an attitude window has as many times as quaternions, at least one")
        if any(b <= a for a, b in zip(self.dt_ns, self.dt_ns[1:])):
            raise ValueError("an attitude window's times increase")
        if any(not 0.99 <= sum(c * c for c in q) <= 1.01 for q in self.q):
            raise ValueError("an attitude window's quaternions are unit quaternions")


class Frame(Message, tag="flapstitch.Frame/1"):
    """A camera frame (from capture) or a preprocessed one (from denoise, with ``sharpness`` set)."""

    stream: Name
    seq: Seq
    stamp_ns: Stamp
    source: str
    status: FrameStatus = "ok"
    reason: str = ""
    image: Image | None = None
    attitude: Quaternion | None = None
    sharpness: float | None = None
    attitude_log: AttitudeWindow | msgspec.UnsetType = msgspec.UNSET  # with an attitude log: its raw samples

    def __post_init__(self) -> None:
        if (self.status == "ok") != (self.image is not None):
            raise ValueError("a frame has an image exactly when its status is 'ok'")


class Attitude(Message, tag="flapstitch.Attitude/1"):
    """One gyro attitude sample: unit quaternion (w, x, y, z) at ``stamp_ns``."""

    stream: Name
    seq: Seq
    stamp_ns: Stamp
    q: Quaternion


class Registration(Message, tag="flapstitch.Registration/1"):
    """Transform of frame ``seq`` against frame ``reference_seq``: ``H`` (row-major 3x3) maps pixels of
    frame ``seq`` into pixels of the reference frame. ``reference_seq`` is -1 for the first frame. Model
    ``attitude``: the rotation came from the gyro and only scale and translation from the images."""

    seq: Seq
    stamp_ns: Stamp
    reference_seq: Annotated[int, Meta(ge=-1)]
    model: Literal["identity", "translation", "euclidean", "similarity", "affine", "homography", "attitude"]
    H: Matrix3
    status: Literal["ok", "failed"]
    reason: str = ""
    inliers: Annotated[int, Meta(ge=0)] = 0
    blocks: Annotated[int, Meta(ge=0)] = 0
    residual: float = 0.0
    confidence: Annotated[float, Meta(ge=0.0, le=1.0)] = 0.0
    search_points: float = 0.0
    rectifier: Matrix3 | None = None  # model attitude: the gyro's rectifier of frame seq (pixels -> level view)
    # model attitude with an estimated mounting: frame 0's rectifier as the fit reads frame 0's log (frame 0 was
    # registered before the fit; the mosaic levels the flight's placements with it). Absent otherwise.
    first_rectifier: Matrix3 | msgspec.UnsetType = msgspec.UNSET


class FusedFrame(Message, tag="flapstitch.FusedFrame/1"):
    """Frame ``seq`` after clarity fusion with its registered neighbours, carrying its registration."""

    seq: Seq
    stamp_ns: Stamp
    source: str
    status: FrameStatus
    registration: Registration
    reason: str = ""
    image: Image | None = None
    sharpness: float | None = None
    fused_with: list[int] = []

    def __post_init__(self) -> None:
        if (self.status == "ok") != (self.image is not None):
            raise ValueError("a fused frame has an image exactly when its status is 'ok'")


class MosaicUpdate(Message, tag="flapstitch.MosaicUpdate/1"):
    """Where frame ``seq`` went: ``H`` maps its pixels into the reference (frame 0) coordinates of the
    canvas; ``correction_px`` is how far drift correction moved its corners."""

    seq: Seq
    stamp_ns: Stamp
    source: str
    status: Literal["ok", "failed"]
    reason: str = ""
    H: Matrix3 | None = None
    correction_px: float = 0.0
    canvas: Annotated[list[int], Meta(min_length=4, max_length=4, description="x0, y0, x1, y1")] = msgspec.field(
        default_factory=lambda: [0, 0, 0, 0])


class MosaicRevision(Message, tag="flapstitch.MosaicRevision/1"):
    """After frame ``seq`` the keyframe graph moved earlier frames: each of ``frames`` now has placement ``H``
    (row-major, its pixels into the reference coordinates, as in MosaicUpdate), its corners moved by up to
    ``shift_px`` canvas pixels; ``tiles`` canvas tiles were painted again. It supersedes those frames'
    earlier updates and revisions."""

    seq: Seq
    stamp_ns: Stamp
    frames: list[Annotated[int, Meta(ge=0)]]
    H: list[Matrix3]
    shift_px: list[float]
    tiles: Annotated[int, Meta(ge=0)] = 0
    loop_edges: Annotated[int, Meta(ge=0)] = 0
    canvas: Annotated[list[int], Meta(min_length=4, max_length=4, description="x0, y0, x1, y1")] = msgspec.field(
        default_factory=lambda: [0, 0, 0, 0])

    def __post_init__(self) -> None:
        if not len(self.frames) == len(self.H) == len(self.shift_px):
            raise ValueError("a revision needs one H and one shift per frame")


class MosaicPreview(Message, tag="flapstitch.MosaicPreview/1"):
    """A low-resolution JPEG preview of the canvas after frame ``seq``."""

    seq: Seq
    stamp_ns: Stamp
    image: Image
    scale: float


class StageStatus(Message, tag="flapstitch.StageStatus/1"):
    """Heartbeat of one stage instance (operational data: carries wall-clock timings, never replayed)."""

    stage: Name
    instance: Name
    pid: int
    state: Literal["starting", "running", "finished", "stopped"]
    config_hash: str
    counters: dict[str, int]
    ms_p50: float = 0.0
    ms_p95: float = 0.0
    version: str = ""
    impl: str = ""
    config: str = "{}"
    report: dict[str, dict[str, str | float | int]] | msgspec.UnsetType = msgspec.UNSET  # estimates, by topic
    # demand: per upstream stage, the first seq of its stream this instance lacks (-1: a restarted instance
    # that has not decided yet); an upstream instance whose cache no longer holds it computes it again
    needs: dict[str, int] | msgspec.UnsetType = msgspec.UNSET


class ErrorReport(Message, tag="flapstitch.ErrorReport/1"):
    """A rejected input: which key it came on, the seq if it could be read, and what was wrong."""

    stage: Name
    instance: Name
    key: str
    error: str
    seq: int | None = None
    count: int = 1


class FrameTiming(Message, tag="flapstitch.FrameTiming/1"):
    """How long one stage instance worked on one seq (operational data like StageStatus, on its own key
    ``<stage>/<instance>/timing``: wall-clock, so never replayed nor compared by ``replay --verify``)."""

    stage: Name
    instance: Name
    seq: Seq
    stamp_ns: Stamp
    ms: Annotated[float, Meta(ge=0)]


class EndOfStream(Message, tag="flapstitch.EndOfStream/1"):
    """The end of a stage's output stream: ``count`` stream messages (seq 0..count-1) were sent."""

    stage: Name
    instance: Name
    count: Annotated[int, Meta(ge=0)]


ALL_MESSAGES: tuple[type[Message], ...] = (
    Frame, Attitude, Registration, FusedFrame, MosaicUpdate, MosaicRevision, MosaicPreview, StageStatus, ErrorReport,
    EndOfStream, FrameTiming,
)

assert all(isinstance(t.__struct_config__.tag, str) for t in ALL_MESSAGES)
