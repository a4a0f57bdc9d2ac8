# CPU needs metrics-server; mmitf_queue_depth_hands needs Prometheus (the ServiceMonitor) and
# the Prometheus adapter with the rule in deploy/prometheus-adapter/.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: mmitf
  labels:
    app.kubernetes.io/name: mmitf
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: mmitf
  minReplicas: 2
  maxReplicas: 10
  metrics:
    # MediaPipe (images, streams) and the batching queue both burn the pod's one core
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
    # keypoint load: hands waiting for a batch, per pod (the gauge summed over models); at 32
    # waiting one core is at its throughput peak and more only adds latency
    - type: Pods
      pods:
        metric:
          name: mmitf_queue_depth_hands
        target:
          type: AverageValue
          averageValue: "32"
  behavior:
    scaleDown:
      # one pod a minute at most: each removed pod's streams reconnect to the others
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 60
