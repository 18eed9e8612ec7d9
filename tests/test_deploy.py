"""The manifests under deploy/: schemas and consistency with the server and the image.

Core kinds (Deployment, Service, HorizontalPodAutoscaler, PodDisruptionBudget) are checked
with kubernetes-validate (strict: an unknown field fails) for the oldest and newest
Kubernetes it knows; the KServe kinds against the trimmed CRD schemas vendored in
deploy/schemas (their origin is in their header), and the container-shaped parts of those
(runtime containers, the model's container fields, the pod security context) as a core/v1 Pod
with kubernetes-validate. Then what the manifests say is checked against the code: every
PRISMAD_* variable is an option of the server, probes hit routes the app has, ports agree,
the Redis URL names the Redis Service, selectors match labels, the user id is the image's.
"""

from __future__ import annotations

import re
import urllib.parse
from pathlib import Path

import pytest

yaml = pytest.importorskip("yaml")
jsonschema = pytest.importorskip("jsonschema")
kubernetes_validate = pytest.importorskip("kubernetes_validate")
from kubernetes_validate.utils import all_versions  # noqa: E402

from serving import config as serving_config  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
SCHEMAS = {("serving.kserve.io/v1beta1", "InferenceService"):
           "inferenceservice.serving.kserve.io_v1beta1.schema.yaml",
           ("serving.kserve.io/v1alpha1", "ServingRuntime"):
           "servingruntime.serving.kserve.io_v1alpha1.schema.yaml"}
# the parts of ModelSpec that are KServe's, not core/v1 Container fields
KSERVE_MODEL_FIELDS = {"modelFormat", "protocolVersion", "runtime", "runtimeVersion", "storageUri",
                       "storage", "confidential"}


def load_docs() -> list[tuple[Path, dict]]:
    docs = []
    for path in sorted(DEPLOY.rglob("*.yaml")):
        if path.parent.name == "schemas" or path.name == "kustomization.yaml":
            continue
        for doc in yaml.safe_load_all(path.read_text()):
            if doc:
                docs.append((path, doc))
    return docs


DOCS = load_docs()
K8S_VERSIONS = sorted({all_versions()[0], all_versions()[-1]})


def by_kind(kind: str) -> list[dict]:
    return [d for _, d in DOCS if d["kind"] == kind]


def containers_of(doc: dict) -> list[dict]:
    kind = doc["kind"]
    if kind == "Deployment":
        return doc["spec"]["template"]["spec"]["containers"]
    if kind == "ServingRuntime":
        return doc["spec"]["containers"]
    if kind == "InferenceService":
        model = dict(doc["spec"]["predictor"]["model"])
        return [{"name": "kserve-container", **{k: v for k, v in model.items()
                                                  if k not in KSERVE_MODEL_FIELDS}}]
    return []


def env_of(container: dict) -> dict[str, str]:
    return {e["name"]: e.get("value", "") for e in container.get("env", [])}


def test_every_manifest_is_found_and_kustomizations_list_real_files():
    kinds = sorted(d["kind"] for _, d in DOCS)
    assert kinds == sorted(["Deployment", "Deployment", "Service", "Service",
                            "HorizontalPodAutoscaler", "PodDisruptionBudget", "InferenceService",
                            "ServingRuntime"])
    for kust in DEPLOY.rglob("kustomization.yaml"):
        for res in yaml.safe_load(kust.read_text())["resources"]:
            assert (kust.parent / res).exists(), f"{kust}: {res} does not exist"


@pytest.mark.parametrize("version", K8S_VERSIONS)
def test_core_kinds_validate_strictly(version):
    checked = 0
    for path, doc in DOCS:
        if doc["apiVersion"].startswith("serving.kserve.io/"):
            continue
        kubernetes_validate.validate(doc, version, strict=True)
        checked += 1
    assert checked == 6


def test_kserve_kinds_validate_against_the_vendored_crd_schemas():
    for (api, kind), name in SCHEMAS.items():
        schema = yaml.safe_load((DEPLOY / "schemas" / name).read_text())
        jsonschema.Draft202012Validator.check_schema(schema)
        docs = [d for _, d in DOCS if d["apiVersion"] == api and d["kind"] == kind]
        assert len(docs) == 1
        jsonschema.Draft202012Validator(schema).validate(docs[0])
    # the vendored schema does catch mistakes (so the check above means something)
    isvc = yaml.safe_load((DEPLOY / "schemas" / SCHEMAS[("serving.kserve.io/v1beta1",
                                                         "InferenceService")]).read_text())
    bad = yaml.safe_load((DEPLOY / "kserve" / "inferenceservice.yaml").read_text())
    bad["spec"]["predictor"]["minReplica"] = 2  # misspelt
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(bad, isvc)
    bad = yaml.safe_load((DEPLOY / "kserve" / "inferenceservice.yaml").read_text())
    bad["spec"]["predictor"]["scaleMetric"] = "latency"
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(bad, isvc)


