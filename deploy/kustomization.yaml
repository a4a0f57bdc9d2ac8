# kubectl apply -k deploy/   (the namespace, then the base: docs/deployment.md)
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: mmitf
labels:
  - pairs:
      app.kubernetes.io/part-of: mmitf
resources:
  - namespace
  - base
