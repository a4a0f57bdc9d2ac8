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
