"""Property-based fuzzing of every stage input (hypothesis): truncated, oversized, out-of-range (nan in a
transform), type-confused, wrong-version and random payloads on each stage's subscribed keys, while a real
run goes on (real router, real stage processes). No stage crashes, each bad message yields one error report
from each stage that takes its key, and the run's outputs equal a clean run's (a stage that crashed would
end the run: run_pipeline raises)."""
from __future__ import annotations

import copy
import time
from pathlib import Path

import cv2
import msgspec
import numpy as np
import pytest
import zenoh
from hypothesis import HealthCheck, Phase, given, settings, strategies as st

from conftest import SAMPLE
from pipeline.keys import Namespace
from pipeline.stitch import Watch, run_pipeline
from schemas import (DecodeError, EndOfStream, Frame, FusedFrame, MosaicUpdate, Registration, StageStatus, decode,
                     encode)
from stages.imagemsg import from_array
from pipeline.graph import load as load_graph

FRAMES = 16
HALF = FRAMES // 2


def sample_frames() -> list[Frame]:
    cap = cv2.VideoCapture(str(SAMPLE))
    out = []
    for seq in range(FRAMES):
        ok, img = cap.read()
        assert ok
        out.append(Frame(stream="cam0", seq=seq, stamp_ns=seq * 40_000_000, source=f"sample#{seq}",
                         image=from_array(img)))
    return out


GRAPH = load_graph()
DOWNSTREAM = [n.name for n in GRAPH.nodes if n.inputs]


def takers() -> dict[str, list[str]]:
    """Each subscribed key (``stage/output``, ends of stream included) -> the stages that take it."""
    out: dict[str, list[str]] = {}
    for node in GRAPH.nodes:
        stage = node.name
        for inp in node.inputs:
            for key in (f"{inp.stage}/{inp.output}", f"{inp.stage}/eos"):
                if stage not in out.setdefault(key, []):
                    out[key].append(stage)
    return out


TAKERS = takers()
TYPES = {"capture/frame": Frame, "denoise/frame": Frame, "register/registration": Registration,
         "fuse/frame": FusedFrame}
TINY = np.zeros((40, 48, 3), np.uint8)
def builtins(msg: msgspec.Struct) -> dict:
    return msgspec.to_builtins(msg, builtin_types=(bytes,))


GOOD = {  # a valid message of each input type, as plain data to bend
    Frame: builtins(Frame(stream="cam0", seq=3, stamp_ns=1, source="x", image=from_array(TINY))),
    Registration: builtins(Registration(seq=3, stamp_ns=1, reference_seq=2, model="translation",
                                                   H=[1.0, 0, 2, 0, 1, 0, 0, 0, 1], status="ok")),
    FusedFrame: builtins(FusedFrame(
        seq=3, stamp_ns=1, source="x", status="ok", image=from_array(TINY),
        registration=Registration(seq=3, stamp_ns=1, reference_seq=2, model="translation",
                                  H=[1.0, 0, 2, 0, 1, 0, 0, 0, 1], status="ok"))),
    EndOfStream: builtins(EndOfStream(stage="x", instance="0", count=3)),
}
OTHERS = [EndOfStream(stage="x", instance="0", count=1), MosaicUpdate(seq=1, stamp_ns=1, source="x", status="failed"),
          StageStatus(stage="x", instance="0", pid=1, state="running", config_hash="h", counters={})]


def expected_type(key: str) -> type:
    return EndOfStream if key.endswith("/eos") else TYPES[key]


def is_bad(payload: bytes, key: str) -> bool:
    try:
        decode(payload, expected_type(key))
    except DecodeError:
        return True
    return False


