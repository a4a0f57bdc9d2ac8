# For the Prometheus Operator; its Prometheus may select ServiceMonitors by a label of its own
# (kube-prometheus-stack: release: <its release name>): add it under labels.
apiVersion: monitoring.coreos.com/v1
kind: ServiceMonitor
metadata:
  name: mmitf
  labels:
    app.kubernetes.io/name: mmitf
spec:
  selector:
    matchLabels:
      app.kubernetes.io/name: mmitf
  endpoints:
    - port: http
      path: /metrics
      interval: 15s
      scrapeTimeout: 5s
