"""deploy/k8s, validated offline: core kinds against the Kubernetes schemas, custom
resources against deploy/k8s/schemas, and the properties a cluster needs from the
manifests (pod security, probes, drain, memory from measured RSS, session routing).

The base and each overlay are rendered here, without kustomize: resources, the
strategic-merge patches of the overlays (maps merge, lists of named items merge by
name, other lists are replaced: the subset of kustomize these patches use), images,
the namespace and the secret generators.
"""

from __future__ import annotations

import copy
import json
import re
import shlex
from pathlib import Path

import jsonschema
import kubernetes_validate
import pytest
import yaml

from resworld_fleet.router import RouterConfig, deadline_timeouts, nginx_conf
from service.settings import Settings

ROOT = Path(__file__).resolve().parents[2]
K8S = ROOT / "deploy" / "k8s"
BASE = K8S / "base"
SCHEMAS = K8S / "schemas"
KUBERNETES_VERSION = "1.30"
CUSTOM_SCHEMAS = {
    ("gateway.networking.k8s.io/v1", "Gateway"): "gateway.json",
    ("gateway.networking.k8s.io/v1", "HTTPRoute"): "httproute.json",
    ("gateway.envoyproxy.io/v1alpha1", "BackendTrafficPolicy"): "backendtrafficpolicy.json",
    ("gateway.envoyproxy.io/v1alpha1", "ClientTrafficPolicy"): "clienttrafficpolicy.json",
}
VENDORED = ("gateway.json", "httproute.json")
OVERLAYS = ("tiny", "official")
TARGETS = (BASE, *(K8S / "overlays" / o for o in OVERLAYS))
WORKLOADS = ("Deployment", "StatefulSet")
MIB = 2**20


# --- rendering -------------------------------------------------------------------------


def _kustomization(where: Path = BASE) -> dict:
    return yaml.safe_load((where / "kustomization.yaml").read_text())


def _merge(base, patch):
    """Strategic merge, the subset used here: maps merge, lists of named maps merge by name."""
    if isinstance(base, dict) and isinstance(patch, dict):
        out = dict(base)
        for key, value in patch.items():
            out[key] = _merge(base[key], value) if key in base else copy.deepcopy(value)
        return out
    named = lambda items: isinstance(items, list) and all(isinstance(i, dict) and "name" in i for i in items)  # noqa: E731
    if named(base) and named(patch) and patch:
        out = [dict(i) for i in base]
        for item in patch:
            index = next((n for n, b in enumerate(out) if b["name"] == item["name"]), None)
            if index is None:
                out.append(copy.deepcopy(item))
            else:
                out[index] = _merge(out[index], item)
        return out
    return copy.deepcopy(patch)


def _secret_env(path: Path) -> dict[str, str]:
    """A generator's env file; the committed .example stands in for the git-ignored real one."""
    source = path if path.exists() else path.with_name(path.name + ".example")
    pairs = [line.split("=", 1) for line in source.read_text().splitlines() if line.strip() and not line.startswith("#")]
    return {k: v for k, v in pairs}


def _pod_specs(doc: dict) -> list[dict]:
    return [doc["spec"]["template"]["spec"]] if doc["kind"] in WORKLOADS else []


def _containers(pod: dict) -> list[dict]:
    return pod.get("initContainers", []) + pod["containers"]


def _image_name(image: str) -> str:
    return image.rsplit(":", 1)[0] if ":" in image.rsplit("/", 1)[-1] else image


