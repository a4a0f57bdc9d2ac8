"""deploy/, checked offline: each kustomization rendered here (a renderer of the part of kustomize
they use, which refuses any field it does not implement), every built-in kind validated against
Kubernetes 1.37's own schemas (kubernetes-validate, strict: every field known), the two custom
resources against schemas written here from their CRDs, and every number checked against the
service itself: probe paths, port, drain time, metrics, settings, user, writable paths, memory.
Then the service is run as a pod runs it (a read-only root filesystem), and a stream is moved from
a draining pod to another behind a round-robin proxy, as behind a Kubernetes Service."""

from __future__ import annotations

import asyncio
import contextlib
import copy
import json
import os
import re
import shutil
import signal
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import jsonschema  # type: ignore[import-untyped]
import kubernetes_validate  # type: ignore[import-untyped]
import pytest
import yaml  # type: ignore[import-untyped]
from fastapi.routing import iter_route_contexts
from pydantic import ValidationError

from app.main import create_app
from app.metrics import Metrics
from app.settings import Settings

from .helpers import free_port, running_service

ROOT = Path(__file__).resolve().parents[1]  # tests/conftest.py's
DEPLOY = ROOT / "deploy"
KUBERNETES = "1.37.0"
# what a reader applies: kubectl apply -k deploy/ (or deploy/api-keys/, or deploy/kserve/)
OVERLAYS = ("", "api-keys", "kserve")
ADAPTER_CONFIG = DEPLOY / "prometheus-adapter" / "adapter-config.yaml"
# app/server.py: at the drain's end the connections already accepted get up to 0.2 + 1.0 s for
# their last answers (docs/operations.md, "Draining")
LAST_ANSWERS_S = 1.2
# a hand pointing straight down at the object "below" (tests/helpers.py's pointing_hand)
HAND = [[300, 200], [320, 220], [330, 240], [332, 260], [330, 275],  # wrist, thumb
        [300, 270], [300, 290], [300, 310], [300, 330],  # index, straight down
        [290, 265], [290, 285], [292, 280], [293, 270],  # the other three folded
        [280, 265], [280, 285], [282, 280], [283, 270],
        [270, 265], [270, 285], [272, 280], [273, 270]]  # fmt: skip
OBJECTS = [
    {"label": "below", "centroid": [300, 420]},
    {"label": "aside", "box": [500, 100, 560, 160]},
]
KEYPOINTS = {"image": {"width": 640, "height": 480}, "hands": [{"landmarks": HAND}],
             "objects": OBJECTS}  # fmt: skip
FRAME = ROOT / "tests" / "data" / "hand_photos" / "demo_pointing.png"

Manifest = dict[str, Any]


# -- a renderer for the part of kustomize deploy/ uses

IMPLEMENTED = {"apiVersion", "kind", "resources", "namespace", "labels", "images", "patches"}
CLUSTER_SCOPED = {"Namespace"}


def render(directory: Path, visiting: tuple[Path, ...] = ()) -> list[Manifest]:
    """``kustomize build directory``, for the fields implemented here (any other field of a
    kustomization is an error, so that nothing it says is silently dropped): ``resources`` (files
    inside the kustomization's folder, or folders with a kustomization of their own, rendered
    first, none of them containing a kustomization being built), ``patches`` (JSON 6902
    ``add`` / ``replace``, targeted by kind and name), ``namespace`` (every namespaced object),
    ``labels`` (``pairs`` on each object's metadata, not on selectors or templates: what
    kustomize does without ``includeSelectors`` / ``includeTemplates``) and ``images`` (every
    ``containers`` / ``initContainers`` entry at any depth, as kustomize's image transformer
    does)."""
    path = directory / "kustomization.yaml"
    k = yaml.safe_load(path.read_text())
    unknown = set(k) - IMPLEMENTED
    if unknown:
        raise ValueError(
            f"{path}: fields the test's renderer does not implement: {sorted(unknown)}"
        )
    if (k.get("apiVersion"), k.get("kind")) != ("kustomize.config.k8s.io/v1beta1", "Kustomization"):
        raise ValueError(f"{path}: not a kustomize.config.k8s.io/v1beta1 Kustomization")
    objects: list[Manifest] = []
    visiting = (*visiting, directory.resolve())
    for entry in k.get("resources", []):
        resource = (directory / entry).resolve()
        if resource.is_dir():
            # kustomize's loader: a folder that is or contains one being built is a cycle
            if any(root.is_relative_to(resource) for root in visiting):
                raise ValueError(f"{path}: {entry} contains a kustomization being built (cycle)")
            objects += render(resource, visiting)
        elif resource.is_relative_to(directory.resolve()):
            objects += [d for d in yaml.safe_load_all(resource.read_text()) if d is not None]
        else:  # kustomize's load restrictor refuses files from outside the folder
            raise ValueError(f"{path}: {entry} lies outside {directory}")
    for patch in k.get("patches", []):
        apply_patch(objects, patch, path)
    if "namespace" in k:
        for o in objects:
            if o["kind"] not in CLUSTER_SCOPED:
                o["metadata"]["namespace"] = k["namespace"]
    for entry in k.get("labels", []):
        if set(entry) != {"pairs"}:
            raise ValueError(f"{path}: labels may have only pairs here, not {sorted(entry)}")
        for o in objects:
            o["metadata"].setdefault("labels", {}).update(entry["pairs"])
    for image in k.get("images", []):
        if not set(image) <= {"name", "newName", "newTag"}:
            raise ValueError(f"{path}: images may have name, newName and newTag only")
        for o in objects:
            set_image(o, image)
    ids = [(o["kind"], o["metadata"].get("namespace"), o["metadata"]["name"]) for o in objects]
    if len(set(ids)) != len(ids):
        raise ValueError(f"{path}: an object is defined twice: {sorted(ids)}")
    return objects