@st.composite
def bad_payload(draw, key: str) -> bytes:
    """One payload that must be rejected on ``key``."""
    good = GOOD[expected_type(key)]
    kind = draw(st.sampled_from(["random", "truncated", "oversized", "out-of-range", "type-confused",
                                 "wrong-version"]))
    if kind == "random":
        data = draw(st.binary(min_size=0, max_size=300))
    elif kind == "truncated":
        full = msgspec.msgpack.encode(good)
        data = full[: draw(st.integers(0, len(full) - 1))]
    elif kind == "oversized":
        msg = copy.deepcopy(good)
        if "image" in msg:
            choice = draw(st.sampled_from(["width", "height", "data"]))
            msg["image"][choice] = (draw(st.integers(8193, 2 ** 40)) if choice != "data" else
                                    msg["image"]["data"] + bytes(draw(st.integers(1, 64))))
        elif "H" in msg:
            msg["H"] = msg["H"] + [0.0] * draw(st.integers(1, 40))
        else:
            msg["stage"] = "x" * draw(st.integers(129, 5000))
        data = msgspec.msgpack.encode(msg)
    elif kind == "out-of-range":  # a non-finite transform or attitude, a negative count
        msg = copy.deepcopy(good)
        bad = draw(st.sampled_from([float("nan"), float("inf"), -float("inf"), 1e300]))
        H = msg["H"] if "H" in msg else msg["registration"]["H"] if "registration" in msg else None
        if H is not None:
            H[draw(st.integers(0, 8))] = bad
        elif "image" in msg:
            msg["attitude"] = [bad, 0.0, 0.0, 0.0]
        else:
            msg["count"] = draw(st.integers(-2 ** 40, -1))
        data = msgspec.msgpack.encode(msg)
    elif kind == "type-confused":
        if draw(st.booleans()):
            other = [m for m in OTHERS if not isinstance(m, expected_type(key))]
            data = encode(draw(st.sampled_from(other)))
        else:  # a field of the wrong type
            name = draw(st.sampled_from(sorted(k for k in good if k != "type")))
            data = msgspec.msgpack.encode(dict(good, **{name: draw(st.sampled_from(["seven", [1, 2], {"a": 1}, None
                                                                                    if name != "reason" else 3]))}))
    else:
        data = msgspec.msgpack.encode(dict(good, type=good["type"].rsplit("/", 1)[0] + "/" + str(draw(
            st.integers(2, 99)))))
    return data


@st.composite
def attack(draw) -> list[tuple[str, bytes]]:
    """Bad payloads on every subscribed key, a few each."""
    out = []
    for key in sorted(TAKERS):
        for _ in range(draw(st.integers(1, 4))):
            out.append((key, draw(bad_payload(key).filter(lambda p, k=key: is_bad(p, k)))))
    return out


def run(out: Path, ns: Namespace, payloads: list[tuple[str, bytes]]) -> dict:
    """The sample's first frames through the real stages; the bad payloads go in after half of them, and the
    rest only once every stage taking a bad payload has reported it."""
    frames = sample_frames()
    reports = sum(len(TAKERS[key]) for key, _ in payloads)

    def feed(session: zenoh.Session, watch: Watch) -> None:
        def put(key: str, data: bytes) -> None:
            session.put(key, data, congestion_control=zenoh.CongestionControl.BLOCK)
        for f in frames[:HALF]:
            put(ns.key("capture", "frame"), encode(f))
        for key, data in payloads:
            put(ns.key(*key.split("/")), data)
        deadline = time.monotonic() + 60
        while watch.errors < reports and time.monotonic() < deadline:
            time.sleep(0.02)
        for f in frames[HALF:]:
            put(ns.key("capture", "frame"), encode(f))
        put(ns.key("capture", "eos"), encode(EndOfStream(stage="capture", instance="0", count=FRAMES)))

    values = {s: {} for s in DOWNSTREAM}
    values["mosaic"] = {"output_dir": str(out)}
    return run_pipeline(values, out, ns=ns, label="fuzz", expected=FRAMES, record="off", feed=feed, timeout_s=120)


@pytest.fixture(scope="module")
def clean(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("clean")
    summary = run(out, Namespace("fuzz-clean", "main"), [])
    assert summary["errors_reported"] == 0 and summary["frames_placed"] == FRAMES
    return out


RUNS = iter(range(1000))


@settings(max_examples=4, deadline=None, derandomize=True, phases=[Phase.generate],
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow,
                                 HealthCheck.filter_too_much, HealthCheck.data_too_large])
@given(payloads=attack())
def test_bad_payloads_on_every_input_are_reported_once_and_change_nothing(clean, tmp_path, payloads):
    i = next(RUNS)
    out = tmp_path / f"fuzzed{i}"
    summary = run(out, Namespace(f"fuzz-{i}", "main"), payloads)
    per_stage = {s: sum(s in TAKERS[k] for k, _ in payloads) for s in DOWNSTREAM}
    rejected = {k.split("/")[0]: v["counters"]["rejected"] for k, v in summary["stages"].items()}
    assert rejected == per_stage, payloads
    assert summary["errors_reported"] == sum(per_stage.values())
    assert (out / "transforms.jsonl").read_bytes() == (clean / "transforms.jsonl").read_bytes()
    assert np.array_equal(cv2.imread(str(out / "mosaic.png")), cv2.imread(str(clean / "mosaic.png")))