@pytest.mark.parametrize("version", K8S_VERSIONS)
def test_kserve_container_parts_are_valid_core_v1(version):
    for kind in ("ServingRuntime", "InferenceService"):
        (doc,) = by_kind(kind)
        spec = {"containers": containers_of(doc)}
        if kind == "InferenceService" and "securityContext" in doc["spec"]["predictor"]:
            spec["securityContext"] = doc["spec"]["predictor"]["securityContext"]
        pod = {"apiVersion": "v1", "kind": "Pod", "metadata": {"name": "check"}, "spec": spec}
        kubernetes_validate.validate(pod, version, strict=True)


def test_environment_names_are_server_options():
    known = {serving_config.env_name(n) for n in serving_config.ServingConfig.model_fields}
    for doc in (by_kind("Deployment") + by_kind("ServingRuntime") + by_kind("InferenceService")):
        for c in containers_of(doc):
            for name, value in env_of(c).items():
                if name.startswith("PRISMAD_"):
                    assert name in known, f"{doc['kind']}: {name} is not a prismad serve option"
                    field = name[len("PRISMAD_"):].lower()
                    serving_config.from_env({name: value})  # parses and validates
                    assert field in serving_config.ServingConfig.model_fields


def test_probes_ports_store_and_selectors_agree_with_the_app():
    from fastapi.testclient import TestClient

    from serving.app import create_app
    from serving.config import ServingConfig

    client = TestClient(create_app(ServingConfig()))  # no model loaded: 503, but not 404
    (redis_svc,) = [d for d in by_kind("Service") if d["metadata"]["name"] == "prismad-redis"]
    redis_port = redis_svc["spec"]["ports"][0]["port"]
    for doc in by_kind("Deployment") + by_kind("ServingRuntime"):
        if doc["metadata"]["name"] == "prismad-redis":
            continue
        (c,) = containers_of(doc)
        env = env_of(c)
        ports = {p["containerPort"] for p in c["ports"]}
        assert ports == {int(env["PRISMAD_PORT"])} and env["PRISMAD_HOST"] == "0.0.0.0"
        for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
            if probe in c:
                path = c[probe]["httpGet"]["path"]
                status = client.get(path).status_code
                assert status in (200, 503), f"{doc['kind']} {probe}: {path} answers {status}"
        url = urllib.parse.urlsplit(env["PRISMAD_STATE_STORE"])
        assert (url.scheme, url.hostname, url.port) == ("redis", "prismad-redis", redis_port)
    (isvc,) = by_kind("InferenceService")
    url = urllib.parse.urlsplit(env_of(containers_of(isvc)[0])["PRISMAD_STATE_STORE"])
    assert url.hostname == "prismad-redis" and url.port == redis_port
    # the v2 model name is the InferenceService's name; the runtime and format match
    from serving.api_kserve import MODEL_NAME

    (sr,) = by_kind("ServingRuntime")
    model = isvc["spec"]["predictor"]["model"]
    assert isvc["metadata"]["name"] == MODEL_NAME and model["runtime"] == sr["metadata"]["name"]
    assert model["protocolVersion"] in sr["spec"]["protocolVersions"]
    assert model["modelFormat"]["name"] in {f["name"] for f in sr["spec"]["supportedModelFormats"]}
    for svc in by_kind("Service"):
        targets = [d for d in by_kind("Deployment")
                   if all(d["spec"]["template"]["metadata"]["labels"].get(k) == v
                          for k, v in svc["spec"]["selector"].items())]
        assert len(targets) == 1, svc["metadata"]["name"]
        named = {p["name"] for c in containers_of(targets[0]) for p in c["ports"]}
        assert all(p["targetPort"] in named for p in svc["spec"]["ports"])
    (hpa,) = by_kind("HorizontalPodAutoscaler")
    assert hpa["spec"]["scaleTargetRef"]["name"] in {d["metadata"]["name"]
                                                     for d in by_kind("Deployment")}


def test_pods_run_as_the_images_non_root_user():
    dockerfile = (ROOT / "Dockerfile").read_text()
    m = re.search(r"^USER\s+(\d+)", dockerfile, re.M)
    assert m, "the Dockerfile must end up in a numeric non-root USER (runAsNonRoot checks it)"
    uid = int(m.group(1))
    assert uid != 0 and re.search(r"^HEALTHCHECK\b", dockerfile, re.M)
    for doc in by_kind("Deployment") + by_kind("ServingRuntime") + by_kind("InferenceService"):
        if doc["metadata"]["name"] == "prismad-redis":
            continue
        pod = (doc["spec"]["template"]["spec"].get("securityContext", {})
               if doc["kind"] == "Deployment" else doc["spec"].get("predictor", {})
               .get("securityContext", {}))
        ctx = {**pod, **containers_of(doc)[0].get("securityContext", {})}
        assert ctx.get("runAsNonRoot") is True and ctx.get("runAsUser") == uid, doc["kind"]
