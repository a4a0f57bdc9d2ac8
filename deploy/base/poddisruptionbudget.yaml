# A node drain or cluster upgrade takes one pod at a time; each drains as on any other SIGTERM.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: mmitf
  labels:
    app.kubernetes.io/name: mmitf
spec:
  maxUnavailable: 1
  # a pod that is not ready (degraded, or stuck starting) serves no one: it may be evicted
  unhealthyPodEvictionPolicy: AlwaysAllow
  selector:
    matchLabels:
      app.kubernetes.io/name: mmitf
