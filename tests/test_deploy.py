"""Static checks of the deployment files in deploy/: no cloud, no Kubernetes, no Docker needed.

* deploy/cluster.yaml validates against the ray-schema.json of the installed Ray
  (and survives the launcher's own prepare_config + validate_config).
* The KubeRay manifests keep token authentication on in every Ray container
  (the token from a Secret), expose nothing outside the cluster, set requests and
  limits on every container, autoscale, keep rollouts off the head, and run a
  real `roilqr` command line.
* deploy/Dockerfile builds on the official Ray image and installs this package.
"""

from __future__ import annotations

import argparse
import copy
import json
import re
import shlex
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import jsonschema
import yaml

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
KUBERAY = DEPLOY / "kuberay"
MANIFESTS = ["raycluster.yaml", "rayjob.yaml", "auth-secret.yaml"]


def _ray_schema() -> dict:
    import ray.autoscaler

    path = Path(ray.autoscaler.__file__).parent / "ray-schema.json"
    return json.loads(path.read_text())


def _docs(name: str) -> list[dict]:
    return [d for d in yaml.safe_load_all((KUBERAY / name).read_text()) if d]


def _all_docs() -> list[dict]:
    return [d for name in MANIFESTS for d in _docs(name)]


def _walk(node: Any, path: str = "") -> Iterator[tuple[str, Any, Any]]:
    """Every (path, key, value) of a parsed YAML tree."""
    if isinstance(node, dict):
        for key, value in node.items():
            yield f"{path}.{key}", key, value
            yield from _walk(value, f"{path}.{key}")
    elif isinstance(node, list):
        for i, value in enumerate(node):
            yield from _walk(value, f"{path}[{i}]")


def _cluster_specs() -> list[tuple[str, dict]]:
    """(where, RayCluster spec) of the RayCluster and of the RayJob's cluster."""
    specs = []
    for doc in _all_docs():
        if doc["kind"] == "RayCluster":
            specs.append((f"RayCluster/{doc['metadata']['name']}", doc["spec"]))
        elif doc["kind"] == "RayJob":
            specs.append((f"RayJob/{doc['metadata']['name']}", doc["spec"]["rayClusterSpec"]))
    return specs


def _ray_containers() -> list[tuple[str, dict]]:
    """(where, container) of every head, worker and autoscaler container (KubeRay treats
    autoscalerOptions as the autoscaler sidecar's container settings)."""
    out = []
    for where, spec in _cluster_specs():
        for c in spec["headGroupSpec"]["template"]["spec"]["containers"]:
            out.append((f"{where} head {c['name']}", c))
        for group in spec["workerGroupSpecs"]:
            for c in group["template"]["spec"]["containers"]:
                out.append((f"{where} worker group {group['groupName']} {c['name']}", c))
        if spec.get("enableInTreeAutoscaling"):
            out.append((f"{where} autoscaler", spec["autoscalerOptions"]))
    return out


def _all_containers() -> list[tuple[str, dict]]:
    """Every container of every pod template in the manifests (submitter included)."""
    out = []
    for doc in _all_docs():
        for path, key, value in _walk(doc):
            if key in ("containers", "initContainers") and isinstance(value, list):
                out.extend((f"{doc['kind']}/{doc['metadata']['name']}{path}[{c.get('name')}]", c) for c in value)
    return out


def _secret() -> dict:
    (secret,) = [d for d in _docs("auth-secret.yaml") if d["kind"] == "Secret"]
    return secret


# ------------------------------------------------------------- cluster.yaml --


def test_cluster_yaml_validates_against_rays_schema():
    config = yaml.safe_load((DEPLOY / "cluster.yaml").read_text())
    schema = _ray_schema()
    jsonschema.Draft7Validator.check_schema(schema)
    jsonschema.validate(config, schema)
    # What `ray up` does before it talks to the cloud: merge the provider's defaults, validate again.
    from ray.autoscaler._private.util import prepare_config, validate_config

    validate_config(prepare_config(copy.deepcopy(config)))