def apply_patch(objects: list[Manifest], patch: dict[str, Any], path: Path) -> None:
    if set(patch) != {"target", "patch"} or not set(patch["target"]) <= {"kind", "name"}:
        raise ValueError(f"{path}: a patch here has a target (kind, name) and a patch only")
    ops = yaml.safe_load(patch["patch"])
    if not isinstance(ops, list):
        raise ValueError(f"{path}: only JSON 6902 patches (a list of operations) are implemented")
    targets = [o for o in objects if all(
        (o["kind"] if key == "kind" else o["metadata"]["name"]) == value
        for key, value in patch["target"].items())]  # fmt: skip
    if not targets:
        raise ValueError(f"{path}: the patch's target {patch['target']} matches nothing")
    for target in targets:
        for op in ops:
            if set(op) != {"op", "path", "value"} or op["op"] not in ("add", "replace"):
                raise ValueError(f"{path}: only add and replace operations are implemented: {op}")
            keys = [p.replace("~1", "/").replace("~0", "~") for p in op["path"].split("/")[1:]]
            node: Any = target
            for key in keys[:-1]:
                node = node[int(key)] if isinstance(node, list) else node[key]
            last, value = keys[-1], copy.deepcopy(op["value"])
            if isinstance(node, list):
                if last == "-" and op["op"] == "add":
                    node.append(value)
                elif op["op"] == "add":
                    node.insert(int(last), value)
                else:
                    node[int(last)] = value
            elif op["op"] == "replace" and last not in node:
                raise ValueError(f"{path}: replace of a missing {op['path']}")
            else:
                node[last] = value


def image_name(image: str) -> tuple[str, str | None]:
    """``registry/name:tag`` -> (``registry/name``, ``tag``)."""
    image = image.split("@", 1)[0]
    name, _, tag = image.rpartition(":")
    return (name, tag) if name and "/" not in tag else (image, None)


def set_image(node: Any, image: dict[str, str]) -> None:
    if isinstance(node, dict):
        for key, value in node.items():
            if key in ("containers", "initContainers") and isinstance(value, list):
                for c in value:
                    name, tag = image_name(c.get("image", ""))
                    if name == image["name"]:
                        new_tag = image.get("newTag", tag)
                        c["image"] = image.get("newName", name) + (f":{new_tag}" if new_tag else "")
            set_image(value, image)
    elif isinstance(node, list):
        for value in node:
            set_image(value, image)


def rendered(overlay: str = "") -> list[Manifest]:
    return render(DEPLOY / overlay if overlay else DEPLOY)


def one(objects: list[Manifest], kind: str) -> Manifest:
    found = [o for o in objects if o["kind"] == kind]
    assert len(found) == 1, f"{len(found)} {kind}"
    return found[0]


def pod_specs(objects: list[Manifest]) -> Iterator[tuple[str, Manifest]]:
    """Each pod spec in ``objects``: a Deployment's template, an InferenceService's predictor."""
    for o in objects:
        if o["kind"] == "Deployment":
            yield f"Deployment/{o['metadata']['name']}", o["spec"]["template"]["spec"]
        elif o["kind"] == "InferenceService":
            yield f"InferenceService/{o['metadata']['name']}", o["spec"]["predictor"]


def test_the_renderer_refuses_what_it_does_not_implement(tmp_path: Path) -> None:
    """A kustomization field the renderer does not know (configMapGenerator, namePrefix), a file
    from outside the kustomization's folder, a folder above it (kustomize's cycle) or a
    strategic-merge patch is an error, never ignored."""
    (tmp_path / "cm.yaml").write_text("apiVersion: v1\nkind: ConfigMap\nmetadata: {name: x}\n")
    head = "apiVersion: kustomize.config.k8s.io/v1beta1\nkind: Kustomization\n"
    (tmp_path / "a").mkdir()
    for body, says in [
        ("configMapGenerator: [{name: x, literals: [A=1]}]\n", "does not implement"),
        ("resources: [../cm.yaml]\n", "outside"),
        ("resources: [..]\n", "cycle"),
        ("resources: [../cm.yaml]\nnamePrefix: x-\n", "does not implement"),
    ]:
        (tmp_path / "a" / "kustomization.yaml").write_text(head + body)
        with pytest.raises(ValueError, match=says):
            render(tmp_path / "a")
    patch = "patches: [{target: {kind: ConfigMap, name: x}, patch: 'data: {A: b}'}]\n"
    (tmp_path / "kustomization.yaml").write_text(head + "resources: [cm.yaml]\n" + patch)
    with pytest.raises(ValueError, match="JSON 6902"):
        render(tmp_path)


def test_the_overlays_render_with_the_image_namespace_and_labels_they_set() -> None:
    """deploy/ gives the namespace and the base; every object lands in namespace mmitf with the
    part-of label; the images: entry sets the container image (the reader's registry and tag)."""
    objects = rendered()
    assert sorted(o["kind"] for o in objects) == sorted([
        "Namespace", "ConfigMap", "Deployment", "Service", "PodDisruptionBudget",
        "HorizontalPodAutoscaler", "ServiceMonitor"])  # fmt: skip
    base = yaml.safe_load((DEPLOY / "base" / "kustomization.yaml").read_text())
    (image,) = base["images"]
    for overlay in OVERLAYS:
        for o in rendered(overlay):
            assert o["metadata"]["labels"]["app.kubernetes.io/part-of"] == "mmitf"
            assert o["metadata"].get("namespace") == (None if o["kind"] == "Namespace" else "mmitf")
        for _, spec in pod_specs(rendered(overlay)):
            assert [c["image"] for c in spec["containers"]] == [
                f"{image['newName']}:{image['newTag']}"
            ]


def test_every_builtin_kind_validates_against_kubernetes_1_37_strictly() -> None:
    """Every object of every overlay, and the Prometheus adapter's ConfigMap, but the two custom
    resources: kubernetes-validate's bundled schemas for 1.37, strict (an unknown field fails)."""
    objects = [o for overlay in OVERLAYS for o in rendered(overlay)]
    objects += list(yaml.safe_load_all(ADAPTER_CONFIG.read_text()))
    checked = set()
    for o in objects:
        if o["kind"] in CUSTOM_RESOURCES:
            continue
        assert kubernetes_validate.validate(o, KUBERNETES, strict=True) == "1.37"
        checked.add(o["kind"])
    assert checked == {"Namespace", "ConfigMap", "Deployment", "Service", "PodDisruptionBudget",
                       "HorizontalPodAutoscaler"}  # fmt: skip
    with pytest.raises(kubernetes_validate.ValidationError):  # strict means strict
        bad = copy.deepcopy(one(rendered(), "Service"))
        bad["spec"]["ports"][0]["targetport"] = 8000
        kubernetes_validate.validate(bad, KUBERNETES, strict=True)


