apiVersion: v1
kind: Service
metadata:
  name: prismad
  labels: {app.kubernetes.io/name: prismad, app.kubernetes.io/part-of: prismad}
spec:
  selector: {app.kubernetes.io/name: prismad}
  ports:
    - {name: http, port: 80, targetPort: http, protocol: TCP}
