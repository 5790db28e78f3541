"""The cluster definitions under cluster/: the Ray cluster-launcher YAML (checked against
the installed Ray's own schema) and the KubeRay RayCluster / RayJob manifests."""

from __future__ import annotations

import importlib.metadata
import json
import re
import shlex
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
LAUNCHER = REPO / "cluster" / "launcher" / "umvs-gpu.yaml"
RAYCLUSTER = REPO / "cluster" / "kuberay" / "raycluster.yaml"
RAYJOB = REPO / "cluster" / "kuberay" / "rayjob.yaml"
MANIFESTS = (LAUNCHER, RAYCLUSTER, RAYJOB)
#: GPUs per worker node / pod: the paper's 4x RTX 2080Ti.
GPUS_PER_WORKER = 4
PIPELINE_ENTRYPOINT = "python -m jobs.pipeline --config jobs/configs/mvsnet_dtu.yaml"


def _docs(path: Path) -> dict[str, dict]:
    """The YAML documents of ``path`` by their ``kind``."""
    docs = [doc for doc in yaml.safe_load_all(path.read_text()) if doc]
    return {doc["kind"]: doc for doc in docs}


def _launcher() -> dict:
    return yaml.safe_load(LAUNCHER.read_text())


def _commands(config: dict) -> list[str]:
    keys = (
        "initialization_commands",
        "setup_commands",
        "head_setup_commands",
        "worker_setup_commands",
        "head_start_ray_commands",
        "worker_start_ray_commands",
    )
    return [command for key in keys for command in config.get(key, [])]


def _pod_specs(cluster_spec: dict) -> list[tuple[str, dict]]:
    specs = [("head", cluster_spec["headGroupSpec"]["template"]["spec"])]
    specs += [(group["groupName"], group["template"]["spec"]) for group in cluster_spec["workerGroupSpecs"]]
    return specs


# -- the cluster launcher ----------------------------------------------------------------


def test_launcher_yaml_passes_rays_own_schema():
    import jsonschema
    import ray.autoscaler

    schema = json.loads((Path(ray.autoscaler.__file__).parent / "ray-schema.json").read_text())
    jsonschema.validate(_launcher(), schema)  # raises ValidationError naming the field


def test_launcher_has_cpu_head_and_4_gpu_workers():
    config = _launcher()
    types = config["available_node_types"]
    head = types[config["head_node_type"]]
    workers = {name: spec for name, spec in types.items() if name != config["head_node_type"]}
    assert head["resources"].get("GPU", 0) == 0
    assert workers, "no worker node type"
    for name, spec in workers.items():
        assert spec["resources"]["GPU"] == GPUS_PER_WORKER, name
        assert spec["min_workers"] >= 1, f"{name}: the paper's set-up needs one 4-GPU node"
        assert spec["max_workers"] >= spec["min_workers"]
    assert config["max_workers"] >= sum(spec["min_workers"] for spec in workers.values())
    assert config["auth_mode"] == "token"


def test_launcher_runs_the_projects_bootstrap_with_a_torch_index_placeholder():
    config = _launcher()
    setup = " ; ".join(config["setup_commands"])
    assert "bash scripts/bootstrap.sh" in setup
    assert "TORCH_INDEX_URL" in setup
    assert "." in config["file_mounts"].values(), "the repository must be synced to the nodes"
    remote_repo = next(remote for remote, local in config["file_mounts"].items() if local == ".")
    assert f"cd {remote_repo}" in setup
    for command in _commands(config):  # no package registry or other host baked in
        assert "://" not in command, command
        assert not re.search(r"\bpip3? install\b", command), f"installs go through scripts/bootstrap.sh: {command}"


def test_launcher_start_commands_bind_and_join_consistently():
    config = _launcher()
    head = " ".join(config["head_start_ray_commands"])
    worker = " ".join(config["worker_start_ray_commands"])
    head_port = re.search(r"ray start --head --port=(\d+)", head).group(1)
    assert f"--address=$RAY_HEAD_IP:{head_port}" in worker
    assert "--dashboard-host=127.0.0.1" in head
    assert "--num-gpus=0" in head
    assert "umvs/.venv/bin" in head and "umvs/.venv/bin" in worker, "Ray must run from the project's .venv"
    for command in config["head_start_ray_commands"] + config["worker_start_ray_commands"]:
        shlex.split(command)  # each is a well-formed shell line


# -- KubeRay -----------------------------------------------------------------------------


