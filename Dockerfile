# mmitf: CPU image serving the shipped weights on 0.0.0.0:8000.
# The install is the README's: pip install of the project with its pinned dependencies
# and the grpc extra (grpcio, protobuf) for MMITF_GRPC_PORT; no torch, no mediapipe: the hand
# models run on ONNX Runtime, and opencv-python-headless needs no libGL.
FROM python:3.13-slim

RUN apt-get update \
 && apt-get install -y --no-install-recommends curl \
 && rm -rf /var/lib/apt/lists/*

RUN useradd --create-home --uid 10001 mmitf
WORKDIR /srv/mmitf

# the shipped weights go into the package's data (<prefix>/share/mmitf/weights), found with no
# setting; the training checkpoints stay out
COPY pyproject.toml README.md ./
COPY app ./app
COPY model_export ./model_export
COPY weights ./weights
RUN pip install --no-cache-dir '.[grpc]' && rm -rf weights

ENV MMITF_HOST=0.0.0.0 \
    MMITF_PORT=8000

# numeric, so that Kubernetes' runAsNonRoot can check it (deploy/, docs/deployment.md)
USER 10001
EXPOSE 8000
# gRPC (MMITF_GRPC_PORT): the Open Inference Protocol, health, reflection
EXPOSE 8001
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s --retries=3 \
  CMD curl -fsS http://127.0.0.1:8000/healthz || exit 1
# SIGTERM drains: /readyz turns 503, queued work finishes within MMITF_DRAIN_S
STOPSIGNAL SIGTERM
CMD ["mmitf", "serve"]
