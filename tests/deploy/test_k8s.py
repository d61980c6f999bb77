"""deploy/k8s, validated offline: core kinds against the Kubernetes schemas, custom
resources against deploy/k8s/schemas, and the names, labels and ports that tie the
manifests together."""

from __future__ import annotations

import json
from pathlib import Path

import jsonschema
import kubernetes_validate
import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]
K8S = ROOT / "deploy" / "k8s"
KUBERNETES_VERSION = "1.30"
CUSTOM_SCHEMAS = {
    ("gateway.networking.k8s.io/v1", "Gateway"): "gateway.json",
    ("gateway.networking.k8s.io/v1", "HTTPRoute"): "httproute.json",
    ("gateway.envoyproxy.io/v1alpha1", "BackendTrafficPolicy"): "backendtrafficpolicy.json",
}


def _kustomization() -> dict:
    return yaml.safe_load((K8S / "kustomization.yaml").read_text())


def _documents() -> list[tuple[str, dict]]:
    out = []
    for name in _kustomization()["resources"]:
        for doc in yaml.safe_load_all((K8S / name).read_text()):
            if doc is not None:
                out.append((name, doc))
    return out


def _one(kind: str, name: str | None = None) -> dict:
    found = [d for _, d in _documents() if d["kind"] == kind and (name is None or d["metadata"]["name"] == name)]
    assert len(found) == 1, f"expected one {kind} {name or ''}, found {len(found)}"
    return found[0]


def test_kustomization_lists_every_manifest():
    listed = _kustomization()["resources"]
    on_disk = sorted(p.name for p in K8S.glob("*.yaml") if p.name != "kustomization.yaml")
    assert sorted(listed) == on_disk
    assert len(set(listed)) == len(listed)


@pytest.mark.parametrize("name, doc", _documents(), ids=lambda v: v if isinstance(v, str) else v["kind"])
def test_manifest_is_valid(name, doc):
    key = (doc["apiVersion"], doc["kind"])
    if key in CUSTOM_SCHEMAS:
        schema = json.loads((K8S / "schemas" / CUSTOM_SCHEMAS[key]).read_text())
        jsonschema.Draft202012Validator.check_schema(schema)
        jsonschema.Draft202012Validator(schema).validate(doc)
    else:
        # strict: a field the API does not know is an error, not silently dropped
        kubernetes_validate.validate(doc, KUBERNETES_VERSION, strict=True)


def test_custom_schemas_refuse_a_misspelt_field():
    policy = _one("BackendTrafficPolicy")
    schema = json.loads((K8S / "schemas" / "backendtrafficpolicy.json").read_text())
    broken = json.loads(json.dumps(policy))
    broken["spec"]["loadBalancer"]["consistentHash"]["headr"] = broken["spec"]["loadBalancer"]["consistentHash"].pop("header")
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(broken, schema)


def test_names_labels_and_ports_agree():
    deployment = _one("Deployment", "resworld-serve")
    pod = deployment["spec"]["template"]
    (container,) = pod["spec"]["containers"]
    container_ports = {p["name"]: p["containerPort"] for p in container["ports"]}
    selector = deployment["spec"]["selector"]["matchLabels"]
    assert selector.items() <= pod["metadata"]["labels"].items()

    service = _one("Service", "resworld-serve")
    assert service["spec"]["selector"].items() <= pod["metadata"]["labels"].items()
    (svc_port,) = service["spec"]["ports"]
    target = svc_port["targetPort"]
    assert (container_ports.get(target) if isinstance(target, str) else target) == container_ports["http"] == 8000

    # the probes hit the service's endpoints on the container's port
    assert container["readinessProbe"]["httpGet"]["path"] == "/readyz"
    assert container["livenessProbe"]["httpGet"]["path"] == "/healthz"
    for probe in ("readinessProbe", "livenessProbe", "startupProbe"):
        assert container[probe]["httpGet"]["port"] in (container_ports["http"], "http")

    # the replica id comes from the pod name; the store is the StatefulSet's stable DNS name
    env = {e["name"]: e for e in container["env"]}
    assert env["RESWORLD_REPLICA_ID"]["valueFrom"]["fieldRef"]["fieldPath"] == "metadata.name"
    store = _one("StatefulSet", "resworld-valkey")
    headless = _one("Service", store["spec"]["serviceName"])
    assert headless["spec"]["clusterIP"] == "None"
    assert headless["spec"]["selector"].items() <= store["spec"]["template"]["metadata"]["labels"].items()
    assert store["spec"]["selector"]["matchLabels"].items() <= store["spec"]["template"]["metadata"]["labels"].items()
    (store_port,) = headless["spec"]["ports"]
    assert env["RESWORLD_STORE_URL"]["value"] == f"redis://{store['metadata']['name']}-0.{headless['metadata']['name']}:{store_port['port']}/0"
    (valkey,) = store["spec"]["template"]["spec"]["containers"]
    assert store_port["targetPort"] == valkey["ports"][0]["containerPort"]
    claims = {c["metadata"]["name"] for c in store["spec"]["volumeClaimTemplates"]}
    assert {m["name"] for m in valkey["volumeMounts"]} <= claims

    # the model volume is mounted where the command reads the model from
    volumes = {v["name"]: v for v in pod["spec"]["volumes"]}
    mounts = {m["name"]: m["mountPath"] for m in container["volumeMounts"]}
    model_dir = container["command"][container["command"].index("--model-dir") + 1]
    model_volume = next(name for name, path in mounts.items() if path == model_dir)
    assert volumes[model_volume]["persistentVolumeClaim"]["claimName"] == _one("PersistentVolumeClaim")["metadata"]["name"]

    # both entry points send traffic to the replicas' Service
    route = _one("HTTPRoute")
    backends = [b for rule in route["spec"]["rules"] for b in rule["backendRefs"]]
    assert backends and all(b["name"] == service["metadata"]["name"] and b["port"] == svc_port["port"] for b in backends)
    gateway = _one("Gateway")
    listeners = {l["name"] for l in gateway["spec"]["listeners"]}
    assert all(p["name"] == gateway["metadata"]["name"] and p.get("sectionName", "http") in listeners for p in route["spec"]["parentRefs"])
    ingress = _one("Ingress")
    paths = [p for rule in ingress["spec"]["rules"] for p in rule["http"]["paths"]]
    assert all(p["backend"]["service"] == {"name": service["metadata"]["name"], "port": {"number": svc_port["port"]}} for p in paths)


def test_routing_hashes_the_session_header_like_the_fleet_router():
    policy = _one("BackendTrafficPolicy")
    route = _one("HTTPRoute")
    assert {"group": "gateway.networking.k8s.io", "kind": "HTTPRoute", "name": route["metadata"]["name"]} in policy["spec"]["targetRefs"]
    lb = policy["spec"]["loadBalancer"]
    assert lb["type"] == "ConsistentHash" and lb["consistentHash"] == {"type": "Header", "header": {"name": "X-Session-Id"}}
    annotations = _one("Ingress")["metadata"]["annotations"]
    assert "$http_x_session_id" in annotations["nginx.ingress.kubernetes.io/upstream-hash-by"]
    # the ingress body limit is the service's max_body_bytes (64 MiB)
    env = {e["name"]: e.get("value") for e in _one("Deployment")["spec"]["template"]["spec"]["containers"][0]["env"]}
    assert annotations["nginx.ingress.kubernetes.io/proxy-body-size"] == "64m" and int(env["RESWORLD_MAX_BODY_BYTES"]) == 64 * 2**20
