# The namespace every overlay here deploys into (each sets `namespace: mmitf`).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - namespace.yaml
