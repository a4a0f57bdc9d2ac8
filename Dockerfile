# mmitf: CPU image serving the shipped weights on 0.0.0.0:8000.
# The install is the README's: pip install of the project with its pinned dependencies
# (no training extras: the service imports no torch).
FROM python:3.11-slim

# opencv-contrib-python (which mediapipe 0.10.21 requires) links libGL and glib
RUN apt-get update \
 && apt-get install -y --no-install-recommends libgl1 libglib2.0-0 curl \
 && rm -rf /var/lib/apt/lists/*

RUN useradd --create-home --uid 10001 mmitf
WORKDIR /srv/mmitf

COPY pyproject.toml README.md ./
COPY app ./app
COPY model_export ./model_export
RUN pip install --no-cache-dir .

COPY weights ./weights
ENV MMITF_WEIGHTS_DIR=/srv/mmitf/weights \
    MMITF_HOST=0.0.0.0 \
    MMITF_PORT=8000 \
    MPLCONFIGDIR=/tmp/matplotlib

# numeric, so that Kubernetes' runAsNonRoot can check it (deploy/, docs/deployment.md)
USER 10001
EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s --retries=3 \
  CMD curl -fsS http://127.0.0.1:8000/healthz || exit 1
# SIGTERM drains: /readyz turns 503, queued work finishes within MMITF_DRAIN_S
STOPSIGNAL SIGTERM
CMD ["mmitf", "serve"]
