"""The Open Inference Protocol over gRPC (``MMITF_GRPC_PORT``, the ``grpc`` extra): the
messages (``protos/``, generated into ``*_pb2.py`` by ``scripts/protos``), the inference
service, the health service, server reflection and the server that runs them beside uvicorn
(:mod:`app.grpc.server`)."""
