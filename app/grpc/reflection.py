"""gRPC server reflection, ``grpc.reflection.v1alpha.ServerReflection`` and its identical
successor ``grpc.reflection.v1``: which services the port serves, and the descriptors of the
files that define them, so that ``grpcurl`` and the like can call the service without its
``.proto`` (``app/grpc/protos/``). No file imports another, so each answer is one file.
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from typing import Any

import grpc
from google.protobuf import descriptor_pb2

from app.grpc import health_pb2, inference_pb2
from app.grpc import reflection_pb2 as pb
from app.grpc.pool import POOL

V1ALPHA = "grpc.reflection.v1alpha.ServerReflection"
V1 = "grpc.reflection.v1.ServerReflection"


def _v1_file() -> bytes:
    """reflection.proto as ``grpc.reflection.v1`` names it: the same messages, another package."""
    proto = descriptor_pb2.FileDescriptorProto.FromString(pb.DESCRIPTOR.serialized_pb)
    old, new = ".grpc.reflection.v1alpha.", ".grpc.reflection.v1."
    proto.name, proto.package = "reflection_v1.proto", "grpc.reflection.v1"
    for message in proto.message_type:
        for field in message.field:
            field.type_name = field.type_name.replace(old, new)
    for service in proto.service:
        for method in service.method:
            method.input_type = method.input_type.replace(old, new)
            method.output_type = method.output_type.replace(old, new)
    return bytes(proto.SerializeToString())


class ReflectionService:
    def __init__(self, services: list[str]) -> None:
        self.services = sorted([*services, V1ALPHA, V1])
        files = [inference_pb2.DESCRIPTOR, health_pb2.DESCRIPTOR, pb.DESCRIPTOR]
        self.files = {f.name: bytes(f.serialized_pb) for f in files}
        self.files["reflection_v1.proto"] = _v1_file()

    def _file_of_symbol(self, symbol: str) -> bytes | None:
        if symbol == V1 or symbol.startswith(V1 + ".") or symbol.startswith("grpc.reflection.v1."):
            return self.files["reflection_v1.proto"]
        try:
            return self.files.get(POOL.FindFileContainingSymbol(symbol).name)
        except KeyError:
            return None

    def answer(self, request: Any) -> Any:
        response = pb.ServerReflectionResponse(valid_host=request.host, original_request=request)
        which = request.WhichOneof("message_request")
        if which == "list_services":
            for name in self.services:
                response.list_services_response.service.add(name=name)
            return response
        wanted: Any = getattr(request, which) if which else None
        if which == "file_by_filename":
            found = self.files.get(wanted)
        elif which in ("file_containing_symbol", "all_extension_numbers_of_type"):
            found = self._file_of_symbol(wanted)
        else:  # no request, or an extension: these proto3 files declare none
            found = None
        if found is not None and which == "all_extension_numbers_of_type":
            response.all_extension_numbers_response.base_type_name = wanted
        elif found is not None:
            response.file_descriptor_response.file_descriptor_proto.append(found)
        else:
            code = grpc.StatusCode.NOT_FOUND if which else grpc.StatusCode.INVALID_ARGUMENT
            response.error_response.error_code = code.value[0]
            response.error_response.error_message = f"{which or 'an empty request'}: not found"
        return response

    async def info(self, requests: AsyncIterator[Any], context: Any) -> AsyncIterator[Any]:
        async for request in requests:
            yield self.answer(request)
