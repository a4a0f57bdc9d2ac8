# The Prometheus adapter's rule that serves mmitf_queue_depth_hands to the HorizontalPodAutoscaler
# through the custom metrics API (custom.metrics.k8s.io), per pod. Not part of any kustomization
# here: it belongs to the adapter's own configuration. Add the rule to the `rules:` list of the
# adapter's config (this ConfigMap is kubernetes-sigs/prometheus-adapter's deploy/manifests
# one, whose other rules are left out here; applied as it is, it replaces them), or with the
# prometheus-community Helm chart put the rule under `rules.custom` in its values.
apiVersion: v1
kind: ConfigMap
metadata:
  name: adapter-config
  namespace: monitoring
data:
  config.yaml: |
    rules:
      # the ServiceMonitor's targets carry namespace and pod labels; the gauge has one series
      # per model, summed per pod, averaged over the last minute's scrapes
      - seriesQuery: 'mmitf_queue_depth_hands{namespace!="",pod!=""}'
        resources:
          overrides:
            namespace: {resource: "namespace"}
            pod: {resource: "pod"}
        name:
          matches: "^mmitf_queue_depth_hands$"
          as: "mmitf_queue_depth_hands"
        metricsQuery: 'sum(avg_over_time(<<.Series>>{<<.LabelMatchers>>}[1m])) by (<<.GroupBy>>)'
