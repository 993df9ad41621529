#!/usr/bin/env python3
"""Writes the protobuf schema records dce uses for foxglove.RawImage and foxglove.CameraCalibration.

Each output is a serialized google.protobuf.FileDescriptorSet holding the message's .proto file and
every file it imports (dependencies first), which is what MCAP's `protobuf` schema encoding wants.

    python3 -m venv /tmp/venv && /tmp/venv/bin/pip install foxglove-schemas-protobuf==0.4.0
    /tmp/venv/bin/python schemas/protobuf/make_descriptors.py

Pinned: foxglove-schemas-protobuf==0.4.0 (with protobuf as pip resolves it).
"""
from pathlib import Path

from google.protobuf import descriptor_pb2
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

OUT = Path(__file__).resolve().parent


def descriptor_set(message_class) -> bytes:
    files = descriptor_pb2.FileDescriptorSet()
    seen = set()

    def add(file_descriptor):
        if file_descriptor.name in seen:
            return
        seen.add(file_descriptor.name)
        for dependency in file_descriptor.dependencies:
            add(dependency)
        proto = files.file.add()
        file_descriptor.CopyToProto(proto)

    add(message_class.DESCRIPTOR.file)
    return files.SerializeToString(deterministic=True)


for message_class in (RawImage, CameraCalibration):
    name = message_class.DESCRIPTOR.full_name
    path = OUT / f"{name}.bin"
    path.write_bytes(descriptor_set(message_class))
    print(f"wrote {path.name} ({path.stat().st_size} bytes)")
