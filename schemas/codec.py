"""Encoding and validated decoding of messages (msgpack on the wire, JSON Schema for the recorder)."""
from __future__ import annotations

import json
from functools import lru_cache
from typing import TypeVar, Union

import msgspec

from schemas.messages import ALL_MESSAGES, Message

T = TypeVar("T", bound=Message)

MESSAGE_TYPES: dict[str, type[Message]] = {t.__struct_config__.tag: t for t in ALL_MESSAGES}
_ENCODER = msgspec.msgpack.Encoder()
_ANY = msgspec.msgpack.Decoder(Union[ALL_MESSAGES])  # type: ignore[valid-type]


class DecodeError(ValueError):
    """A payload that is not a valid message of the expected type."""


class Header(msgspec.Struct):
    """The fields every recorder needs, read without validating the whole message."""

    type: str = ""
    seq: int = 0
    stamp_ns: int = 0


_HEADER = msgspec.msgpack.Decoder(Header)


def encode(msg: Message) -> bytes:
    """Serialise a message to msgpack."""
    return _ENCODER.encode(msg)


@lru_cache(maxsize=None)
def _decoder(t: type[Message]) -> msgspec.msgpack.Decoder:
    return msgspec.msgpack.Decoder(t)


def decode(data: bytes, t: type[T]) -> T:
    """Decode and validate ``data`` as a ``t``; raise DecodeError saying what is wrong."""
    try:
        return _decoder(t).decode(data)
    except (msgspec.ValidationError, msgspec.DecodeError) as exc:
        raise DecodeError(f"not a valid {t.__struct_config__.tag}: {exc}") from None


def decode_any(data: bytes) -> Message:
    """Decode any known message type by its tag."""
    try:
        return _ANY.decode(data)
    except (msgspec.ValidationError, msgspec.DecodeError) as exc:
        raise DecodeError(f"not a valid flapstitch message: {exc}") from None


def peek(data: bytes) -> Header:
    """The type tag, seq and stamp of a payload (zeros where absent); DecodeError if not msgpack."""
    try:
        return _HEADER.decode(data)
    except (msgspec.ValidationError, msgspec.DecodeError) as exc:
        raise DecodeError(f"not a msgpack message: {exc}") from None


@lru_cache(maxsize=None)
def json_schema(t: type[Message]) -> bytes:
    """The JSON Schema (draft 2020-12) of a message type, self-contained, as UTF-8 bytes."""
    schema = msgspec.json.schema(t)
    return json.dumps(schema, sort_keys=True).encode()
