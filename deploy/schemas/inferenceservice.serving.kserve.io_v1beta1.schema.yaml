# Trimmed JSON Schema of the KServe InferenceService (serving.kserve.io/v1beta1), for
# tests/test_deploy.py. The kserve Python package ships no CRD, so this is vendored:
#
# Origin: the openAPIV3Schema of version v1beta1 in
#   github.com/kserve/kserve, config/crd/full/serving.kserve.io_inferenceservices.yaml
#   (commit 0621fc036679aa28c38592c24e000accf1b79196, controller-gen v0.21.0),
# cross-checked with the kserve 0.21.0 Python SDK models (V1beta1InferenceServiceSpec,
# V1beta1PredictorSpec, V1beta1ModelSpec, V1beta1ModelFormat).
#
# Trimmed: every field of spec, spec.predictor and spec.predictor.model is listed (so a
# misspelt field fails, as `kubectl apply --validate=strict` would), with the CRD's types for
# the fields the manifests here use; the parts that are core/v1 shapes (containers, the pod
# security context, the container fields of the model) are left open here and checked with
# kubernetes-validate by the test instead; the other components (canary, explainer,
# transformer, tracing) are open objects. scaleMetric's enum is the CRD's
# (+kubebuilder:validation:Enum=cpu;memory;concurrency;rps).
type: object
required: [apiVersion, kind, metadata, spec]
properties:
  apiVersion: {const: serving.kserve.io/v1beta1}
  kind: {const: InferenceService}
  metadata:
    type: object
    required: [name]
    properties:
      name: {type: string, pattern: '^[a-z]([-a-z0-9]*[a-z0-9])?$', maxLength: 63}
      annotations: {type: object, additionalProperties: {type: string}}
      labels: {type: object, additionalProperties: {type: string}}
  spec:
    type: object
    additionalProperties: false
    required: [predictor]
    properties:
      canary: {type: array}
      explainer: {type: object}
      predictor: {$ref: '#/$defs/predictorSpec'}
      tracing: {type: object}
      transformer: {type: object}
  status: {type: object}
$defs:
  predictorSpec:
    type: object
    additionalProperties: false
    properties:
      activeDeadlineSeconds: {type: integer, format: int64}
      affinity: {}  # not used here: any value
      annotations: {type: object, additionalProperties: {type: string}}
      autoScaling: {}  # not used here: any value
      automountServiceAccountToken: {type: boolean}
      batcher: {}  # not used here: any value
      canaryTrafficPercent: {type: integer, format: int64}
      containerConcurrency: {type: integer, format: int64}
      containers: {type: array, items: {type: object}}  # each a core/v1 Container: kubernetes-validate
      deploymentStrategy: {}  # not used here: any value
      dnsConfig: {}  # not used here: any value
      dnsPolicy: {type: string}
      enableServiceLinks: {type: boolean}
      ephemeralContainers: {}  # not used here: any value
      hostAliases: {}  # not used here: any value
      hostIPC: {type: boolean}
      hostNetwork: {type: boolean}
      hostPID: {type: boolean}
      hostUsers: {type: boolean}
      hostname: {type: string}
      hostnameOverride: {type: string}
      huggingface: {}  # not used here: any value
      imagePullSecrets: {}  # not used here: any value
      initContainers: {}  # not used here: any value
      labels: {type: object, additionalProperties: {type: string}}
      lightgbm: {}  # not used here: any value
      logger: {}  # not used here: any value
      maxReplicas: {type: integer, format: int32}
      minReplicas: {type: integer, format: int32, minimum: 0}
      model: {$ref: '#/$defs/modelSpec'}
      name: {type: string}
      nodeName: {type: string}
      nodeSelector: {type: object, additionalProperties: {type: string}}
      onnx: {}  # not used here: any value
      os: {}  # not used here: any value
      overhead: {}  # not used here: any value
      paddle: {}  # not used here: any value
      pmml: {}  # not used here: any value
      preemptionPolicy: {type: string}
      priority: {type: integer, format: int32}
      priorityClassName: {type: string}
      pytorch: {}  # not used here: any value
      readinessGates: {}  # not used here: any value
      resourceClaims: {}  # not used here: any value
      resources: {}  # not used here: any value
      restartPolicy: {type: string}
      runtimeClassName: {type: string}
      scaleMetric: {type: string, enum: [cpu, memory, concurrency, rps]}
      scaleMetricType: {type: string, enum: [Utilization, AverageValue, Value]}
      scaleTarget: {type: integer, format: int32}
      schedulerName: {type: string}
      schedulingGates: {}  # not used here: any value
      schedulingGroup: {}  # not used here: any value
      securityContext: {type: object}  # a core/v1 PodSecurityContext: kubernetes-validate
      serviceAccount: {type: string}
      serviceAccountName: {type: string}
      setHostnameAsFQDN: {type: boolean}
      shareProcessNamespace: {type: boolean}
      sklearn: {}  # not used here: any value
      storageContainerName: {type: string}
      storageUris: {}  # not used here: any value
      subdomain: {type: string}
      tensorflow: {}  # not used here: any value
      terminationGracePeriodSeconds: {type: integer, format: int64}
      timeout: {type: integer, format: int64}
      tolerations: {}  # not used here: any value
      topologySpreadConstraints: {}  # not used here: any value
      triton: {}  # not used here: any value
      volumes: {}  # not used here: any value
      workerSpec: {}  # not used here: any value
      xgboost: {}  # not used here: any value
  modelSpec:
    type: object
    additionalProperties: false
    properties:
      args: {type: array, items: {type: string}}
      command: {type: array, items: {type: string}}
      confidential: {}  # not used here: any value
      env: {type: array, items: {type: object, required: [name], properties: {name: {type: string}, value: {type: string}, valueFrom: {type: object}}, additionalProperties: false}}
      envFrom: {}  # not used here: any value
      image: {type: string}
      imagePullPolicy: {type: string}
      lifecycle: {}  # not used here: any value
      livenessProbe: {}  # not used here: any value
      modelFormat: {type: object, additionalProperties: false, required: [name], properties: {name: {type: string}, version: {type: string}}}
      name: {type: string}
      ports: {type: array, items: {type: object, required: [containerPort], properties: {containerPort: {type: integer, format: int32}, hostIP: {type: string}, hostPort: {type: integer, format: int32}, name: {type: string}, protocol: {type: string}}, additionalProperties: false}}
      protocolVersion: {type: string, enum: [v1, v2, grpc-v1, grpc-v2]}  # the CRD says string; these are the constants the webhook accepts
      readinessProbe: {}  # not used here: any value
      resizePolicy: {}  # not used here: any value
      resources: {}  # not used here: any value
      restartPolicy: {type: string}
      restartPolicyRules: {}  # not used here: any value
      runtime: {type: string}
      runtimeVersion: {type: string}
      securityContext: {}  # not used here: any value
      startupProbe: {}  # not used here: any value
      stdin: {type: boolean}
      stdinOnce: {type: boolean}
      storage: {}  # not used here: any value
      storageUri: {type: string}
      terminationMessagePath: {type: string}
      terminationMessagePolicy: {type: string}
      tty: {type: boolean}
      volumeDevices: {}  # not used here: any value
      volumeMounts: {}  # not used here: any value
      workingDir: {type: string}
