apiVersion: apps/v1
kind: Deployment
metadata:
  name: mmitf
  labels:
    app.kubernetes.io/name: mmitf
spec:
  # no replicas: the HorizontalPodAutoscaler owns the count (2 to 10)
  revisionHistoryLimit: 5
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 1
      maxUnavailable: 0
  selector:
    matchLabels:
      app.kubernetes.io/name: mmitf
  template:
    metadata:
      labels:
        app.kubernetes.io/name: mmitf
    spec:
      # a Service named mmitf would inject MMITF_PORT=tcp://...:80 and other MMITF_* variables
      # into every pod of the namespace: the service's own settings prefix
      enableServiceLinks: false
      automountServiceAccountToken: false
      # preStop 5 + MMITF_DRAIN_S 10 + last answers 1.2 + uvicorn's graceful timeout
      # (MMITF_DRAIN_S + 5 = 15) + the queues' own stop (at most MMITF_DRAIN_S, 10) = 41.2 s
      terminationGracePeriodSeconds: 45
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001  # the Dockerfile's user mmitf
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: mmitf
      containers:
        - name: mmitf
          image: mmitf:latest
          imagePullPolicy: IfNotPresent
          ports:
            - name: http
              containerPort: 8000
              protocol: TCP
            # the Open Inference Protocol over gRPC, health and reflection (MMITF_GRPC_PORT)
            - name: grpc
              containerPort: 8001
              protocol: TCP
          envFrom:
            - configMapRef:
                name: mmitf-settings
          env:
            # the root filesystem is read-only: ONNX Runtime wants a home for its device id,
            # on the emptyDir on /tmp
            - name: HOME
              value: /tmp
          # nothing listens before the models are loaded, checked and warmed (6-15 s measured
          # on one core): up to 2 minutes before the liveness probe takes over
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 2
            timeoutSeconds: 2
            failureThreshold: 60
          # 503 while starting, draining or degraded (a stalled or failing model): out of the
          # Service's endpoints until it answers 200 again
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          # 200 while the event loop answers; 30 s without an answer restarts the container
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          lifecycle:
            # the pod stays served while the endpoints controller and every node's kube-proxy
            # take it out of the Service; SIGTERM (the drain) comes after
            preStop:
              sleep:
                seconds: 5
          resources:
            requests:
              cpu: "1"
              # two image streams open: 449 MiB (bench/memory.py), and 537-710 MB in
              # docs/operations.md's soak (steady load, two streams coming and going)
              memory: 768Mi
            limits:
              cpu: "1"  # one process serves on one core
              # 16 image streams open (MMITF_MAX_STREAMS): 1,561 MiB, plus the soak's
              # growth over a fresh process (about 300 MiB): 1.8 GiB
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
        # ONNX Runtime's files take a few KiB; a multipart frame over
        # 1 MiB is spooled here while it is read (up to MMITF_MAX_BODY_BYTES, 10 MiB, each):
        # room for a hundred at once (past sizeLimit the kubelet evicts the pod)
        - name: tmp
          emptyDir:
            sizeLimit: 1Gi
