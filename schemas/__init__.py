"""The wire contract of flapstitch: versioned msgspec message types, their codec and JSON Schemas."""
from schemas.messages import (
    MAX_HEIGHT, MAX_PIXELS, MAX_WIDTH, Attitude, EndOfStream, ErrorReport, Frame, FrameTiming, FusedFrame,
    Image, MosaicPreview, MosaicUpdate, Registration, StageStatus,
)
from schemas.codec import DecodeError, MESSAGE_TYPES, decode, decode_any, encode, json_schema, peek

__all__ = [
    "MAX_HEIGHT", "MAX_PIXELS", "MAX_WIDTH", "Attitude", "EndOfStream", "ErrorReport", "Frame", "FrameTiming", "FusedFrame",
    "Image", "MosaicPreview", "MosaicUpdate", "Registration", "StageStatus", "DecodeError", "MESSAGE_TYPES",
    "decode", "decode_any", "encode", "json_schema", "peek",
]
