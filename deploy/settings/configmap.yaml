# MMITF_* settings (app/settings.py; every one in docs/operations.md), read by the pods through
# envFrom. Pods read them at start: after an edit, `kubectl -n mmitf rollout restart
# deployment/mmitf`.
apiVersion: v1
kind: ConfigMap
metadata:
  name: mmitf-settings
data:
  # the Dockerfile's EXPOSE and the containers' port
  MMITF_HOST: "0.0.0.0"
  MMITF_PORT: "8000"
  # gRPC: the Dockerfile's second EXPOSE and the containers' port named grpc
  MMITF_GRPC_PORT: "8001"
  # one process on one core (the pod's CPU request and limit); more load means more pods
  MMITF_INTRA_OP_THREADS: "1"
  # SIGTERM: queued work may take this long; terminationGracePeriodSeconds is sized from it
  MMITF_DRAIN_S: "10"
  # open streams per pod (websockets and gRPC streams together)
  MMITF_MAX_STREAMS: "16"
  # one JSON object a line, for the cluster's log shipper
  MMITF_LOG_FORMAT: "json"
  MMITF_LOG_LEVEL: "info"