# -- the two custom resources: schemas written from their CRDs' fields (kubernetes-validate has
# none). Field names as the CRDs spell them: prometheus-operator's
# monitoring.coreos.com_servicemonitors.yaml and KServe's serving.kserve.io_inferenceservices.yaml
# (ComponentExtensionSpec beside an inline PodSpec, pkg/apis/serving/v1beta1). Only what deploy/
# may use is allowed, so a misspelt field fails here as kubectl would fail it.

NAME = {"type": "string", "pattern": r"^[a-z0-9]([-a-z0-9]*[a-z0-9])?$", "maxLength": 63}
STRING_MAP = {"type": "object", "additionalProperties": {"type": "string"}}
METADATA = {
    "type": "object",
    "required": ["name"],
    "additionalProperties": False,
    "properties": {"name": NAME, "namespace": NAME, "labels": STRING_MAP,
                   "annotations": STRING_MAP},
}  # fmt: skip
LABEL_SELECTOR = {
    "type": "object",
    "additionalProperties": False,
    "properties": {
        "matchLabels": STRING_MAP,
        "matchExpressions": {"type": "array", "items": {
            "type": "object", "required": ["key", "operator"], "additionalProperties": False,
            "properties": {"key": {"type": "string"},
                           "operator": {"enum": ["In", "NotIn", "Exists", "DoesNotExist"]},
                           "values": {"type": "array", "items": {"type": "string"}}}}},
    },
}  # fmt: skip
# the CRD's own pattern for interval and scrapeTimeout
DURATION = {
    "type": "string",
    "pattern": r"^(0|(([0-9]+)y)?(([0-9]+)w)?(([0-9]+)d)?(([0-9]+)h)?(([0-9]+)m)?(([0-9]+)s)?"
    r"(([0-9]+)ms)?)$",
}


def custom_resource(api_version: str, kind: str, spec: dict[str, Any]) -> dict[str, Any]:
    return {
        "type": "object",
        "required": ["apiVersion", "kind", "metadata", "spec"],
        "additionalProperties": False,
        "properties": {"apiVersion": {"const": api_version}, "kind": {"const": kind},
                       "metadata": METADATA, "spec": spec},
    }  # fmt: skip


SERVICE_MONITOR = custom_resource("monitoring.coreos.com/v1", "ServiceMonitor", {
    "type": "object",
    "required": ["selector", "endpoints"],
    "additionalProperties": False,
    "properties": {
        "selector": LABEL_SELECTOR,
        "namespaceSelector": {"type": "object", "additionalProperties": False, "properties": {
            "any": {"type": "boolean"}, "matchNames": {"type": "array"}}},
        "jobLabel": {"type": "string"},
        "targetLabels": {"type": "array", "items": {"type": "string"}},
        "podTargetLabels": {"type": "array", "items": {"type": "string"}},
        "endpoints": {"type": "array", "minItems": 1, "items": {
            "type": "object",
            "additionalProperties": False,
            "properties": {
                "port": {"type": "string"},
                "targetPort": {"type": ["integer", "string"]},
                "path": {"type": "string", "pattern": "^/"},
                "scheme": {"enum": ["http", "https", "HTTP", "HTTPS"]},
                "interval": DURATION,
                "scrapeTimeout": DURATION,
                "honorLabels": {"type": "boolean"},
                "relabelings": {"type": "array"},
                "metricRelabelings": {"type": "array"},
            },
        }},
    },
})  # fmt: skip
# ComponentExtensionSpec's fields; the rest of a predictor is a PodSpec, validated as one
PREDICTOR_EXTENSION = {
    "minReplicas": {"type": "integer", "minimum": 0},
    "maxReplicas": {"type": "integer", "minimum": 0},
    "scaleTarget": {"type": "integer", "minimum": 1},
    "scaleMetric": {"enum": ["cpu", "memory", "concurrency", "rps"]},
    "scaleMetricType": {"enum": ["Utilization", "AverageValue", "Value"]},
    "containerConcurrency": {"type": "integer", "minimum": 0},
    "timeout": {"type": "integer", "minimum": 1},
    "canaryTrafficPercent": {"type": "integer", "minimum": 0, "maximum": 100},
    "labels": STRING_MAP,
    "annotations": STRING_MAP,
}
INFERENCE_SERVICE = custom_resource("serving.kserve.io/v1beta1", "InferenceService", {
    "type": "object",
    "required": ["predictor"],
    "additionalProperties": False,
    "properties": {"predictor": {"type": "object", "required": ["containers"],
                                 "properties": PREDICTOR_EXTENSION}},
})  # fmt: skip
CUSTOM_RESOURCES = {"ServiceMonitor": SERVICE_MONITOR, "InferenceService": INFERENCE_SERVICE}
DEPLOYMENT_MODES = {"Standard", "RawDeployment", "Knative", "Serverless"}  # KServe's, old and new


def test_the_custom_resources_match_their_crds_fields() -> None:
    """ServiceMonitor and InferenceService against the schemas above (written from the CRDs'
    documented fields, since kubernetes-validate has no schema for them); the predictor, less
    KServe's own fields, is a PodSpec and validates as one (Kubernetes 1.37, strict); it is a
    custom container, KServe's kserve-container, that says its protocol with PROTOCOL=v2 (a
    custom predictor has no protocolVersion field: that belongs to predictor.model)."""
    monitor = one(rendered(), "ServiceMonitor")
    jsonschema.validate(monitor, SERVICE_MONITOR)
    isvc = one(rendered("kserve"), "InferenceService")
    jsonschema.validate(isvc, INFERENCE_SERVICE)
    assert isvc["metadata"]["annotations"]["serving.kserve.io/deploymentMode"] in DEPLOYMENT_MODES
    predictor = isvc["spec"]["predictor"]
    pod = {k: v for k, v in predictor.items() if k not in PREDICTOR_EXTENSION}
    as_pod = {"apiVersion": "v1", "kind": "Pod", "metadata": {"name": "predictor"}, "spec": pod}
    kubernetes_validate.validate(as_pod, KUBERNETES, strict=True)
    (container,) = predictor["containers"]
    assert container["name"] == "kserve-container"
    assert {"name": "PROTOCOL", "value": "v2"} in container["env"]
    misspelt: list[dict[str, Any]] = [{"endpoints": [{"port": "http", "intervall": "15s"}]}]
    for bad in [*misspelt, {"endpoints": []}]:
        with pytest.raises(jsonschema.ValidationError):
            jsonschema.validate({**monitor, "spec": {**monitor["spec"], **bad}}, SERVICE_MONITOR)


