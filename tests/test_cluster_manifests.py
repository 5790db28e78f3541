"""The cluster definitions under cluster/: the Ray cluster-launcher YAML (checked against
the installed Ray's own schema), the KubeRay RayCluster / RayJob manifests, and the
image they name (the root Dockerfile and .dockerignore, read statically: no Docker
daemon is needed)."""

from __future__ import annotations

import fnmatch
import importlib.metadata
import json
import re
import shlex
import subprocess
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
LAUNCHER = REPO / "cluster" / "launcher" / "umvs-gpu.yaml"
RAYCLUSTER = REPO / "cluster" / "kuberay" / "raycluster.yaml"
RAYJOB = REPO / "cluster" / "kuberay" / "rayjob.yaml"
MANIFESTS = (LAUNCHER, RAYCLUSTER, RAYJOB)
DOCKERFILE = REPO / "Dockerfile"
DOCKERIGNORE = REPO / ".dockerignore"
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


# -- the image ---------------------------------------------------------------------------


def _dockerfile() -> list[str]:
    """The Dockerfile's instructions, continuation lines joined, comments dropped."""
    text = re.sub(r"\\\n", " ", DOCKERFILE.read_text())
    return [line.strip() for line in text.splitlines() if line.strip() and not line.lstrip().startswith("#")]


def _build_args() -> dict[str, str]:
    """``ARG NAME=default`` of the Dockerfile (``""`` where no default is given)."""
    args = {}
    for line in _dockerfile():
        if line.startswith("ARG "):
            name, _, default = line[4:].partition("=")
            args[name.strip()] = default.strip()
    return args


def _tag_pattern() -> re.Pattern:
    """The tag scheme the Dockerfile documents (``# Tag: umvs:<version>-<flavour>``) as a
    regex over image names, with an optional registry prefix."""
    (scheme,) = re.findall(r"^# Tag: (\S+)$", DOCKERFILE.read_text(), re.M)
    pattern = re.escape(scheme).replace(re.escape("<version>"), r"(?P<version>\d+\.\d+\.\d+)")
    return re.compile(r"(?:[^\s/]+/)*" + pattern.replace(re.escape("<flavour>"), "(?P<flavour>cpu|gpu)") + "$")


def _pyproject(key: str) -> str:
    """A string field of pyproject.toml's ``[project]`` table (tomllib is 3.11+)."""
    table = re.search(r"^\[project\]$(.*?)(?=^\[)", (REPO / "pyproject.toml").read_text(), re.M | re.S).group(1)
    return re.search(rf'^{re.escape(key)} = "([^"]*)"$', table, re.M).group(1)


def _pyproject_version() -> str:
    return _pyproject("version")


def _manifest_images() -> list[tuple[str, str, bool]]:
    """``(manifest, image, asks for GPUs)`` of every container of the KubeRay manifests."""
    images = []
    specs = [(RAYCLUSTER, _docs(RAYCLUSTER)["RayCluster"]["spec"]), (RAYJOB, _docs(RAYJOB)["RayJob"]["spec"]["rayClusterSpec"])]
    for path, spec in specs:
        for _, pod in _pod_specs(spec):
            for container in pod["containers"]:
                gpus = "nvidia.com/gpu" in container.get("resources", {}).get("limits", {})
                images.append((path.name, container["image"], gpus))
    return images


def test_dockerfile_builds_from_the_projects_bootstrap_with_its_switches():
    args = _build_args()
    assert {"TORCH_INDEX_URL", "TORCH_SPEC", "VENV", "PYTHON", "FLAVOUR"} <= set(args)
    runs = [line for line in _dockerfile() if line.startswith("RUN ")]
    (bootstrap,) = [run for run in runs if "scripts/bootstrap.sh" in run]
    words = shlex.split(bootstrap[4:].split("&&")[0])
    assert words[-2:] == ["bash", "scripts/bootstrap.sh"], "the bootstrap runs as it is, with no arguments"
    for name in ("TORCH_INDEX_URL", "TORCH_SPEC", "VENV", "PYTHON"):
        assert f"{name}=${name}" in words, f"{name} is not passed from its build arg to the bootstrap"
    for run in runs:  # every Python package comes through the bootstrap, with its pins
        assert not re.search(r"\bpip3? install\b", run), run
    assert "torch==" not in DOCKERFILE.read_text(), "the torch pin is the bootstrap's, not a second copy"
    copies = [line for line in _dockerfile() if line.startswith("COPY ")]
    assert any(line.split()[-2:] == [".", "."] for line in copies), "the whole build context (bootstrap, lock files, package)"


