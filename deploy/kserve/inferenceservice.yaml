# PrismAD on KServe with the v2 protocol: the `prismad` serving runtime (servingruntime.yaml),
# 2..8 replicas, sequence state in the shared Redis (deploy/redis), so the autoscaler may move
# a sequence between replicas at any frame. The InferenceService name is the v2 model name the
# server answers to: keep `prismad`. RawDeployment mode scales with an HPA on CPU; on Knative
# (Serverless: drop the annotation) use scaleMetric: concurrency, scaleTarget: 8 (the engine's
# max batch size) and containerConcurrency: 64 (its queue).
apiVersion: serving.kserve.io/v1beta1
kind: InferenceService
metadata:
  name: prismad
  labels: {app.kubernetes.io/name: prismad, app.kubernetes.io/part-of: prismad}
  annotations:
    serving.kserve.io/deploymentMode: RawDeployment  # or leave out for Knative (Serverless)
spec:
  predictor:
    minReplicas: 2
    maxReplicas: 8
    scaleMetric: cpu
    scaleTarget: 70  # percent of the CPU request
    securityContext:
      runAsNonRoot: true
      runAsUser: 10001
      runAsGroup: 10001
      seccompProfile: {type: RuntimeDefault}
    model:
      modelFormat: {name: prismad, version: "1"}
      protocolVersion: v2
      runtime: prismad
      env:
        - {name: PRISMAD_STATE_STORE, value: "redis://prismad-redis:6379/0"}
        - {name: PRISMAD_SEQUENCE_IDLE_TIMEOUT_S, value: "60"}
