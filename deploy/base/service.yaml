apiVersion: v1
kind: Service
metadata:
  name: mmitf
  labels:
    app.kubernetes.io/name: mmitf
spec:
  selector:
    app.kubernetes.io/name: mmitf
  ports:
    - name: http
      port: 80
      targetPort: http
      protocol: TCP
      appProtocol: http
    # gRPC (HTTP/2 without TLS): appProtocol tells ingress controllers and meshes to speak h2c
    # to it (docs/deployment.md, "gRPC behind an ingress")
    - name: grpc
      port: 8001
      targetPort: grpc
      protocol: TCP
      appProtocol: kubernetes.io/h2c
