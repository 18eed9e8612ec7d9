# The shared sequence store of every PrismAD replica (prismad serve --state-store
# redis://prismad-redis:6379/0). State is short-lived by design (a sequence expires
# --sequence-idle-timeout-s after its last frame), so no persistence: a restarted Redis
# means the live sequences restart with state_reset, nothing worse.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: prismad-redis
  labels: {app.kubernetes.io/name: prismad-redis, app.kubernetes.io/part-of: prismad}
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: prismad-redis}
  template:
    metadata:
      labels: {app.kubernetes.io/name: prismad-redis, app.kubernetes.io/part-of: prismad}
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 999  # the redis user of the official image
        runAsGroup: 999
        seccompProfile: {type: RuntimeDefault}
      containers:
        - name: redis
          image: redis:7.2-alpine
          args: ["--save", "", "--appendonly", "no", "--maxmemory", "1gb",
                 "--maxmemory-policy", "volatile-ttl", "--protected-mode", "no"]
          ports:
            - {name: redis, containerPort: 6379, protocol: TCP}
          readinessProbe:
            exec: {command: ["redis-cli", "ping"]}
            periodSeconds: 5
          livenessProbe:
            tcpSocket: {port: redis}
            periodSeconds: 10
          resources:
            requests: {cpu: 250m, memory: 256Mi}
            limits: {cpu: "1", memory: 1536Mi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: ["ALL"]}
          volumeMounts:
            - {name: data, mountPath: /data}
      volumes:
        - name: data
          emptyDir: {}
---
apiVersion: v1
kind: Service
metadata:
  name: prismad-redis
  labels: {app.kubernetes.io/name: prismad-redis, app.kubernetes.io/part-of: prismad}
spec:
  selector: {app.kubernetes.io/name: prismad-redis}
  ports:
    - {name: redis, port: 6379, targetPort: redis, protocol: TCP}
