"""Mosaic previews as ``foxglove.CompressedImage`` (protobuf, the published Foxglove schema package), so a
recording opens in Foxglove with the growing mosaic in an Image panel; and the same channels live, through
the Foxglove SDK's WebSocket server (``flapstitch view --foxglove PORT``)."""
from __future__ import annotations

import threading
import time

from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from google.protobuf.descriptor import FileDescriptor
from google.protobuf.descriptor_pb2 import FileDescriptorSet

from pipeline.errors import UserError
from schemas import MESSAGE_TYPES, DecodeError, MosaicPreview, decode, json_schema, peek

SCHEMA_NAME = CompressedImage.DESCRIPTOR.full_name  # "foxglove.CompressedImage"
TOPIC_SUFFIX = "/foxglove"


def descriptor_set() -> bytes:
    """The schema as MCAP wants it for protobuf: a FileDescriptorSet of the file and its dependencies."""
    fds = FileDescriptorSet()
    seen: set[str] = set()

    def add(fd: FileDescriptor) -> None:
        if fd.name in seen:
            return
        seen.add(fd.name)
        for dep in fd.dependencies:
            add(dep)
        fd.CopyToProto(fds.file.add())

    add(CompressedImage.DESCRIPTOR.file)
    return fds.SerializeToString()


def compressed_image(preview: MosaicPreview, frame_id: str = "mosaic") -> bytes:
    """A preview (JPEG) as a serialised foxglove.CompressedImage stamped with its capture time."""
    msg = CompressedImage(frame_id=frame_id, data=preview.image.data, format="jpeg")
    msg.timestamp.FromNanoseconds(preview.stamp_ns)
    return msg.SerializeToString()


class LiveBridge:
    """The view's data to Foxglove, live, through the Foxglove SDK's WebSocket server: each key on a channel
    named like the key, with the recording's encoding and schema (msgpack + the type's JSON Schema), and mosaic
    previews also as ``<key>/foxglove`` CompressedImage, so a Foxglove layout works live and recorded alike."""

    def __init__(self, host: str, port: int) -> None:
        import foxglove as sdk

        self._sdk = sdk
        self._ctx = sdk.Context()
        try:
            self.server = sdk.start_server(name="flapstitch", host=host, port=port, context=self._ctx)
        except RuntimeError as exc:
            raise UserError(f"cannot start the Foxglove server on {host}:{port}: {exc}") from None
        self._channels: dict[str, object] = {}
        self._lock = threading.Lock()

    def _channel(self, topic: str, encoding: str, name: str, schema_encoding: str, data: bytes):
        with self._lock:
            ch = self._channels.get(topic)
            if ch is None:
                schema = self._sdk.Schema(name=name, encoding=schema_encoding, data=data)
                ch = self._channels[topic] = self._sdk.Channel(topic, schema=schema, message_encoding=encoding,
                                                               context=self._ctx)
            return ch

    def forward(self, key: str, payload: bytes) -> None:
        """One bus message (thread-safe; the SDK drops the oldest when a client's backlog is full)."""
        try:
            head = peek(payload)
        except DecodeError:
            return
        t = MESSAGE_TYPES.get(head.type)
        if t is None:
            return
        now = time.time_ns()
        self._channel(key, "msgpack", head.type, "jsonschema", json_schema(t)).log(payload, log_time=now)
        if t is MosaicPreview:
            try:
                preview = decode(payload, MosaicPreview)
            except DecodeError:
                return
            if preview.image.encoding == "jpeg":
                self._channel(key + TOPIC_SUFFIX, "protobuf", SCHEMA_NAME, "protobuf",
                              descriptor_set()).log(compressed_image(preview), log_time=now)

    def close(self) -> None:
        self.server.stop()
