"""Mosaic previews as ``foxglove.CompressedImage`` (protobuf, the published Foxglove schema package), so a
recording opens in Foxglove with the growing mosaic in an Image panel."""
from __future__ import annotations

from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from google.protobuf.descriptor import FileDescriptor
from google.protobuf.descriptor_pb2 import FileDescriptorSet

from schemas import MosaicPreview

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
