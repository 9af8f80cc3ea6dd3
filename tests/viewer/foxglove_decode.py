"""Decode Foxglove SDK messages with the schema the SDK itself ships (protobuf FileDescriptorSet),
through Google's protobuf runtime: an independent reader of what the viewer sends."""
from __future__ import annotations

from functools import lru_cache
from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory


@lru_cache(maxsize=None)
def _cls(name: str, data: bytes) -> Any:
    pool = descriptor_pool.DescriptorPool()
    for f in descriptor_pb2.FileDescriptorSet.FromString(data).file:
        pool.Add(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


def decode(schema_name: str, schema_data: bytes, payload: bytes) -> Any:
    return _cls(schema_name, bytes(schema_data)).FromString(payload)