def test_the_inferenceservice_runs_the_pod_the_deployment_runs() -> None:
    """KServe's predictor is the Deployment's pod but for the container's name, its port's name,
    PROTOCOL and the protocol's probe paths: the same image, settings, resources, probe timings,
    preStop, grace period, user, securityContext and writable /tmp, so that the two cannot
    drift apart."""
    ((_, deployment),) = pod_specs(rendered())
    ((_, predictor),) = pod_specs(rendered("kserve"))
    for key in ("enableServiceLinks", "automountServiceAccountToken",
                "terminationGracePeriodSeconds", "securityContext", "volumes"):  # fmt: skip
        assert predictor[key] == deployment[key], key
    ((ours,), (theirs,)) = deployment["containers"], predictor["containers"]
    for key in ("image", "imagePullPolicy", "envFrom", "lifecycle", "resources",
                "securityContext", "volumeMounts"):  # fmt: skip
        assert theirs[key] == ours[key], key
    assert [e for e in theirs["env"] if e["name"] != "PROTOCOL"] == ours["env"]
    assert {**theirs["ports"][0], "name": "http"} == ours["ports"][0]
    for probe in ("startupProbe", "livenessProbe", "readinessProbe"):
        timings = {k: v for k, v in ours[probe].items() if k != "httpGet"}
        assert {k: v for k, v in theirs[probe].items() if k != "httpGet"} == timings, probe


# -- the numbers, against the service


def app_routes() -> dict[str, set[str]]:
    """Each path the app serves, with its methods (``WEBSOCKET`` for a websocket route)."""
    app = create_app(Settings())
    return {rc.path: set(rc.methods) if rc.methods is not None else {"WEBSOCKET"}
            for rc in iter_route_contexts(app.routes) if rc.path}  # fmt: skip


def dockerfile() -> str:
    return (ROOT / "Dockerfile").read_text()


def settings_of(objects: list[Manifest]) -> dict[str, str]:
    data: dict[str, str] = one(objects, "ConfigMap")["data"]
    return data


def test_probes_and_ports_are_the_services() -> None:
    """Each probe GETs a route the app serves (liveness and startup /healthz, readiness /readyz;
    under KServe the protocol's /v2/health/live and /v2/health/ready) on the container's one
    port, which is the Dockerfile's EXPOSE, its ENV MMITF_PORT, the ConfigMap's and the
    settings' default; the Service sends port 80 there by the port's name."""
    routes = app_routes()
    exposed = int(re.search(r"^EXPOSE (\d+)$", dockerfile(), re.M).group(1))  # type: ignore[union-attr]
    assert f"MMITF_PORT={exposed}" in dockerfile()
    assert Settings.model_fields["port"].default == exposed
    expected = {"": {"startupProbe": "/healthz", "livenessProbe": "/healthz",
                     "readinessProbe": "/readyz"},
                "kserve": {"startupProbe": "/v2/health/live", "livenessProbe": "/v2/health/live",
                           "readinessProbe": "/v2/health/ready"}}  # fmt: skip
    for overlay, probes in expected.items():
        objects = rendered(overlay)
        assert int(settings_of(objects)["MMITF_PORT"]) == exposed
        grpc_port = int(settings_of(objects)["MMITF_GRPC_PORT"])
        assert grpc_port == Settings.model_fields["grpc_port"].default
        assert f"EXPOSE {grpc_port}" in dockerfile()
        for _, spec in pod_specs(objects):
            (container,) = spec["containers"]
            port, grpc = container["ports"]
            assert port["containerPort"] == exposed and port["protocol"] == "TCP"
            assert grpc["containerPort"] == grpc_port and grpc["protocol"] == "TCP"
            assert grpc["name"] == ("h2c" if overlay == "kserve" else "grpc")
            for probe, path in probes.items():
                get = container[probe]["httpGet"]
                assert get["path"] == path and "GET" in routes[path]
                assert get["port"] in (port["name"], exposed)
    service = one(rendered(), "Service")
    port, grpc = service["spec"]["ports"]
    assert (port["name"], port["port"], port["targetPort"]) == ("http", 80, "http")
    assert (grpc["name"], grpc["targetPort"], grpc["appProtocol"]) == (
        "grpc", "grpc", "kubernetes.io/h2c")  # fmt: skip
    # what KServe and the clients call besides: the protocol's inference, the stream, metrics
    assert "POST" in routes["/v2/models/{name}/infer"] and "GET" in routes["/metrics"]
    assert routes["/stream"] == {"WEBSOCKET"}


def uvicorn_graceful_timeout(settings: Settings, monkeypatch: pytest.MonkeyPatch) -> float:
    """The ``timeout_graceful_shutdown`` app/server.py gives uvicorn with these settings."""
    import uvicorn

    import app.server

    seen: dict[str, Any] = {}

    class Config:
        def __init__(self, app: Any, **options: Any) -> None:
            seen.update(options)

    class Server:
        def __init__(self, config: Any, state: Any) -> None:
            pass

        def run(self) -> None:
            pass

    monkeypatch.setattr(uvicorn, "Config", Config)
    monkeypatch.setattr(app.server, "DrainingServer", Server)
    app.server.serve(settings)
    return float(seen["timeout_graceful_shutdown"])


