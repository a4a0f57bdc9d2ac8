# The service on plain Kubernetes: Deployment, Service, PodDisruptionBudget, autoscaler and
# ServiceMonitor (docs/deployment.md says what each number is and where it comes from).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../settings
  - deployment.yaml
  - service.yaml
  - poddisruptionbudget.yaml
  - horizontalpodautoscaler.yaml
  - servicemonitor.yaml
# your registry and tag: `kustomize edit set image mmitf=registry.example.com/mmitf:0.1.0`, or
# edit newName / newTag here
images:
  - name: mmitf
    newName: mmitf
    newTag: latest