def test_cluster_yaml_settings():
    config = yaml.safe_load((DEPLOY / "cluster.yaml").read_text())
    assert config["provider"]["type"] == "aws"
    assert config.get("auth_mode", "token") == "token"
    types = config["available_node_types"]
    head = types[config["head_node_type"]]
    workers = [t for name, t in types.items() if name != config["head_node_type"]]
    assert workers, "no worker node type"
    assert head["resources"]["CPU"] <= 1, "the head should offer (almost) no CPUs for rollouts"
    for t in workers:
        assert t["resources"]["CPU"] >= 1
        assert 0 <= t["min_workers"] <= t["max_workers"]
    assert sum(t["min_workers"] for t in workers) <= config["max_workers"]
    assert config["idle_timeout_minutes"] > 0
    setup = "\n".join(config["setup_commands"])
    assert "pip install" in setup and "roilqr" in setup
    # Token auth in the start commands too, and no dashboard on a public interface.
    for key in ("head_start_ray_commands", "worker_start_ray_commands"):
        commands = "\n".join(config[key])
        assert "RAY_AUTH_MODE=token" in commands
        assert "RAY_AUTH_MODE=disabled" not in commands
    head_start = "\n".join(config["head_start_ray_commands"])
    assert "--dashboard-host=0.0.0.0" not in head_start
    assert "--num-cpus=0" in head_start


# ------------------------------------------------------------------ KubeRay --


def test_manifests_parse_and_have_the_expected_kinds():
    kinds = {(d["apiVersion"], d["kind"]) for d in _all_docs()}
    assert ("ray.io/v1", "RayCluster") in kinds
    assert ("ray.io/v1", "RayJob") in kinds
    assert ("v1", "Secret") in kinds


def test_secret_is_a_placeholder_not_a_token():
    secret = _secret()
    token = secret["stringData"]["auth_token"]
    assert not re.fullmatch(r"[0-9a-f]{32,}", token), "a real-looking token is committed in auth-secret.yaml"
    assert "REPLACE" in token
    assert "openssl rand" in (KUBERAY / "auth-secret.yaml").read_text()


def test_token_auth_on_every_ray_container_from_the_secret():
    secret = _secret()
    name, key = secret["metadata"]["name"], next(iter(secret["stringData"]))
    containers = _ray_containers() + [
        (where, c) for where, c in _all_containers() if c.get("name") == "ray-job-submitter"
    ]
    assert any("submitter" in where for where, _ in containers), "the RayJob has no submitterPodTemplate with the token"
    for where, c in containers:
        env = {e["name"]: e for e in c.get("env", [])}
        assert env.get("RAY_AUTH_MODE", {}).get("value") == "token", f"{where}: RAY_AUTH_MODE is not token"
        token = env.get("RAY_AUTH_TOKEN")
        assert token is not None, f"{where}: no RAY_AUTH_TOKEN"
        assert "value" not in token, f"{where}: RAY_AUTH_TOKEN is inline, not from a Secret"
        ref = token["valueFrom"]["secretKeyRef"]
        assert (ref["name"], ref["key"]) == (name, key), (
            f"{where}: RAY_AUTH_TOKEN from {ref}, not the Secret {name}/{key}"
        )
    # And nowhere is authentication switched off.
    for doc in _all_docs():
        for path, _key, v in _walk(doc):
            if isinstance(v, dict) and v.get("name") == "RAY_AUTH_MODE":
                assert v.get("value") == "token", f"{path}: RAY_AUTH_MODE={v.get('value')}"


def test_nothing_is_exposed_outside_the_cluster():
    for doc in _all_docs():
        assert doc["kind"] not in ("Service", "Ingress"), f"{doc['kind']} in the manifests"
        for path, key, value in _walk(doc):
            if key in ("type", "serviceType"):
                assert value not in ("LoadBalancer", "NodePort"), f"{path}: {value}"
            assert key not in ("hostPort", "hostNetwork", "nodePort"), f"{path}"
    for where, spec in _cluster_specs():
        assert spec["headGroupSpec"].get("serviceType", "ClusterIP") == "ClusterIP", where
    for name in MANIFESTS:
        text = (KUBERAY / name).read_text()
        assert not re.search(r"^\s*[^#]*\b(LoadBalancer|NodePort)\b", text, re.M), name


def test_requests_and_limits_on_every_container():
    containers = _all_containers() + [(w, c) for w, c in _ray_containers() if w.endswith("autoscaler")]
    assert len(containers) >= 5
    for where, c in containers:
        resources = c.get("resources", {})
        for kind in ("requests", "limits"):
            assert {"cpu", "memory"} <= set(resources.get(kind, {})), f"{where}: no {kind} for cpu and memory"


