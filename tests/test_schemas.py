"""The wire contract: round trips, validation with clear errors, size limits, JSON Schemas that a plain
client can use."""
from __future__ import annotations

import json

import msgspec
import numpy as np
import pytest

from schemas import DecodeError, EndOfStream, Frame, Registration, StageStatus, decode, decode_any, encode
from schemas.codec import MESSAGE_TYPES, json_schema, peek
from stages.imagemsg import ImageError, from_array, jpeg_size, to_array


def test_frame_round_trip_with_real_pixels(sample_frames):
    img = sample_frames[3]
    f = Frame(stream="cam0", seq=3, stamp_ns=120_000_000, source="x#3", image=from_array(img),
              attitude=[1.0, 0.0, 0.0, 0.0])
    back = decode(encode(f), Frame)
    assert back == f
    assert np.array_equal(to_array(back.image), img)
    assert peek(encode(f)).seq == 3 and decode_any(encode(f)) == f


def test_every_type_has_a_versioned_tag_and_a_json_schema():
    assert {t.split("/")[0].split(".")[1] for t in MESSAGE_TYPES} >= {
        "Frame", "Attitude", "Registration", "FusedFrame", "MosaicUpdate", "StageStatus", "ErrorReport", "EndOfStream"}
    for tag, t in MESSAGE_TYPES.items():
        assert tag.startswith("flapstitch.") and tag.endswith("/1")
        schema = json.loads(json_schema(t))
        assert "$ref" in schema or "properties" in schema


def test_wrong_type_is_named():
    eos = encode(EndOfStream(stage="denoise", instance="0", count=3))
    with pytest.raises(DecodeError, match="flapstitch.Registration/1"):
        decode(eos, Registration)


@pytest.mark.parametrize("change, words", [
    ({"seq": -1}, "$.seq"),
    ({"extra_field": 1}, "extra_field"),
    ({"image": {"width": 9000, "height": 10, "encoding": "mono8", "data": b""}}, "$.image.width"),
    ({"image": {"width": 10, "height": 10, "encoding": "mono8", "data": b"\0" * 99}}, "needs 100 bytes"),
    ({"image": {"width": 10, "height": 10, "encoding": "rgb16", "data": b""}}, "$.image.encoding"),
])
def test_invalid_frames_fail_with_the_field_named(change, words):
    base = {"type": "flapstitch.Frame/1", "stream": "cam0", "seq": 0, "stamp_ns": 0, "source": "s"}
    with pytest.raises(DecodeError) as exc:
        decode(msgspec.msgpack.encode({**base, **change}), Frame)
    assert words in str(exc.value)


def test_a_jpeg_that_lies_about_its_size_is_refused_before_decoding(sample_frames):
    img = from_array(sample_frames[0], "jpeg")
    assert jpeg_size(img.data) == (320, 240)
    lying = msgspec.structs.replace(img, width=32, height=24)
    with pytest.raises(ImageError, match="header says 320x240"):
        to_array(lying)
    with pytest.raises(ImageError, match="no frame header"):
        to_array(msgspec.structs.replace(img, data=b"\xff\xd8garbage"))


def test_status_decodes_with_plain_msgpack_and_its_schema():
    st = StageStatus(stage="register", instance="0", pid=1, state="running", config_hash="ab", counters={"x": 1})
    plain = msgspec.msgpack.decode(encode(st))  # what a client without this project sees
    assert plain["type"] == "flapstitch.StageStatus/1" and plain["counters"] == {"x": 1}
    schema = json.loads(json_schema(StageStatus))
    props = schema["$defs"]["StageStatus"]["properties"]
    assert set(plain) <= set(props)