def _render(where: Path) -> list[dict]:
    kust = _kustomization(where)
    docs: list[dict] = []
    for resource in kust.get("resources", []):
        path = (where / resource).resolve()
        if path.is_dir():
            docs.extend(_render(path))
        else:
            docs.extend(d for d in yaml.safe_load_all(path.read_text()) if d is not None)
    for gen in kust.get("secretGenerator", []):
        data = {}
        for env in gen.get("envs", []):
            data.update(_secret_env(where / env))
        docs.append({"apiVersion": "v1", "kind": "Secret", "metadata": {"name": gen["name"]}, "type": "Opaque", "stringData": data})
    for patch in kust.get("patches", []):
        for p in yaml.safe_load_all((where / patch["path"]).read_text()):
            (index,) = [n for n, d in enumerate(docs) if (d["kind"], d["metadata"]["name"]) == (p["kind"], p["metadata"]["name"])]
            docs[index] = _merge(docs[index], p)
    for override in kust.get("images", []):
        for doc in docs:
            for pod in _pod_specs(doc):
                for c in _containers(pod):
                    if _image_name(c["image"]) == override["name"]:
                        tag = override.get("newTag", c["image"][len(override["name"]) + 1 :])
                        c["image"] = f"{override.get('newName', override['name'])}:{tag}"
    if "namespace" in kust:
        for doc in docs:
            if doc["kind"] != "Namespace":
                doc["metadata"]["namespace"] = kust["namespace"]
    return docs


def _one(docs: list[dict], kind: str, name: str | None = None) -> dict:
    found = [d for d in docs if d["kind"] == kind and (name is None or d["metadata"]["name"] == name)]
    assert len(found) == 1, f"expected one {kind} {name or ''}, found {len(found)}"
    return found[0]


def _serve(docs: list[dict]) -> tuple[dict, dict]:
    pod = _one(docs, "Deployment", "resworld-serve")["spec"]["template"]["spec"]
    (container,) = [c for c in pod["containers"] if c["name"] == "serve"]
    return pod, container


def _env(container: dict) -> dict[str, dict]:
    return {e["name"]: e for e in container["env"]}


def _quantity(q: str) -> float:
    """A memory quantity in bytes."""
    units = {"Ki": 2**10, "Mi": 2**20, "Gi": 2**30, "k": 1e3, "M": 1e6, "G": 1e9, "": 1}
    number, unit = re.fullmatch(r"([0-9.]+)([A-Za-z]*)", str(q)).groups()  # type: ignore[union-attr]
    return float(number) * units[unit]


def _valkey_args(container: dict) -> dict[str, str]:
    args = container["args"]
    return {args[i].lstrip("-"): args[i + 1] for i in range(0, len(args), 2)}


RENDERED = {t.relative_to(K8S).as_posix(): _render(t) for t in TARGETS}


def _all_docs() -> list[tuple[str, dict]]:
    return [(target, d) for target, docs in RENDERED.items() for d in docs]


# --- the files -------------------------------------------------------------------------


def test_kustomization_lists_every_manifest():
    listed = _kustomization()["resources"]
    on_disk = sorted(p.name for p in BASE.glob("*.yaml") if p.name != "kustomization.yaml")
    assert sorted(listed) == on_disk
    assert len(set(listed)) == len(listed)
    for overlay in OVERLAYS:
        kust = _kustomization(K8S / "overlays" / overlay)
        assert kust["resources"] == ["../../base"]
        assert sorted(p["path"] for p in kust["patches"]) == sorted(p.name for p in (K8S / "overlays" / overlay).glob("*.yaml") if p.name != "kustomization.yaml")


@pytest.mark.parametrize("target, doc", _all_docs(), ids=lambda v: v if isinstance(v, str) else f"{v['kind']}-{v['metadata']['name']}")
def test_manifest_is_valid(target, doc):
    key = (doc["apiVersion"], doc["kind"])
    if key in CUSTOM_SCHEMAS:
        schema = json.loads((SCHEMAS / CUSTOM_SCHEMAS[key]).read_text())
        jsonschema.Draft202012Validator.check_schema(schema)
        jsonschema.Draft202012Validator(schema).validate(doc)
        # the schemas leave metadata to the Kubernetes ObjectMeta schema
        kubernetes_validate.validate({"apiVersion": "v1", "kind": "ConfigMap", "metadata": doc["metadata"]}, KUBERNETES_VERSION, strict=True)
    else:
        # strict: a field the API does not know is an error, not silently dropped
        kubernetes_validate.validate(doc, KUBERNETES_VERSION, strict=True)


