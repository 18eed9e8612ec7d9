# PrismAD as a plain Deployment: N replicas of `prismad serve` (the project's image, ONNX
# Runtime), sequence state in the shared Redis (deploy/redis), so any replica can take any
# frame and the HorizontalPodAutoscaler (hpa.yaml) can add or remove replicas mid-sequence.
# Set the image to the one you built and pushed (docker build -t prismad:0.1.0 .).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: prismad
  labels: {app.kubernetes.io/name: prismad, app.kubernetes.io/part-of: prismad}
spec:
  replicas: 2
  selector:
    matchLabels: {app.kubernetes.io/name: prismad}
  strategy:
    type: RollingUpdate
    rollingUpdate: {maxSurge: 1, maxUnavailable: 0}
  template:
    metadata:
      labels: {app.kubernetes.io/name: prismad, app.kubernetes.io/part-of: prismad}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      terminationGracePeriodSeconds: 45  # > PRISMAD_GRACEFUL_SHUTDOWN_S: frames in flight drain
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001  # the image's prismad user
        runAsGroup: 10001
        seccompProfile: {type: RuntimeDefault}
      containers:
        - name: prismad
          image: prismad:0.1.0
          imagePullPolicy: IfNotPresent
          ports:
            - {name: http, containerPort: 8000, protocol: TCP}
          env:
            - {name: PRISMAD_HOST, value: "0.0.0.0"}
            - {name: PRISMAD_PORT, value: "8000"}
            - {name: PRISMAD_STATE_STORE, value: "redis://prismad-redis:6379/0"}
            - {name: PRISMAD_THREADS, value: "2"}  # = the CPU limit below
            - {name: PRISMAD_SEQUENCE_IDLE_TIMEOUT_S, value: "60"}
            - {name: PRISMAD_GRACEFUL_SHUTDOWN_S, value: "30"}
            - {name: HOME, value: /tmp}
          startupProbe:  # loading + warm-up
            httpGet: {path: /readyz, port: http}
            periodSeconds: 5
            failureThreshold: 60
          readinessProbe:  # 503 while loading, with a dead batcher or an unreachable Redis
            httpGet: {path: /readyz, port: http}
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            httpGet: {path: /healthz, port: http}
            periodSeconds: 10
            failureThreshold: 3
          resources:
            requests: {cpu: "2", memory: 2Gi}
            limits: {cpu: "2", memory: 4Gi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: ["ALL"]}
          volumeMounts:
            - {name: tmp, mountPath: /tmp}
      volumes:
        - name: tmp
          emptyDir: {}
