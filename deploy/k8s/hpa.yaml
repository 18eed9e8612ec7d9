# Replicas follow CPU (the planner is CPU-bound on the image's ONNX Runtime build). Scaling in
# is safe mid-sequence: a sequence's next frame goes to any replica, which reads its state
# from Redis.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: prismad
  labels: {app.kubernetes.io/name: prismad, app.kubernetes.io/part-of: prismad}
spec:
  scaleTargetRef: {apiVersion: apps/v1, kind: Deployment, name: prismad}
  minReplicas: 2
  maxReplicas: 8
  metrics:
    - type: Resource
      resource:
        name: cpu
        target: {type: Utilization, averageUtilization: 70}
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 300
      policies:
        - {type: Pods, value: 1, periodSeconds: 60}
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: prismad
  labels: {app.kubernetes.io/name: prismad, app.kubernetes.io/part-of: prismad}
spec:
  minAvailable: 1
  selector:
    matchLabels: {app.kubernetes.io/name: prismad}