def _objects(node, path=()):
    """Every map inside ``node`` with its path."""
    if isinstance(node, dict):
        yield path, node
        for k, v in node.items():
            yield from _objects(v, (*path, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _objects(v, (*path, i))


@pytest.mark.parametrize("doc", [d for d in RENDERED["base"] if (d["apiVersion"], d["kind"]) in CUSTOM_SCHEMAS], ids=lambda d: f"{d['kind']}-{d['metadata']['name']}")
def test_custom_schemas_refuse_an_unknown_field_anywhere(doc):
    validator = jsonschema.Draft202012Validator(json.loads((SCHEMAS / CUSTOM_SCHEMAS[(doc["apiVersion"], doc["kind"])]).read_text()))
    for path, _ in _objects(doc):
        if path[:1] == ("metadata",):
            continue  # ObjectMeta: kubernetes_validate's, above
        broken = copy.deepcopy(doc)
        target = broken
        for step in path:
            target = target[step]
        target["misspeltField"] = "x"
        assert not validator.is_valid(broken), f"{doc['kind']} accepts an unknown field at {'.'.join(map(str, path)) or '(top)'}"


def test_vendored_schemas_say_where_they_came_from():
    readme = (SCHEMAS / "README.md").read_text()
    for name in CUSTOM_SCHEMAS.values():
        schema = json.loads((SCHEMAS / name).read_text())
        assert name in readme
        if name in VENDORED:
            assert "@kubernetes-models/gateway-api@0.5.1" in schema["$comment"] and "do not edit" in schema["$comment"]
        else:
            assert schema["$comment"].startswith("HAND-WRITTEN"), f"{name} is not vendored, so it must say so"
    assert "vendor.py" in readme and (SCHEMAS / "vendor.py").exists()


# --- the image and the model -------------------------------------------------------------


@pytest.mark.parametrize("target", RENDERED)
def test_images_are_registry_qualified_and_overridden_by_kustomize(target):
    overridable = {i["name"] for k in {BASE, K8S / target} for i in _kustomization(k).get("images", [])}
    for doc in RENDERED[target]:
        for pod in _pod_specs(doc):
            for c in _containers(pod):
                name = _image_name(c["image"])
                assert "." in name.split("/")[0], f"{c['image']} names no registry"
                assert name in overridable, f"{name} has no images: entry in the kustomization"


def _dockerfile_env() -> dict[str, str]:
    text = (ROOT / "Dockerfile").read_text()
    env = {}
    for line in re.findall(r"^ENV (.+)$", text, re.M):
        env.update(kv.split("=", 1) for kv in shlex.split(line))
    return env


@pytest.mark.parametrize("target", RENDERED)
def test_the_model_is_the_one_baked_into_the_image(target):
    docs = RENDERED[target]
    assert not [d for d in docs if d["kind"] in ("PersistentVolumeClaim", "PersistentVolume")]
    pod, serve = _serve(docs)
    model_dir = _env(serve)["RESWORLD_MODEL_DIR"]["value"]
    assert model_dir == _dockerfile_env()["RESWORLD_MODEL_DIR"]
    assert re.search(rf"^COPY .* {re.escape(model_dir)}$", (ROOT / "Dockerfile").read_text(), re.M)
    assert model_dir not in [m["mountPath"] for m in serve.get("volumeMounts", [])], "a volume would hide the image's model"
    for doc in docs:
        for p in _pod_specs(doc):
            assert all("persistentVolumeClaim" not in v for v in p.get("volumes", []))


def test_the_official_overlay_runs_the_image_with_the_official_model():
    tiny, official = (_serve(RENDERED[f"overlays/{o}"])[1] for o in ("tiny", "official"))
    assert official["image"] != tiny["image"] and official["image"].endswith("-official")
    # the patches merged into the base instead of replacing its lists
    assert {"RESWORLD_API_KEY", "RESWORLD_STORE_URL", "RESWORLD_REPLICA_ID"} <= _env(official).keys()
    assert official["startupProbe"]["httpGet"]["path"] == "/readyz"


# --- probes, drain, disruption, spread -------------------------------------------------


@pytest.mark.parametrize("target", RENDERED)
def test_probes_gate_on_readiness_and_restart_on_liveness(target):
    _, serve = _serve(RENDERED[target])
    assert serve["startupProbe"]["httpGet"]["path"] == "/readyz", "/healthz answers before the model is loaded"
    assert serve["readinessProbe"]["httpGet"]["path"] == "/readyz"
    assert serve["livenessProbe"]["httpGet"]["path"] == "/healthz"
    ports = {p["name"]: p["containerPort"] for p in serve["ports"]}
    for probe in ("readinessProbe", "livenessProbe", "startupProbe"):
        assert serve[probe]["httpGet"]["port"] in (ports["http"], "http")
    startup = serve["startupProbe"]
    assert startup["periodSeconds"] * startup["failureThreshold"] >= (300 if "official" in target else 60)


def test_shutdown_drains_within_the_grace_period():
    from service.cli import uvicorn_options

    pod, serve = _serve(RENDERED["base"])
    sleep = serve["lifecycle"]["preStop"]["exec"]["command"]
    assert sleep[0] == "sleep"
    graceful = uvicorn_options(Settings(model_dir=Path("/model")))["timeout_graceful_shutdown"]
    # the proxies drop the endpoint during the sleep; SIGTERM then lets uvicorn finish what it holds
    assert pod["terminationGracePeriodSeconds"] > int(sleep[1]) + graceful


def test_disruption_budget_and_spread_across_nodes():
    docs = RENDERED["base"]
    deployment = _one(docs, "Deployment", "resworld-serve")
    labels = deployment["spec"]["template"]["metadata"]["labels"]
    pdb = _one(docs, "PodDisruptionBudget", "resworld-serve")
    assert pdb["spec"]["selector"]["matchLabels"].items() <= labels.items()
    assert pdb["spec"].get("maxUnavailable", 0) == 1 or pdb["spec"]["minAvailable"] < deployment["spec"]["replicas"]
    spread = deployment["spec"]["template"]["spec"]["topologySpreadConstraints"]
    by_node = next(s for s in spread if s["topologyKey"] == "kubernetes.io/hostname")
    assert by_node["whenUnsatisfiable"] == "DoNotSchedule" and by_node["maxSkew"] == 1
    assert all(s["labelSelector"]["matchLabels"].items() <= labels.items() for s in spread)


# --- memory from measured RSS ------------------------------------------------------------


def _benchmark_rows() -> list[list[str]]:
    return [[c.strip() for c in line.strip("|").split("|")] for line in (ROOT / "docs" / "BENCHMARKS.md").read_text().splitlines() if line.startswith("|")]


def _measured() -> dict[str, dict[str, float]]:
    """Peak RSS after warm-up at batch 8 with the default arena (on for tiny, off for official),
    and the RSS a cached byte costs (docs/BENCHMARKS.md, section 7)."""
    rows = _benchmark_rows()
    peak = lambda model, arena: max(_quantity(r[4].replace(" ", "").replace("iB", "i")) for r in rows  # noqa: E731
                                    if len(r) == 7 and r[0].startswith(model) and r[1] == "8" and r[2] == arena)
    growth = max(float(r[6]) for r in rows if len(r) == 7 and r[0] in ("warp", "project") and re.fullmatch(r"[0-9.]+", r[6]))
    return {"tiny": {"peak": peak("tiny", "arena on"), "growth": growth},
            "official": {"peak": peak("official", "arena off"), "growth": growth}}


@pytest.mark.parametrize("overlay", OVERLAYS)
def test_memory_follows_the_measured_rss(overlay):
    measured = _measured()[overlay]
    docs = RENDERED[f"overlays/{overlay}"]
    _, serve = _serve(docs)
    env = _env(serve)
    need = measured["peak"] + measured["growth"] * int(env["RESWORLD_MAX_CACHED_BYTES"]["value"])
    limit = _quantity(serve["resources"]["limits"]["memory"])
    assert serve["resources"]["requests"]["memory"] == serve["resources"]["limits"]["memory"], "request = limit: not the first to be OOM-killed"
    assert 1.1 * need <= limit <= 1.5 * need, f"{overlay}: limit {limit / MIB:.0f} MiB for a measured need of {need / MIB:.0f} MiB"
    assert env["RESWORLD_MAX_BATCH_SIZE"]["value"] == "8", "the RSS was measured at batch 8"
    (valkey,) = _one(docs, "StatefulSet", "resworld-valkey")["spec"]["template"]["spec"]["containers"]
    maxmemory = _quantity(_valkey_args(valkey)["maxmemory"].replace("gb", "Gi").replace("mb", "Mi"))
    assert 1.25 * maxmemory <= _quantity(valkey["resources"]["limits"]["memory"]) == _quantity(valkey["resources"]["requests"]["memory"])


# --- Valkey, secrets, network ------------------------------------------------------------


def test_valkey_bounds_memory_persists_nothing_and_wants_the_secret_password():
    docs = RENDERED["base"]
    store = _one(docs, "StatefulSet", "resworld-valkey")
    (valkey,) = store["spec"]["template"]["spec"]["containers"]
    args = _valkey_args(valkey)
    assert "maxmemory" in args
    # volatile-*: the epoch key (no TTL) is never evicted, so an eviction never looks like an emptied store
    assert args["maxmemory-policy"] == "volatile-ttl"
    assert args["appendonly"] == "no" and args["save"] == "", "docs/deploy.md argues memory only"
    assert args["requirepass"] == "$(VALKEY_PASSWORD)"
    password = _env(valkey)["VALKEY_PASSWORD"]["valueFrom"]["secretKeyRef"]
    secret = _one(docs, "Secret", password["name"])
    assert password["key"] in secret["stringData"]
    # the replicas carry the same secret in the store URL (the kubelet expands $(VAR) of earlier variables)
    _, serve = _serve(docs)
    names = [e["name"] for e in serve["env"]]
    env = _env(serve)
    assert env["VALKEY_PASSWORD"]["valueFrom"]["secretKeyRef"] == password
    assert names.index("VALKEY_PASSWORD") < names.index("RESWORLD_STORE_URL")
    headless = _one(docs, "Service", store["spec"]["serviceName"])
    (port,) = headless["spec"]["ports"]
    assert env["RESWORLD_STORE_URL"]["value"] == f"redis://:$(VALKEY_PASSWORD)@{store['metadata']['name']}-0.{headless['metadata']['name']}:{port['port']}/0"
    Settings(model_dir=Path("/model"), store_url=env["RESWORLD_STORE_URL"]["value"].replace("$(VALKEY_PASSWORD)", "pw"))


def test_the_api_key_comes_from_a_secret():
    assert "api_key" in Settings.model_fields
    docs = RENDERED["base"]
    _, serve = _serve(docs)
    ref = _env(serve)["RESWORLD_API_KEY"]["valueFrom"]["secretKeyRef"]
    assert ref["key"] in _one(docs, "Secret", ref["name"])["stringData"]
    assert "optional" not in ref, "a missing key must stop the pod, not start it open"


def test_network_policies_let_only_the_replicas_reach_valkey():
    docs = RENDERED["base"]
    store_labels = _one(docs, "StatefulSet", "resworld-valkey")["spec"]["template"]["metadata"]["labels"]
    serve_labels = _one(docs, "Deployment", "resworld-serve")["spec"]["template"]["metadata"]["labels"]
    policies = [d for d in docs if d["kind"] == "NetworkPolicy"]
    (store_policy,) = [p for p in policies if p["spec"]["podSelector"]["matchLabels"].items() <= store_labels.items()]
    assert set(store_policy["spec"]["policyTypes"]) == {"Ingress", "Egress"} and store_policy["spec"]["egress"] == []
    (rule,) = store_policy["spec"]["ingress"]
    assert all(set(peer) == {"podSelector"} and peer["podSelector"]["matchLabels"].items() <= serve_labels.items() for peer in rule["from"])
    assert [p["port"] for p in rule["ports"]] == [6379]
    (serve_policy,) = [p for p in policies if p["spec"]["podSelector"]["matchLabels"].items() <= serve_labels.items()]
    assert set(serve_policy["spec"]["policyTypes"]) == {"Ingress", "Egress"}
    assert [p["port"] for r in serve_policy["spec"]["ingress"] for p in r["ports"]] == [8000]
    to_store = [r for r in serve_policy["spec"]["egress"] if any(peer.get("podSelector", {}).get("matchLabels", {}).items() <= store_labels.items() and "namespaceSelector" not in peer for peer in r["to"])]
    assert to_store and [p["port"] for p in to_store[0]["ports"]] == [6379]


# --- Pod Security "restricted" -----------------------------------------------------------

ALLOWED_VOLUMES = {"configMap", "csi", "downwardAPI", "emptyDir", "ephemeral", "persistentVolumeClaim", "projected", "secret"}


def test_namespace_enforces_restricted():
    labels = _one(RENDERED["base"], "Namespace")["metadata"]["labels"]
    assert labels["pod-security.kubernetes.io/enforce"] == "restricted"


@pytest.mark.parametrize("target, doc", [(t, d) for t, d in _all_docs() if d["kind"] in WORKLOADS], ids=lambda v: v if isinstance(v, str) else v["metadata"]["name"])
def test_every_container_meets_the_restricted_profile(target, doc):
    pod = doc["spec"]["template"]["spec"]
    pod_sc = pod.get("securityContext", {})
    for field in ("hostNetwork", "hostPID", "hostIPC"):
        assert not pod.get(field)
    for v in pod.get("volumes", []):
        assert set(v) - {"name"} <= ALLOWED_VOLUMES, f"volume {v['name']}"
    for c in _containers(pod):
        sc = c.get("securityContext", {})
        where = f"{doc['metadata']['name']}/{c['name']}"
        assert sc.get("runAsNonRoot", pod_sc.get("runAsNonRoot")) is True, where
        assert sc.get("runAsUser", pod_sc.get("runAsUser", 1)) != 0, where
        assert sc.get("seccompProfile", pod_sc.get("seccompProfile", {})).get("type") in ("RuntimeDefault", "Localhost"), where
        assert sc.get("allowPrivilegeEscalation") is False, where
        assert not sc.get("privileged"), where
        assert "ALL" in sc["capabilities"]["drop"] and set(sc["capabilities"].get("add", [])) <= {"NET_BIND_SERVICE"}, where
        assert sc.get("readOnlyRootFilesystem") is True, where
        assert all("hostPort" not in p for p in c.get("ports", [])), where
        assert not sc.get("procMount") and not sc.get("seLinuxOptions"), where


# --- entry points ------------------------------------------------------------------------


def _websocket_rule(rule: dict) -> bool:
    return any({"name": "Upgrade", "value": "websocket"} in [{"name": h["name"], "value": h["value"]} for h in m.get("headers", [])] for m in rule["matches"])


def test_websocket_streams_outlive_the_request_timeouts():
    docs = RENDERED["base"]
    router = RouterConfig(replicas=("127.0.0.1:1",), port=1, prefix=Path("/router"))
    deadline = deadline_timeouts(Settings(model_dir=Path("/model")).request_timeout_s)
    for route in (d for d in docs if d["kind"] == "HTTPRoute"):
        rules = route["spec"]["rules"]
        assert [r["timeouts"]["request"] for r in rules if _websocket_rule(r)] == ["0s"], "a route timeout would cut every stream"
        for rule in (r for r in rules if not _websocket_rule(r)):
            assert int(rule["timeouts"]["request"].rstrip("s")) >= deadline["retry_timeout_s"]
    client = _one(docs, "ClientTrafficPolicy")["spec"]
    assert int(client["timeout"]["http"]["streamIdleTimeout"].rstrip("s")) == router.stream_timeout_s
    assert "requestReceivedTimeout" not in client["timeout"]["http"], "a websocket's request never ends"
    ingresses = {i["metadata"]["name"]: i["metadata"]["annotations"] for i in docs if i["kind"] == "Ingress"}
    streams = ingresses["resworld-serve-streams"]
    assert int(streams["nginx.ingress.kubernetes.io/proxy-read-timeout"]) == int(streams["nginx.ingress.kubernetes.io/proxy-send-timeout"]) == router.stream_timeout_s
    plain = ingresses["resworld-serve"]
    assert int(plain["nginx.ingress.kubernetes.io/proxy-read-timeout"]) == deadline["read_timeout_s"]


def test_a_failed_attempt_is_retried_on_another_replica():
    for policy in (d for d in RENDERED["base"] if d["kind"] == "BackendTrafficPolicy"):
        retry = policy["spec"]["retry"]
        assert retry["numRetries"] >= 1 and "connect-failure" in retry["retryOn"]["triggers"]
        assert {502, 503} <= set(retry["retryOn"]["httpStatusCodes"])
        assert policy["spec"]["healthCheck"]["passive"]["baseEjectionTime"] == f"{RouterConfig(replicas=('127.0.0.1:1',), port=1, prefix=Path('/r')).fail_timeout_s:g}s"
    # Envoy retries only a request whose whole body it still holds
    buffer = _one(RENDERED["base"], "ClientTrafficPolicy")["spec"]["connection"]["bufferLimit"]
    assert _quantity(buffer) >= Settings(model_dir=Path("/model")).max_body_bytes
    for annotations in (d["metadata"]["annotations"] for d in RENDERED["base"] if d["kind"] == "Ingress"):
        assert "error" in annotations["nginx.ingress.kubernetes.io/proxy-next-upstream"].split()


def test_routing_hashes_the_session_header_or_query_like_the_fleet_router():
    docs = RENDERED["base"]
    fleet = nginx_conf(RouterConfig(replicas=("127.0.0.1:1",), port=1, prefix=Path("/router")))
    assert "$http_x_session_id" in fleet and "$arg_session_id" in fleet
    routes = {d["metadata"]["name"]: d for d in docs if d["kind"] == "HTTPRoute"}
    keys = {}
    for policy in (d for d in docs if d["kind"] == "BackendTrafficPolicy"):
        lb = policy["spec"]["loadBalancer"]
        assert lb["type"] == "ConsistentHash"
        ((target,),) = [[t["name"] for t in policy["spec"]["targetRefs"] if t["kind"] == "HTTPRoute"]]
        keys[target] = lb["consistentHash"]
    assert keys.keys() == routes.keys(), "every route has its hash policy"
    by_header = [r for r, k in keys.items() if k == {"type": "Header", "header": {"name": "X-Session-Id"}}]
    by_query = [r for r, k in keys.items() if k == {"type": "QueryParams", "queryParams": [{"name": "session_id"}]}]
    assert len(by_header) == len(by_query) == 1
    # the query route takes exactly the header route's requests that carry ?session_id=
    strip = lambda rules: [{**r, "matches": [{k: v for k, v in m.items() if k != "queryParams"} for m in r["matches"]]} for r in rules]  # noqa: E731
    header_rules, query_rules = routes[by_header[0]]["spec"]["rules"], routes[by_query[0]]["spec"]["rules"]
    assert strip(query_rules) == header_rules
    for rule in query_rules:
        for match in rule["matches"]:
            (param,) = match["queryParams"]
            assert param["name"] == "session_id" and re.fullmatch(param["value"], "demo-0")
    for ingress in (d for d in docs if d["kind"] == "Ingress"):
        annotations = ingress["metadata"]["annotations"]
        assert annotations["nginx.ingress.kubernetes.io/upstream-hash-by"] == "$http_x_session_id$arg_session_id"
        # the ingress body limit is the service's max_body_bytes (64 MiB)
        env = {e["name"]: e.get("value") for e in _serve(docs)[1]["env"]}
        assert annotations["nginx.ingress.kubernetes.io/proxy-body-size"] == "64m" and int(env["RESWORLD_MAX_BODY_BYTES"]) == 64 * MIB


def test_names_labels_and_ports_agree():
    docs = RENDERED["base"]
    deployment = _one(docs, "Deployment", "resworld-serve")
    pod_meta = deployment["spec"]["template"]["metadata"]
    pod, container = _serve(docs)
    container_ports = {p["name"]: p["containerPort"] for p in container["ports"]}
    assert deployment["spec"]["selector"]["matchLabels"].items() <= pod_meta["labels"].items()
    assert str(container_ports["http"]) == _env(container)["RESWORLD_PORT"]["value"] == _dockerfile_env()["RESWORLD_PORT"]

    service = _one(docs, "Service", "resworld-serve")
    assert service["spec"]["selector"].items() <= pod_meta["labels"].items()
    (svc_port,) = service["spec"]["ports"]
    target = svc_port["targetPort"]
    assert (container_ports.get(target) if isinstance(target, str) else target) == container_ports["http"] == 8000

    # the replica id comes from the pod name
    assert _env(container)["RESWORLD_REPLICA_ID"]["valueFrom"]["fieldRef"]["fieldPath"] == "metadata.name"
    store = _one(docs, "StatefulSet", "resworld-valkey")
    headless = _one(docs, "Service", store["spec"]["serviceName"])
    assert headless["spec"]["clusterIP"] == "None"
    assert headless["spec"]["selector"].items() <= store["spec"]["template"]["metadata"]["labels"].items()
    assert store["spec"]["selector"]["matchLabels"].items() <= store["spec"]["template"]["metadata"]["labels"].items()
    (valkey,) = store["spec"]["template"]["spec"]["containers"]
    (store_port,) = headless["spec"]["ports"]
    assert store_port["targetPort"] == valkey["ports"][0]["containerPort"]
    assert {m["name"] for m in valkey["volumeMounts"]} <= {v["name"] for v in store["spec"]["template"]["spec"]["volumes"]}
    assert {m["name"] for m in container["volumeMounts"]} <= {v["name"] for v in pod["volumes"]}

    # both entry points send traffic to the replicas' Service
    gateway = _one(docs, "Gateway")
    listeners = {l["name"] for l in gateway["spec"]["listeners"]}
    for route in (d for d in docs if d["kind"] == "HTTPRoute"):
        backends = [b for rule in route["spec"]["rules"] for b in rule["backendRefs"]]
        assert backends and all(b["name"] == service["metadata"]["name"] and b["port"] == svc_port["port"] for b in backends)
        assert all(p["name"] == gateway["metadata"]["name"] and p.get("sectionName", "http") in listeners for p in route["spec"]["parentRefs"])
    for policy in (d for d in docs if d["kind"] == "ClientTrafficPolicy"):
        assert policy["spec"]["targetRefs"] == [{"group": "gateway.networking.k8s.io", "kind": "Gateway", "name": gateway["metadata"]["name"]}]
    for ingress in (d for d in docs if d["kind"] == "Ingress"):
        paths = [p for rule in ingress["spec"]["rules"] for p in rule["http"]["paths"]]
        assert all(p["backend"]["service"] == {"name": service["metadata"]["name"], "port": {"number": svc_port["port"]}} for p in paths)