def test_dockerfile_is_cpu_by_default_and_checks_the_flavour_it_built():
    args = _build_args()
    assert args["FLAVOUR"] == "cpu"
    assert re.fullmatch(r"https://download\.pytorch\.org/whl/cpu/?", args["TORCH_INDEX_URL"]), (
        "a default PyPI torch on Linux x86-64 is a CUDA build: the CPU default needs PyTorch's CPU index"
    )
    assert args["TORCH_SPEC"] == "" and args["PYTHON"] == "", "empty: the bootstrap's own defaults"
    (bootstrap,) = [line for line in _dockerfile() if line.startswith("RUN ") and "scripts/bootstrap.sh" in line]
    assert "torch.version.cuda" in bootstrap and '"$FLAVOUR"' in bootstrap, "the build must fail on a torch of the other flavour"


def test_image_has_ray_bash_and_the_venv_on_path_for_kuberay():
    lines = _dockerfile()
    (base,) = [line for line in lines if line.startswith("FROM ")]
    default_base = _build_args()["BASE_IMAGE"]
    assert base == "FROM ${BASE_IMAGE}" and re.fullmatch(r"python:3\.(1[0-9])-slim-\w+", default_base), default_base
    python = tuple(int(part) for part in re.search(r"python:(\d+)\.(\d+)", default_base).groups())
    requires = _pyproject("requires-python")
    assert python >= tuple(int(part) for part in requires.removeprefix(">=").split("."))
    venv = _build_args()["VENV"]
    env = " ".join(line for line in lines if line.startswith("ENV "))
    assert re.search(r'PATH="\$\{VENV\}/bin:\$\{PATH\}"', env), "the .venv (ray, python, umvs) first on PATH"
    assert any("/etc/profile.d/" in line and "$VENV" in line for line in lines), "KubeRay's `bash -lc` resets PATH"
    (workdir,) = [line.split()[1] for line in lines if line.startswith("WORKDIR ")]
    assert venv == f"{workdir}/.venv"
    runtime_env = yaml.safe_load(_docs(RAYJOB)["RayJob"]["spec"]["runtimeEnvYAML"])
    assert runtime_env["working_dir"] == workdir, "the RayJob uploads the repository where the image holds it"
    users = [line.split()[1] for line in lines if line.startswith("USER ")]
    assert users and users[-1] == "ray"
    assert any("useradd" in line and "--uid 1000" in line and "/bin/bash" in line for line in lines)
    apt = " ".join(line for line in lines if "apt-get install" in line)
    for package in ("libusb-1.0-0", "libgl1", "wget"):  # open3d's import; KubeRay's probes
        assert package in apt.split(), package


def test_every_manifest_image_follows_the_tag_scheme_at_the_projects_version():
    pattern = _tag_pattern()
    images = _manifest_images()
    assert images
    for manifest, image, gpus in images:
        match = pattern.match(image)
        assert match, f"{manifest}: {image} is not a tag the Dockerfile's scheme makes"
        assert match["version"] == _pyproject_version(), f"{manifest}: {image} is not pyproject's version"
        if gpus:
            assert match["flavour"] == "gpu", f"{manifest}: a GPU pod runs {image}"


def test_tag_scheme_rejects_what_it_does_not_make():
    pattern = _tag_pattern()
    assert pattern.match("umvs:0.1.0-gpu") and pattern.match("registry.example/team/umvs:0.1.0-cpu")
    for image in ("umvs:0.1.0", "umvs:latest", "umvs:0.1.0-cuda", "rayproject/ray:2.61.0-py311-gpu", "other:0.1.0-gpu"):
        assert not pattern.match(image), image


