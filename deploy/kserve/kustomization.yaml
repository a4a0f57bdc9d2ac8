# The same image as a KServe InferenceService (needs KServe installed), instead of the base:
# kubectl apply -k deploy/kserve/
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: mmitf
labels:
  - pairs:
      app.kubernetes.io/part-of: mmitf
resources:
  - ../namespace
  - ../settings
  - inferenceservice.yaml
images:
  - name: mmitf
    newName: mmitf
    newTag: latest
