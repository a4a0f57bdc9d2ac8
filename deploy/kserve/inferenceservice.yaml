# A custom predictor: KServe runs the container as it is and sends the Open Inference Protocol
# (/v2/models/{name}/infer) to it. A custom container declares its protocol with the PROTOCOL
# variable (KServe's CustomPredictor reads it); `protocolVersion` is a field of
# `predictor.model` only, for KServe's own serving runtimes.
apiVersion: serving.kserve.io/v1beta1
kind: InferenceService
metadata:
  name: mmitf
  annotations:
    # a plain Deployment, Service and HPA, no Knative: streams and long requests pass
    # untouched (KServe before 0.16 calls this mode RawDeployment)
    serving.kserve.io/deploymentMode: Standard
spec:
  predictor:
    minReplicas: 2
    maxReplicas: 10
    scaleMetric: cpu
    scaleTarget: 70
    # the base's Deployment, for the same reasons (deploy/base/deployment.yaml)
    enableServiceLinks: false
    automountServiceAccountToken: false
    terminationGracePeriodSeconds: 45
    securityContext:
      runAsNonRoot: true
      runAsUser: 10001
      runAsGroup: 10001
      fsGroup: 10001
      seccompProfile:
        type: RuntimeDefault
    containers:
      - name: kserve-container
        image: mmitf:latest
        imagePullPolicy: IfNotPresent
        ports:
          - name: http1
            containerPort: 8000
            protocol: TCP
          # KServe's name for a gRPC (HTTP/2 cleartext) port: the Open Inference Protocol's
          # GRPCInferenceService, as tritonclient.grpc and KServe's own gRPC clients call it
          - name: h2c
            containerPort: 8001
            protocol: TCP
        envFrom:
          - configMapRef:
              name: mmitf-settings
        env:
          - name: PROTOCOL
            value: v2
          - name: HOME
            value: /tmp
        startupProbe:
          httpGet:
            path: /v2/health/live
            port: http1
          periodSeconds: 2
          timeoutSeconds: 2
          failureThreshold: 60
        readinessProbe:
          httpGet:
            path: /v2/health/ready
            port: http1
          periodSeconds: 5
          timeoutSeconds: 2
          failureThreshold: 2
        livenessProbe:
          httpGet:
            path: /v2/health/live
            port: http1
          periodSeconds: 10
          timeoutSeconds: 5
          failureThreshold: 3
        lifecycle:
          preStop:
            sleep:
              seconds: 5
        resources:
          requests:
            cpu: "1"
            memory: 768Mi
          limits:
            cpu: "1"
            memory: 2560Mi
        securityContext:
          allowPrivilegeEscalation: false
          readOnlyRootFilesystem: true
          runAsNonRoot: true
          capabilities:
            drop:
              - ALL
        volumeMounts:
          - name: tmp
            mountPath: /tmp
    volumes:
      - name: tmp
        emptyDir:
          sizeLimit: 1Gi
