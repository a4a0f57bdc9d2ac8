# The top (deploy/kustomization.yaml) with API keys: kubectl apply -k deploy/api-keys/
#
# The keys stay out of the repository and out of the cluster: the Secret holds their sha256
# digests, one `name:hex` a line (app/http/auth.py), made from your keys with
#   printf %s "$KEY" | sha256sum | sed 's/^/robot-1:/; s/ .*//' >> keys.sha256
#   kubectl -n mmitf create secret generic mmitf-api-keys --from-file=keys.sha256
# Without that Secret the pods do not start (the volume is not optional): no pod runs open.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
# the top's fields again: kustomize refuses a folder that contains the kustomization (..)
namespace: mmitf
labels:
  - pairs:
      app.kubernetes.io/part-of: mmitf
resources:
  - ../namespace
  - ../base
patches:
  - target:
      kind: ConfigMap
      name: mmitf-settings
    patch: |-
      - op: add
        path: /data/MMITF_API_KEYS_FILE
        value: /etc/mmitf/keys/keys.sha256
  - target:
      kind: Deployment
      name: mmitf
    patch: |-
      - op: add
        path: /spec/template/spec/volumes/-
        value:
          name: api-keys
          secret:
            secretName: mmitf-api-keys
      - op: add
        path: /spec/template/spec/containers/0/volumeMounts/-
        value:
          name: api-keys
          mountPath: /etc/mmitf/keys
          readOnly: true