def test_autoscaling_with_min_le_max_and_a_cpu_less_head():
    for where, spec in _cluster_specs():
        assert spec["enableInTreeAutoscaling"] is True, where
        assert spec["headGroupSpec"]["rayStartParams"]["num-cpus"] == "0", where
        assert spec["workerGroupSpecs"], where
        for group in spec["workerGroupSpecs"]:
            low, high = group["minReplicas"], group["maxReplicas"]
            assert 0 <= low <= high, f"{where} {group['groupName']}: min {low} > max {high}"
            assert low <= group.get("replicas", low) <= high, where
            # rayStartParams are strings in the CRD.
            assert all(isinstance(v, str) for v in group.get("rayStartParams", {}).values()), where
        assert all(isinstance(v, str) for v in spec["headGroupSpec"]["rayStartParams"].values()), where


def _rayjob() -> dict:
    (job,) = [d for d in _docs("rayjob.yaml") if d["kind"] == "RayJob"]
    return job


def test_rayjob_cleans_up_after_itself():
    spec = _rayjob()["spec"]
    assert spec["shutdownAfterJobFinishes"] is True
    assert spec["ttlSecondsAfterFinished"] >= 0


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    raise AssertionError("build_parser() has no subcommands")


def test_rayjob_entrypoint_is_a_real_roilqr_command():
    from driver.cli import build_parser

    words = shlex.split(_rayjob()["spec"]["entrypoint"])
    assert words[0] == "roilqr"
    parser = build_parser()
    subcommands = _subcommands(parser)
    assert words[1] in subcommands, f"{words[1]!r} is not one of {sorted(subcommands)}"
    assert {"run", "submit", "status", "logs"} <= set(subcommands)
    # The whole command line parses, joins the cluster it runs on, and its --set keys exist.
    args = parser.parse_args(words[1:])
    assert args.command == "run"
    assert args.address == "auto"
    from driver.cli import overrides_from_args
    from roilqr_dist.config import resolve

    resolve(args.problem, overrides_from_args(args))


def test_console_script_is_roilqr():
    import tomllib

    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert project["scripts"]["roilqr"] == "driver.cli:entry"


# --------------------------------------------------------------- Dockerfile --


def test_dockerfile_builds_on_the_ray_image_and_installs_the_package():
    lines = [ln.strip() for ln in (DEPLOY / "Dockerfile").read_text().splitlines()]
    instructions = [ln for ln in lines if ln and not ln.startswith("#")]
    froms = [ln for ln in instructions if ln.upper().startswith("FROM ")]
    assert len(froms) == 1
    image = froms[0].split()[1]
    assert image.startswith("rayproject/ray:"), image
    text = "\n".join(instructions)
    assert re.search(r"pip install[^\n]*roilqr-src", text), "the package is not pip-installed"
    for path in ("pyproject.toml", "roilqr_dist", "workers", "driver"):
        assert re.search(rf"^COPY .*\b{path}\b", text, re.M), f"{path} is not copied into the image"
        assert (ROOT / path).exists()
    assert "roilqr --help" in text  # the console script works in the image
    # The Dockerfile-specific ignore file lets in what the COPY lines need.
    ignore = (DEPLOY / "Dockerfile.dockerignore").read_text().split()
    for path in ("pyproject.toml", "README.md", "roilqr_dist", "workers", "driver"):
        assert f"!{path}" in ignore


def test_one_ray_version_everywhere():
    """The image tag, the KubeRay rayVersion and the launcher's docker image name the same Ray."""
    (from_line,) = [ln for ln in (DEPLOY / "Dockerfile").read_text().splitlines() if ln.upper().startswith("FROM ")]
    tag = from_line.split()[1].split(":", 1)[1]  # 2.61.0-py311
    version = tag.split("-")[0]
    assert re.fullmatch(r"\d+\.\d+\.\d+", version), tag
    for where, spec in _cluster_specs():
        assert spec["rayVersion"] == version, where
    config = yaml.safe_load((DEPLOY / "cluster.yaml").read_text())
    assert config["docker"]["image"] == f"rayproject/ray:{tag}"