def test_the_grace_period_covers_the_prestop_sleep_and_the_drain(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """terminationGracePeriodSeconds counts from the pod's deletion: the preStop sleep (a
    lifecycle sleep action: the image promises no shell), then SIGTERM's drain (up to
    MMITF_DRAIN_S, the ConfigMap's), the last answers (1.2 s), uvicorn's graceful shutdown (as
    app/server.py sets it) and the queues' own stop (up to MMITF_DRAIN_S again) all fit before
    the SIGKILL, with under 10 s to spare; the same in both pod specs."""
    for overlay in ("", "kserve"):
        objects = rendered(overlay)
        drain_s = float(settings_of(objects).get("MMITF_DRAIN_S", Settings().drain_s))
        graceful = uvicorn_graceful_timeout(Settings(drain_s=drain_s), monkeypatch)
        for where, spec in pod_specs(objects):
            (container,) = spec["containers"]
            assert set(container["lifecycle"]) == {"preStop"}
            pre_stop = container["lifecycle"]["preStop"]
            assert set(pre_stop) == {"sleep"}, where
            sleep = pre_stop["sleep"]["seconds"]
            assert 3 <= sleep <= 15, where  # endpoint removal reaches every node in seconds
            needed = sleep + drain_s + LAST_ANSWERS_S + graceful + drain_s
            grace = spec["terminationGracePeriodSeconds"]
            assert needed <= grace < needed + 10, (where, needed, grace)


def test_the_autoscaler_scales_on_cpu_and_a_queue_depth_the_service_exports() -> None:
    """The HPA targets the Deployment; its CPU utilisation is of a request of one core (one
    process serves on one core: request = limit = 1); its Pods metric is a gauge the service's
    /metrics exports, which the Prometheus adapter's rule (deploy/prometheus-adapter/) serves
    under the same name, per pod and namespace; at least two pods, of which the disruption
    budget lets one go at a time."""
    objects = rendered()
    hpa, deployment = one(objects, "HorizontalPodAutoscaler"), one(objects, "Deployment")
    ref = hpa["spec"]["scaleTargetRef"]
    assert (ref["apiVersion"], ref["kind"], ref["name"]) == (
        "apps/v1", "Deployment", deployment["metadata"]["name"])  # fmt: skip
    assert "replicas" not in deployment["spec"]  # the HPA owns it
    (container,) = deployment["spec"]["template"]["spec"]["containers"]
    assert container["resources"]["requests"]["cpu"] == container["resources"]["limits"]["cpu"]
    assert container["resources"]["requests"]["cpu"] in ("1", 1, "1000m")
    metrics = {m["type"]: m for m in hpa["spec"]["metrics"]}
    assert set(metrics) == {"Resource", "Pods"}
    assert metrics["Resource"]["resource"]["name"] == "cpu"
    assert metrics["Resource"]["resource"]["target"]["type"] == "Utilization"
    name = metrics["Pods"]["pods"]["metric"]["name"]
    assert metrics["Pods"]["pods"]["target"]["type"] == "AverageValue"
    exported = {m.name: m.type for m in Metrics().registry.collect()}
    assert exported[name] == "gauge"
    assert f"# TYPE {name} gauge" in Metrics().render().decode()
    adapter = yaml.safe_load(ADAPTER_CONFIG.read_text())
    rules = yaml.safe_load(adapter["data"]["config.yaml"])["rules"]
    (rule,) = [r for r in rules if r["name"]["as"] == name]
    assert re.match(rf"{name}\{{", rule["seriesQuery"])
    assert re.fullmatch(rule["name"]["matches"], name)
    assert rule["resources"]["overrides"] == {"namespace": {"resource": "namespace"},
                                              "pod": {"resource": "pod"}}  # fmt: skip
    for part in ("<<.Series>>", "<<.LabelMatchers>>", "<<.GroupBy>>"):
        assert part in rule["metricsQuery"]
    budget = one(objects, "PodDisruptionBudget")
    assert hpa["spec"]["minReplicas"] >= 2 and budget["spec"]["maxUnavailable"] == 1


def matches(selector: dict[str, str], labels: dict[str, str]) -> bool:
    return bool(selector) and selector.items() <= labels.items()


def test_selectors_match_the_pods_and_the_service() -> None:
    """The Deployment's, the Service's, the disruption budget's and the spread constraint's
    selectors match the pod template's labels; the ServiceMonitor selects the Service by its
    labels in its namespace and scrapes a port the Service names, on the app's /metrics."""
    objects = rendered()
    deployment, service = one(objects, "Deployment"), one(objects, "Service")
    template = deployment["spec"]["template"]
    pod_labels = template["metadata"]["labels"]
    assert matches(deployment["spec"]["selector"]["matchLabels"], pod_labels)
    assert matches(service["spec"]["selector"], pod_labels)
    budget = one(objects, "PodDisruptionBudget")
    assert budget["spec"]["selector"] == deployment["spec"]["selector"]
    for spread in template["spec"]["topologySpreadConstraints"]:
        assert matches(spread["labelSelector"]["matchLabels"], pod_labels)
    monitor = one(objects, "ServiceMonitor")
    assert matches(monitor["spec"]["selector"]["matchLabels"], service["metadata"]["labels"])
    assert monitor["metadata"]["namespace"] == service["metadata"]["namespace"]
    assert "namespaceSelector" not in monitor["spec"]
    ports = {p["name"] for p in service["spec"]["ports"]}
    routes = app_routes()
    for endpoint in monitor["spec"]["endpoints"]:
        assert endpoint["port"] in ports and endpoint["path"] in routes
    names = {p["name"] for p in template["spec"]["containers"][0]["ports"]}
    assert {p["targetPort"] for p in service["spec"]["ports"]} <= names


def image_user() -> tuple[str, int]:
    """The Dockerfile's USER (numeric, so that runAsNonRoot can be checked) and the uid its
    useradd gives the user mmitf: the same."""
    text = dockerfile()
    user = re.search(r"^USER (\S+)$", text, re.M).group(1)  # type: ignore[union-attr]
    uid = re.search(r"useradd .*--uid (\d+) mmitf\b", text).group(1)  # type: ignore[union-attr]
    assert user == uid, (user, uid)
    return user, int(uid)


def mounted_from(spec: Manifest, container: Manifest, path: str) -> Manifest | None:
    """The volume that ``path`` lies on in ``container``, if any (the deepest mount)."""
    mounts = [
        m
        for m in container.get("volumeMounts", [])
        if path == m["mountPath"] or path.startswith(m["mountPath"].rstrip("/") + "/")
    ]
    if not mounts:
        return None
    mount = max(mounts, key=lambda m: len(m["mountPath"]))
    volume: Manifest = next(v for v in spec["volumes"] if v["name"] == mount["name"])
    return volume


def test_the_pods_run_as_the_images_user_on_a_read_only_root() -> None:
    """Every pod spec: non-root as the Dockerfile's user (uid 10001), seccomp RuntimeDefault, no
    service account token; its container: no privilege escalation, every capability dropped, a
    read-only root filesystem, with an emptyDir on /tmp (tempfile's default) that HOME (ONNX
    Runtime's device id) points into."""
    _, uid = image_user()
    for overlay in OVERLAYS:
        for where, spec in pod_specs(rendered(overlay)):
            pod = spec["securityContext"]
            assert pod["runAsNonRoot"] is True and pod["runAsUser"] == uid, where
            assert pod["seccompProfile"] == {"type": "RuntimeDefault"}, where
            assert spec["automountServiceAccountToken"] is False, where
            (container,) = spec["containers"]
            sc = container["securityContext"]
            assert sc["allowPrivilegeEscalation"] is False, where
            assert sc["readOnlyRootFilesystem"] is True, where
            assert sc["capabilities"] == {"drop": ["ALL"]}, where
            assert not sc.get("privileged") and sc.get("runAsUser", uid) == uid, where
            env = {e["name"]: e["value"] for e in container["env"] if "value" in e}
            assert "MPLCONFIGDIR" not in env  # no matplotlib in the serving install
            for path in ("/tmp", env["HOME"]):
                volume = mounted_from(spec, container, path)
                assert volume is not None and "emptyDir" in volume, (where, path)


def test_no_key_is_in_the_repository_and_the_keys_overlay_fails_closed() -> None:
    """deploy/ holds no Secret; the api-keys overlay points MMITF_API_KEYS_FILE at a file of a
    mounted Secret the reader creates (of sha256 digests, not keys), not optional: without it
    the pod does not start rather than serve with no keys."""
    for path in DEPLOY.rglob("*.yaml"):
        assert all(
            d is None or d.get("kind") != "Secret" for d in yaml.safe_load_all(path.read_text())
        )
    objects = rendered("api-keys")
    keys_file = settings_of(objects)["MMITF_API_KEYS_FILE"]
    assert "MMITF_API_KEYS" not in settings_of(objects)
    ((_, spec),) = pod_specs(objects)
    (container,) = spec["containers"]
    volume = mounted_from(spec, container, keys_file)
    assert volume is not None and volume["secret"]["secretName"] == "mmitf-api-keys"
    assert volume["secret"].get("optional") is not True
    assert "MMITF_API_KEYS_FILE" not in settings_of(rendered())  # the base serves without keys


def pod_environment(objects: list[Manifest], spec: Manifest) -> dict[str, str]:
    """The variables the container's process gets, as the kubelet makes them: the image's ENV,
    then envFrom (ConfigMaps), then env, later ones winning, and each Service's link variables
    where no other defines the same name (unless the pod spec turns links off)."""
    env = dict(re.findall(r"(MMITF_\w+)=(\S+)", dockerfile()))
    (container,) = spec["containers"]
    for source in container.get("envFrom", []):
        (cm,) = [o for o in objects if o["kind"] == "ConfigMap"
                 and o["metadata"]["name"] == source["configMapRef"]["name"]]  # fmt: skip
        env.update(cm["data"])
    env.update({e["name"]: e["value"] for e in container.get("env", []) if "value" in e})
    if spec.get("enableServiceLinks", True):
        for service in (o for o in objects if o["kind"] == "Service"):
            prefix = service["metadata"]["name"].upper().replace("-", "_")
            port = service["spec"]["ports"][0]["port"]
            links = {f"{prefix}_SERVICE_HOST": "10.96.0.10", f"{prefix}_SERVICE_PORT": str(port),
                     f"{prefix}_PORT": f"tcp://10.96.0.10:{port}"}  # fmt: skip
            env.update({k: v for k, v in links.items() if k not in env})
    return env


def test_the_pods_environment_is_the_services_settings(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every ConfigMap key is a setting's MMITF_ name (the settings ignore unknown MMITF_ names,
    so a misspelt one would be dropped without a word); the environment a pod gets parses as
    the settings it means (one worker on the container's port, the ConfigMap's drain); and
    Service links are off, since a Service named mmitf would set MMITF_PORT=tcp://...:80."""
    fields = {f"MMITF_{name.upper()}" for name in Settings.model_fields}
    for overlay in OVERLAYS:
        objects = rendered(overlay)
        assert set(settings_of(objects)) <= fields
        for where, spec in pod_specs(objects):
            assert spec["enableServiceLinks"] is False, where
            for name in [n for n in os.environ if n.startswith("MMITF_")]:
                monkeypatch.delenv(name)
            for name, value in pod_environment(objects, spec).items():
                monkeypatch.setenv(name, value)
            settings = Settings()
            port = spec["containers"][0]["ports"][0]["containerPort"]
            assert (settings.host, settings.port) == ("0.0.0.0", port)
            assert settings.drain_s == float(settings_of(objects)["MMITF_DRAIN_S"])
    monkeypatch.setenv("MMITF_PORT", "tcp://10.96.0.10:80")  # what a Service link would set
    with pytest.raises(ValidationError, match="port"):
        Settings()


# -- the service, run as the pods run it


def deployment_environment() -> dict[str, str]:
    """This process's environment, less what a pod would not have (HOME, TMPDIR, caches, MMITF_),
    with the Deployment's pod environment; the weights where this checkout has them."""
    objects = rendered()
    ((_, spec),) = pod_specs(objects)
    drop = ("MMITF_", "XDG_", "HOME", "TMPDIR", "MPLCONFIGDIR")
    env = {k: v for k, v in os.environ.items() if not k.startswith(drop)}
    env.update(pod_environment(objects, spec))
    env["MMITF_WEIGHTS_DIR"] = str(ROOT / "weights")  # the image's /srv/mmitf/weights
    # the pod's gRPC port, one of its own: here several "pods" share one machine's loopback
    env["MMITF_GRPC_PORT"] = str(free_port())
    return env


def noise_png(side: int = 1024) -> bytes:
    """A PNG of noise, over 3 MiB: Starlette spools a multipart file over 1 MiB to a temporary
    file while it reads it."""
    import io
    import random

    from PIL import Image

    out = io.BytesIO()
    Image.frombytes("RGB", (side, side), random.Random(0).randbytes(3 * side * side)).save(
        out, "PNG"
    )
    return out.getvalue()


def exercise(port: int) -> None:
    """Keypoints, frames (one spooled to /tmp while read), an annotated frame and a stream's
    frames: everything that may want to write somewhere."""
    from websockets.sync.client import connect

    url = f"http://127.0.0.1:{port}"
    with httpx.Client(base_url=url, timeout=30) as c:
        r = c.post("/predict", json=KEYPOINTS)
        assert r.status_code == 200 and r.json()["hands"][0]["target"]["label"] == "below"
        files = {"image": ("frame.png", FRAME.read_bytes(), "image/png")}
        r = c.post("/predict", files=files, data={"objects": json.dumps(OBJECTS)})
        assert r.status_code == 200, r.text
        r = c.post("/predict?annotate=true", files=files, data={"objects": json.dumps(OBJECTS)})
        assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg"
        big = noise_png()
        assert len(big) > 1024 * 1024
        noise = {"image": ("noise.png", big, "image/png")}
        r = c.post("/predict", files=noise, data={"objects": json.dumps(OBJECTS)})
        assert r.status_code == 200 and r.json()["hands"] == [], r.text
    with connect(f"ws://127.0.0.1:{port}/stream", max_size=None) as ws:
        ws.send(json.dumps({"type": "objects", "objects": OBJECTS}))
        for message in (FRAME.read_bytes(), json.dumps(KEYPOINTS)):
            ws.send(message)
            assert json.loads(ws.recv(timeout=30))["type"] == "prediction"


# remount every filesystem but /proc, /sys and /dev read-only, put a tmpfs on /tmp (the pod's
# emptyDir), check that the checkout and the virtualenv cannot be written, then run the service
READ_ONLY_ROOT = r"""
set -e
awk '{print $2}' /proc/self/mounts | grep -Ev '^/(proc|sys|dev)(/|$)' | while read -r m; do
  mount -o remount,bind,ro "$m" 2>/dev/null || true
done
mount -t tmpfs -o size=64m tmpfs /tmp
"$1" -c '
import errno, os, sys, tempfile
for folder in sys.argv[1:]:
    probe = folder + "/.mmitf-write-probe"
    try:
        open(probe, "w").close()
    except OSError as exc:
        assert exc.errno == errno.EROFS, exc
    else:
        os.remove(probe)
        sys.exit(f"{folder} is writable")
assert tempfile.gettempdir() == "/tmp"
' "$CHECK_ROOT" "$CHECK_PREFIX" /
exec "$@"
"""


# sh -c SCRIPT sh python -m mmitf_cli serve ...: "$1" is the python that checks, "$@" serves
READ_ONLY_PREFIX = ["unshare", "--user", "--map-root-user", "--mount", "sh", "-c", READ_ONLY_ROOT,
                    "sh"]  # fmt: skip


@pytest.mark.system
def test_the_service_serves_on_a_read_only_root_filesystem(tmp_path: Path) -> None:
    """The service with the Deployment's environment (HOME in /tmp) in a user
    and mount namespace where every filesystem is read-only (the checkout and the virtualenv
    checked unwritable) but a tmpfs on /tmp, as readOnlyRootFilesystem with the emptyDir leaves
    a pod: it starts, answers keypoints, frames (one spooled to /tmp), an annotated frame and a
    stream, writes nothing but ONNX Runtime's files to /tmp, logs no failed write, and drains
    to exit 0. Skipped where user namespaces or read-only remounts are not allowed."""
    checks = {**os.environ, "CHECK_ROOT": str(ROOT), "CHECK_PREFIX": sys.prefix}
    if shutil.which("unshare") is None:
        pytest.skip("no unshare")
    probe = subprocess.run([*READ_ONLY_PREFIX, sys.executable, "-c", "pass"], env=checks,
                           capture_output=True, text=True)  # fmt: skip
    if probe.returncode != 0:
        pytest.skip(f"cannot make a read-only root here: {probe.stderr.strip()[-300:]}")
    env = deployment_environment()
    env |= {"CHECK_ROOT": str(ROOT), "CHECK_PREFIX": sys.prefix, "MMITF_LOG_FORMAT": "text"}
    log = tmp_path / "serve.log"
    with running_service(tmp_path, environ=env, prefix=READ_ONLY_PREFIX, log=log) as (proc, port):
        exercise(port)
        written = sorted(str(p.relative_to(f"/proc/{proc.pid}/root"))
                         for p in Path(f"/proc/{proc.pid}/root/tmp").rglob("*"))  # fmt: skip
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 0, log.read_text()
    text = log.read_text()
    for failure in ("Read-only file system", "Errno 30", "Matplotlib created a temporary",
                    "Failed to persist", "mkdir -p failed"):  # fmt: skip
        assert failure not in text, text
    assert all(p.startswith(("tmp/.cache", "tmp/.ses")) for p in written), written


def rss_mib(pid: int) -> float:
    status = Path(f"/proc/{pid}/status").read_text()
    return int(re.search(r"^VmRSS:\s+(\d+) kB", status, re.M).group(1)) / 1024  # type: ignore[union-attr]


def mebibytes(quantity: str) -> float:
    number, unit = re.fullmatch(r"(\d+)(Mi|Gi)", quantity).groups()  # type: ignore[union-attr]
    return int(number) * (1024 if unit == "Gi" else 1)


@pytest.mark.system
def test_one_pod_fits_its_memory_request(tmp_path: Path) -> None:
    """The service on one core, with the Deployment's environment, after keypoints, frames and
    two image streams (20 frames each, left open): its resident memory is under the container's
    memory request (bench/memory.py measured 449 MiB, docs/operations.md's soak 537-710
    MB under steady load; 16 streams, the most MMITF_MAX_STREAMS lets in, 1,561 MiB, well under
    the limit)."""
    from websockets.sync.client import connect

    ((_, spec),) = pod_specs(rendered())
    resources = spec["containers"][0]["resources"]
    cpu = [f"{min(os.sched_getaffinity(0))}"]
    prefix = ["taskset", "-c", *cpu] if shutil.which("taskset") else []
    with running_service(tmp_path, environ=deployment_environment(), prefix=prefix) as (
        proc,
        port,
    ):
        exercise(port)
        with contextlib.ExitStack() as streams:
            for _ in range(2):
                ws = streams.enter_context(connect(f"ws://127.0.0.1:{port}/stream", max_size=None))
                ws.send(json.dumps({"type": "objects", "objects": OBJECTS}))
                for _ in range(20):
                    ws.send(FRAME.read_bytes())
                    assert json.loads(ws.recv(timeout=30))["type"] == "prediction"
            rss = rss_mib(proc.pid)
    assert rss < mebibytes(resources["requests"]["memory"]), rss
    assert mebibytes(resources["requests"]["memory"]) < mebibytes(resources["limits"]["memory"])


# -- a stream across a drain, behind a Service


@dataclass
class Connection:
    """One client connection through the proxy: the pod it went to and what the pod sent back."""

    port: int
    wire: bytearray = field(default_factory=bytearray)

    def close_frame(self) -> tuple[int, str] | None:
        """The close code and reason the pod sent, read off the frames after its 101 answer
        (a server's frames are not masked; control frames are never compressed)."""
        head, _, frames = bytes(self.wire).partition(b"\r\n\r\n")
        assert head.startswith(b"HTTP/1.1 101"), head[:80]
        i = 0
        while i + 2 <= len(frames):
            opcode, length = frames[i] & 0x0F, frames[i + 1] & 0x7F
            assert not frames[i + 1] & 0x80  # unmasked
            i += 2
            if length >= 126:
                size = 2 if length == 126 else 8
                length, i = int.from_bytes(frames[i : i + size], "big"), i + size
            payload, i = frames[i : i + length], i + length
            if opcode == 0x8:
                return int.from_bytes(payload[:2], "big"), payload[2:].decode()
        return None


class RoundRobin:
    """A Kubernetes Service as a TCP client sees one: each new connection goes to the next of
    the ready endpoints, and stays with that pod for as long as it lasts."""

    def __init__(self, endpoints: list[int]) -> None:
        self.endpoints = list(endpoints)
        self.connections: list[Connection] = []
        self.handlers: set[asyncio.Task[None]] = set()
        self._turn = 0

    async def accept(
        self, client_in: asyncio.StreamReader, client_out: asyncio.StreamWriter
    ) -> None:
        task = asyncio.current_task()
        assert task is not None
        self.handlers.add(task)
        port = self.endpoints[self._turn % len(self.endpoints)]
        self._turn += 1
        conn = Connection(port)
        self.connections.append(conn)
        pod_in, pod_out = await asyncio.open_connection("127.0.0.1", port)
        await asyncio.gather(pipe(client_in, pod_out), pipe(pod_in, client_out, conn.wire))


async def pipe(
    source: asyncio.StreamReader, sink: asyncio.StreamWriter, record: bytearray | None = None
) -> None:
    try:
        while data := await source.read(65536):
            if record is not None:
                record += data
            sink.write(data)
            await sink.drain()
    except ConnectionError:
        pass
    finally:
        sink.close()
        with contextlib.suppress(ConnectionError):
            await sink.wait_closed()


async def stream_across_a_drain(pods: dict[int, subprocess.Popen[bytes]]) -> None:
    # client/, on the path through tests/conftest.py (mypy, run on this file, does not see it)
    from mmitf_client import AsyncClient, Prediction  # type: ignore[import-not-found]
    from mmitf_client.stream import RECONNECT_CODES  # type: ignore[import-not-found]

    proxy = RoundRobin(list(pods))
    server = await asyncio.start_server(proxy.accept, "127.0.0.1", 0)
    url = f"http://127.0.0.1:{server.sockets[0].getsockname()[1]}"
    answers: list[tuple[int, Any]] = []  # (the stream's reconnections so far, the answer)
    async with server, AsyncClient(url) as client, client.stream(objects=OBJECTS) as stream:

        async def camera() -> None:  # 30 keypoint frames a second, whatever happens
            while True:
                await stream.send_keypoints(640, 480, [HAND])
                await asyncio.sleep(1 / 30)

        async def answered(n: int) -> None:
            for _ in range(n):
                answer = await asyncio.wait_for(anext(stream), 30)
                answers.append((stream.reconnects, answer))

        sender = asyncio.create_task(camera())
        try:
            await answered(10)
            first = proxy.connections[0].port
            proxy.endpoints.remove(first)  # the pod is deleted: out of the Service's endpoints
            await answered(10)  # its preStop sleep: the open stream is still served
            assert len(proxy.connections) == 1
            pods[first].send_signal(signal.SIGTERM)
            while sum(1 for r, _ in answers if r == 1) < 10:
                await answered(1)
        finally:
            sender.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await sender
    await asyncio.wait_for(asyncio.gather(*proxy.handlers), 10)
    assert await asyncio.to_thread(pods[first].wait, 30) == 0
    (other,) = set(pods) - {first}
    assert [c.port for c in proxy.connections] == [first, other]
    code, reason = proxy.connections[0].close_frame() or (None, "")
    assert code == 1001 and code in RECONNECT_CODES and "shutting down" in reason
    assert all(isinstance(a, Prediction) for _, a in answers)
    assert {r for r, _ in answers} == {0, 1} and stream.reconnects == 1
    after = [a for r, a in answers if r == 1]
    assert after[0].seq == 0  # a new connection, on the other pod
    assert all(a.hands[0].target.label == "below" for _, a in answers)


@pytest.mark.system
def test_a_stream_moves_to_the_other_pod_when_its_pod_drains(tmp_path: Path) -> None:
    """Two pods behind a round-robin TCP proxy (what a Service does). A stream through it, sent
    30 keypoint frames a second with the project's client, is answered by one pod; that pod is
    taken out of the endpoints (deleted: Terminating) and keeps answering its open stream
    through the preStop sleep, then gets SIGTERM: its drain closes the stream with 1001 (read on
    the wire), the client reconnects through the proxy, lands on the other pod and its frames
    are answered again, target and all; the drained pod exits 0."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("MMITF_")}
    env |= {"MMITF_LOG_LEVEL": "warning", "MMITF_DRAIN_S": "2", "MMITF_GRPC_PORT": "0"}
    with contextlib.ExitStack() as stack:
        pods = {}
        for name in ("a", "b"):
            log = tmp_path / f"{name}.log"
            proc, port = stack.enter_context(running_service(tmp_path, environ=env, log=log))
            pods[port] = proc
        asyncio.run(stream_across_a_drain(pods))
