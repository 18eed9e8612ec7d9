# Trimmed JSON Schema of the KServe ServingRuntime (serving.kserve.io/v1alpha1), for
# tests/test_deploy.py. The kserve Python package ships no CRD, so this is vendored:
#
# Origin: the openAPIV3Schema of version v1alpha1 in
#   github.com/kserve/kserve, config/crd/full/serving.kserve.io_servingruntimes.yaml,
# field list cross-checked with the kserve 0.21.0 Python SDK models
# (V1alpha1ServingRuntimeSpec, V1alpha1SupportedModelFormat).
#
# Trimmed: every field of spec is listed (a misspelt one fails), typed where the manifests here
# use it; containers are core/v1 Containers, checked with kubernetes-validate by the test.
type: object
required: [apiVersion, kind, metadata, spec]
properties:
  apiVersion: {const: serving.kserve.io/v1alpha1}
  kind: {const: ServingRuntime}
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
    required: [containers]
    properties:
      affinity: {}  # not used here: any value
      annotations: {type: object, additionalProperties: {type: string}}
      builtInAdapter: {}  # not used here: any value
      containers: {type: array, minItems: 1, items: {type: object}}  # core/v1 Containers: kubernetes-validate
      disabled: {type: boolean}
      grpcDataEndpoint: {type: string}
      grpcEndpoint: {type: string}
      hostIPC: {type: boolean}
      httpDataEndpoint: {type: string}
      imagePullSecrets: {}  # not used here: any value
      labels: {type: object, additionalProperties: {type: string}}
      multiModel: {type: boolean}
      nodeSelector: {type: object, additionalProperties: {type: string}}
      protocolVersions: {type: array, items: {type: string, enum: [v1, v2, grpc-v1, grpc-v2]}}  # the constants the webhook accepts
      replicas: {type: integer, format: int32}
      resourceClaims: {}  # not used here: any value
      schedulerName: {type: string}
      storageHelper: {}  # not used here: any value
      supportedModelFormats: {type: array, items: {type: object, additionalProperties: false, required: [name], properties: {name: {type: string}, version: {type: string}, autoSelect: {type: boolean}, priority: {type: integer, format: int32, minimum: 1}}}}
      tolerations: {}  # not used here: any value
      volumes: {}  # not used here: any value
      workerSpec: {}  # not used here: any value
  status: {type: object}