def test_readme_build_commands_make_the_scheme_s_tags():
    readme = (REPO / "README.md").read_text()
    clusters = readme.split("\n## Clusters\n", 1)[1].split("\n## ", 1)[0]
    assert "\n### The cluster image\n" in clusters, "the image's section belongs under ## Clusters"
    section = clusters.split("\n### The cluster image\n", 1)[1]
    (version_line,) = [line for line in section.splitlines() if line.startswith("VERSION=")]
    printed = subprocess.run(["bash", "-c", f'{version_line}; printf %s "$VERSION"'], cwd=REPO, capture_output=True, text=True, check=True)
    assert printed.stdout == _pyproject_version()
    builds = [shlex.split(line) for line in section.splitlines() if line.startswith("docker build")]
    assert len(builds) == 2
    flavours = set()
    for words in builds:
        tag = words[words.index("-t") + 1].replace("$VERSION", printed.stdout)
        match = _tag_pattern().match(tag)
        assert match, tag
        flavour = next((w.split("=", 1)[1] for w in words if w.startswith("FLAVOUR=")), _build_args()["FLAVOUR"])
        assert flavour == match["flavour"], f"{tag} built with FLAVOUR={flavour}"
        assert (match["flavour"] == "gpu") == any(w.startswith("TORCH_INDEX_URL=") for w in words), "the CUDA switch"
        flavours.add(flavour)
    assert flavours == {"cpu", "gpu"}


def _ignored(path: str, patterns: list[str]) -> bool:
    """Would ``.dockerignore``'s ``patterns`` leave ``path`` out? As Docker reads them,
    the last pattern that matches decides, and a ``!`` one takes the path back in."""
    parts = path.split("/")
    prefixes = ["/".join(parts[: index + 1]) for index in range(len(parts))]
    ignored = False
    for pattern in patterns:
        body = pattern.removeprefix("!")
        for prefix in prefixes:
            if fnmatch.fnmatchcase(prefix, body) or (body.startswith("**/") and fnmatch.fnmatchcase(prefix.split("/")[-1], body[3:])):
                ignored = not pattern.startswith("!")
                break
    return ignored


def test_dockerignore_leaves_out_the_machine_s_state_and_keeps_what_the_build_reads():
    patterns = [line.strip() for line in DOCKERIGNORE.read_text().splitlines() if line.strip() and not line.startswith("#")]
    for path in (
        ".git",
        ".venv",
        ".venv/bin/python",
        "outputs",
        "outputs/demo/pipeline/mlflow.db",
        "mlflow.db",
        "mlruns",
        "umvs/__pycache__/x.pyc",
        "umvs.egg-info",
        ".pytest_cache",
        "model.ckpt",
        "model.pt",
    ):
        assert _ignored(path, patterns), f"{path} would be sent to the build"
    for path in (
        "pyproject.toml",
        "README.md",
        "scripts/bootstrap.sh",
        "umvs/models/mvsnet.py",
        "jobs/configs/mvsnet_dtu.yaml",
        "labeling",
        "cluster/local.py",
        ".rayignore",
        "tests/conftest.py",
        "data/real",
        "umvs/weights/rgb2flow_synthetic.pt",
    ):
        assert (REPO / path).exists(), path
        assert not _ignored(path, patterns), f"{path} is left out of the build"
    ray_ignored = (REPO / ".rayignore").read_text().split()
    assert ".venv/" in ray_ignored, "a RayJob submitter would upload the image's .venv"


def test_a_submitted_working_folder_carries_the_shipped_weights_and_no_checkpoints():
    """``.rayignore`` read by Ray's own matcher (the one ``ray job submit
    --working-dir`` applies): the demo's RGB2Flow prior goes with the code, a run's
    checkpoints do not."""
    from ray._private.runtime_env.packaging import _get_ignore_file

    from umvs.train.loading import SHIPPED_WEIGHTS

    excluded = _get_ignore_file(REPO, ".rayignore")
    assert excluded is not None
    shipped = sorted(SHIPPED_WEIGHTS.glob("*.pt"))
    assert shipped and SHIPPED_WEIGHTS.parent.parent == REPO
    for path in shipped:
        assert not excluded(path), path
    for path in ("outputs/demo/pipeline/runs/flow/checkpoint_000001/checkpoint.pt", "model.pt", "umvs/models/model.pt", "mlflow.db"):
        assert excluded(REPO / path), path