def test_raycluster_head_and_4_gpu_worker_group():
    cluster = _docs(RAYCLUSTER)["RayCluster"]
    assert cluster["apiVersion"] == "ray.io/v1"
    spec = cluster["spec"]
    assert spec["authOptions"]["mode"] == "token"
    assert spec["headGroupSpec"]["rayStartParams"]["num-gpus"] == "0"
    for group in spec["workerGroupSpecs"]:
        assert group["minReplicas"] >= 1 and group["maxReplicas"] >= group["replicas"] >= group["minReplicas"]
        (container,) = group["template"]["spec"]["containers"]
        assert container["resources"]["limits"]["nvidia.com/gpu"] == GPUS_PER_WORKER
        assert container["resources"]["requests"]["nvidia.com/gpu"] == GPUS_PER_WORKER


def test_rayjob_runs_the_pipeline_and_shuts_down():
    job = _docs(RAYJOB)["RayJob"]
    spec = job["spec"]
    assert spec["entrypoint"] == PIPELINE_ENTRYPOINT
    config_path = REPO / shlex.split(spec["entrypoint"])[-1]
    assert config_path.is_file(), f"the entrypoint's config {config_path} is missing"
    runtime_env = yaml.safe_load(spec["runtimeEnvYAML"])
    assert isinstance(runtime_env, dict) and runtime_env["working_dir"]
    assert spec["shutdownAfterJobFinishes"] is True
    assert spec["rayClusterSpec"]["authOptions"]["mode"] == "token"
    for group in spec["rayClusterSpec"]["workerGroupSpecs"]:
        (container,) = group["template"]["spec"]["containers"]
        assert container["resources"]["limits"]["nvidia.com/gpu"] == GPUS_PER_WORKER


@pytest.mark.parametrize("path", [RAYCLUSTER, RAYJOB], ids=lambda p: p.name)
def test_kuberay_shared_volume_is_mounted_where_the_pipeline_writes(path):
    docs = _docs(path)
    claim = docs["PersistentVolumeClaim"]
    assert "ReadWriteMany" in claim["spec"]["accessModes"], "every pod writes checkpoints and label sets"
    cluster_spec = docs["RayCluster"]["spec"] if "RayCluster" in docs else docs["RayJob"]["spec"]["rayClusterSpec"]
    out = yaml.safe_load((REPO / "jobs/configs/mvsnet_dtu.yaml").read_text())["out"]
    for name, pod in _pod_specs(cluster_spec):
        volumes = {v["name"]: v for v in pod["volumes"]}
        shared = [v for v in volumes.values() if v.get("persistentVolumeClaim", {}).get("claimName") == claim["metadata"]["name"]]
        assert len(shared) == 1, f"{name}: the shared claim is not a volume"
        (container,) = pod["containers"]
        mounts = [m["mountPath"] for m in container["volumeMounts"] if m["name"] == shared[0]["name"]]
        assert mounts and any(out.startswith(m.rstrip("/") + "/") for m in mounts), (
            f"{name}: `out` ({out}) is not on the shared volume {mounts}"
        )


def test_kuberay_manifests_track_the_installed_ray_and_one_image():
    version = importlib.metadata.version("ray")
    specs = [_docs(RAYCLUSTER)["RayCluster"]["spec"], _docs(RAYJOB)["RayJob"]["spec"]["rayClusterSpec"]]
    images = set()
    for spec in specs:
        assert spec["rayVersion"] == version
        images |= {c["image"] for _, pod in _pod_specs(spec) for c in pod["containers"]}
    assert len(images) == 1, f"head and workers must run one image, found {images}"


# -- all of them -------------------------------------------------------------------------


@pytest.mark.parametrize("path", MANIFESTS, ids=lambda p: p.name)
def test_nothing_binds_all_interfaces_without_a_reason(path):
    lines = path.read_text().splitlines()
    for number, line in enumerate(lines):
        if "0.0.0.0" in line and not line.lstrip().startswith("#"):
            context = " ".join(lines[max(0, number - 3) : number + 1])
            assert "intended" in context, f"{path.name}:{number + 1} binds 0.0.0.0 with no comment saying why"


@pytest.mark.parametrize("path", MANIFESTS, ids=lambda p: p.name)
def test_manifests_name_no_package_registry(path):
    text = path.read_text().lower()
    for host in ("pypi.org", "files.pythonhosted", "download.pytorch.org", "anaconda.org", "registry.npmjs"):
        assert host not in text, f"{path.name} names {host}"
