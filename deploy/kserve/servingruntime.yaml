# The project's image as a KServe serving runtime speaking the Open Inference Protocol (v2:
# /v2/health/ready, /v2/models/prismad, /v2/models/prismad/infer; tritonclient works against
# it). The model is in the image (/models/prismad-tiny.onnx), so no storageUri.
apiVersion: serving.kserve.io/v1alpha1
kind: ServingRuntime
metadata:
  name: prismad
  labels: {app.kubernetes.io/name: prismad, app.kubernetes.io/part-of: prismad}
spec:
  supportedModelFormats:
    - {name: prismad, version: "1", autoSelect: true}
  protocolVersions: [v2]
  multiModel: false
  containers:
    - name: kserve-container
      image: prismad:0.1.0
      ports:
        - {containerPort: 8080, protocol: TCP}
      env:
        - {name: PRISMAD_HOST, value: "0.0.0.0"}
        - {name: PRISMAD_PORT, value: "8080"}
        - {name: PRISMAD_STATE_STORE, value: "redis://prismad-redis:6379/0"}
        - {name: PRISMAD_THREADS, value: "2"}
        - {name: HOME, value: /tmp}
      readinessProbe:
        httpGet: {path: /v2/health/ready, port: 8080}
        periodSeconds: 5
      livenessProbe:
        httpGet: {path: /v2/health/live, port: 8080}
        periodSeconds: 10
      resources:
        requests: {cpu: "2", memory: 2Gi}
        limits: {cpu: "2", memory: 4Gi}
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001  # the image's prismad user
        allowPrivilegeEscalation: false
        capabilities: {drop: ["ALL"]}
