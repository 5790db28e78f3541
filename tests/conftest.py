"""Shared fixtures, each built once per test session: one local Ray (small object
store, no dashboard), one local head + worker cluster, the tiny synthetic dataset, and
one run of the whole chain (``chain``) whose flow model, flow cache, checkpoints and
label set the training, labelling, evaluation and pipeline tests read; an
S3-compatible server on loopback (``s3``); and one torch thread for the model tests."""

from __future__ import annotations

import os
import sys
import threading
import time
from pathlib import Path

import pytest

# MLflow's telemetry thread, where its endpoint does not answer, deletes a variable
# from os.environ while a request may be reading it: off before anything imports mlflow.
os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")

#: The repository: the working folder a submitted job uploads.
REPO = Path(__file__).resolve().parents[1]

#: Object store of the test session's Ray: small, the tests move little data.
RAY_OBJECT_STORE_BYTES = 200 * 1024**2
#: Logical GPUs (declared, not present) of the session's Ray and of each node of its
#: cluster: the GPU paths are scheduled as on a GPU cluster. In the cluster they run
#: on the CPU (``UMVS_LOGICAL_GPUS=1`` in the nodes' environment); in the session's
#: Ray, a worker given one fails as on a GPU node without CUDA.
LOGICAL_GPUS = 1
#: GPUs the chain asks for per training worker, labelling actor and task.
CHAIN_GPUS = 0.5

#: Helper modules the tests import by name (pythonpath = ["tests"]). --doctest-modules
#: would otherwise import each a second time, as ``tests.<name>``; they hold no doctests.
collect_ignore = ["mvs_cases.py"]


#: Modules whose tests start Ray or a local cluster even without the fixtures below.
RAY_MODULES = {"test_labeling.py"}
CLUSTER_MODULES = {"test_cluster.py"}


#: Groups of tests that share one session fixture, each run by one pytest-xdist worker
#: (``make test`` runs ``-n 2 --dist loadgroup``), first: the cluster (and the chain
#: on it), then the session's Ray. The other tests fill in beside them.
GROUPS = ("cluster", "ray")


@pytest.hookimpl(tryfirst=True)  # before pytest-xdist reads the xdist_group markers
def pytest_collection_modifyitems(config, items):
    """Markers from what a test needs: ``ray`` (a local Ray: the ``ray_session``
    fixture, or a module that starts one), ``cluster`` (a head + worker cluster);
    ``slow`` is set by hand. ``make test-fast`` runs the rest.

    Each test is put in the first of :data:`GROUPS` it has the marker of (an
    ``xdist_group``: one worker starts that fixture once), and the groups' tests run
    first, so that the longest group starts at once; within a group a test marked
    ``beside_chain`` runs first, so that the session's chain is built while it runs."""
    for item in items:
        module = item.path.name
        fixtures = getattr(item, "fixturenames", ())
        if "ray_session" in fixtures or module in RAY_MODULES:
            item.add_marker(pytest.mark.ray)
        if "cluster" in fixtures or module in CLUSTER_MODULES:
            item.add_marker(pytest.mark.cluster)

    def group(item) -> int:
        return next((rank for rank, name in enumerate(GROUPS) if item.get_closest_marker(name)), len(GROUPS))

    for item in items:
        if group(item) < len(GROUPS):
            item.add_marker(pytest.mark.xdist_group(GROUPS[group(item)]))
    items.sort(key=lambda item: (group(item), item.get_closest_marker("beside_chain") is None))  # stable otherwise


#: Seconds before pytest-timeout's limit at which a test still running writes its
#: diagnosis (:data:`DIAGNOSIS_FILE`).
DIAGNOSE_BEFORE_TIMEOUT_S = 30
#: The diagnosis of a test about to time out, in its pytest process's basetemp: the Ray
#: Train controllers' last log lines (:func:`controller_log_tails`) and every thread's stack.
DIAGNOSIS_FILE = "timeout-diagnosis.txt"
_diagnosis_timers: dict[str, threading.Timer] = {}


def pytest_timeout_set_timer(item, settings):
    """Beside pytest-timeout's own timer (``timeout`` in pyproject.toml; its ``thread``
    method ends the process, since a SIGALRM does not interrupt a ``ray.get``): shortly
    before it fires, the test's diagnosis goes to :data:`DIAGNOSIS_FILE` and to stderr,
    so that a hung stage shows whether it was training, restarting or waiting for
    workers. Under pytest-xdist a worker's stderr is lost: :func:`pytest_handlecrashitem`
    adds the file to the crashed test's report. Returns ``None``: the plugin sets its
    timer too."""
    if not settings.timeout or settings.timeout <= DIAGNOSE_BEFORE_TIMEOUT_S:
        return None
    started = time.time()

    def diagnose():
        import faulthandler

        path = item.config._tmp_path_factory.getbasetemp() / DIAGNOSIS_FILE
        with open(path, "w") as out:
            out.write(f"{item.nodeid} still runs after {time.time() - started:.0f} s; its process ends at {settings.timeout:g} s\n")
            out.write("the stacks of its process:\n")
            out.flush()
            faulthandler.dump_traceback(out, all_threads=True)
            out.write(f"the Ray Train controllers on this machine:\n{controller_log_tails(since=started)}\n")
        sys.__stderr__.write(path.read_text())
        sys.__stderr__.flush()

    timer = threading.Timer(settings.timeout - DIAGNOSE_BEFORE_TIMEOUT_S, diagnose)
    timer.daemon = True
    timer.start()
    _diagnosis_timers[item.nodeid] = timer
    return None


def pytest_timeout_cancel_timer(item):
    timer = _diagnosis_timers.pop(item.nodeid, None)
    if timer is not None:
        timer.cancel()
    return None


#: A pytest-xdist worker's process id, in its basetemp: its crash report looks for the
#: log of the Ray driver it was (:func:`ray_driver_fatal_lines`).
WORKER_PID_FILE = "worker.pid"


@pytest.hookimpl(trylast=True)  # after the tmpdir plugin made the basetemp factory
def pytest_configure(config):
    if hasattr(config, "workerinput"):
        (config._tmp_path_factory.getbasetemp() / WORKER_PID_FILE).write_text(str(os.getpid()))


@pytest.hookimpl(optionalhook=True)
def pytest_handlecrashitem(crashitem, report, sched):
    """pytest-xdist's report of a worker that died running ``crashitem``: with the
    worker's diagnosis where pytest-timeout ended it, and the fatal lines of the Ray
    driver it was, where Ray's core worker ended it (a failed check exits the process)."""
    worker = report.node.gateway.id
    folder = sched.config._tmp_path_factory.getbasetemp() / f"popen-{worker}"
    if (folder / DIAGNOSIS_FILE).exists():
        report.sections.append((f"{worker}'s diagnosis before its timeout", (folder / DIAGNOSIS_FILE).read_text()))
    if (folder / WORKER_PID_FILE).exists():
        fatal = ray_driver_fatal_lines(int((folder / WORKER_PID_FILE).read_text()))
        if fatal:
            report.sections.append((f"{worker}'s Ray driver log, fatal lines", fatal))


def ray_logs(name: str) -> list[str]:
    """The Ray log files called ``name`` (a glob) under the project's Ray temp folders,
    each once (a session's ``session_latest`` link would name its files a second time)."""
    import glob
    import tempfile

    from umvs.train.ray_instance import TEMP_PREFIX

    pattern = os.path.join(tempfile.gettempdir(), f"{TEMP_PREFIX}*", "**", name)
    return sorted({os.path.realpath(path) for path in glob.glob(pattern, recursive=True)})


def ray_driver_fatal_lines(pid: int) -> str:
    """The fatal (``C``/``F``) lines of the Ray driver logs of process ``pid``, each with
    its log's name."""
    import re

    fatal = re.compile(r"^\[[^\]]* [CF] \d+ \d+\]")
    lines = []
    for path in ray_logs(f"python-core-driver-*_{pid}.log"):
        lines += [f"{path}: {line[:400]}" for line in Path(path).read_text(errors="replace").splitlines() if fatal.match(line)]
    return "\n".join(lines)


def controller_log_tails(since: float, lines: int = 12) -> str:
    """The last ``lines`` records (time and first line of each message) of every Ray
    Train controller log written to after ``since`` (epoch seconds)."""
    import json

    parts = []
    for path in (p for p in ray_logs("ray-train-app-controller-*.log") if os.path.getmtime(p) >= since):
        records = []
        for line in Path(path).read_text(errors="replace").splitlines():
            try:
                record = json.loads(line)
            except ValueError:
                continue
            records.append(f"  {record.get('asctime', '?')} {(str(record.get('message', '')).splitlines() or [''])[0][:200]}")
        parts.append("\n".join([path, *records[-lines:]]))
    return "\n".join(parts) or "no Ray Train controller log written to since the test started"


@pytest.fixture(scope="session")
def ray_session():
    """A local Ray with 2 CPUs, started once for the whole test session."""
    import ray

    os.environ.setdefault("RAY_TRAIN_V2_ENABLED", "1")
    # The Ray Train controller polls its workers at this interval (default 2 s); each
    # of the session's short runs would otherwise wait for the next poll to end.
    os.environ.setdefault("RAY_TRAIN_HEALTH_CHECK_INTERVAL_S", "0.25")
    from umvs.progress import ray_runtime_env
    from umvs.train import ray_instance

    if not ray.is_initialized():  # private: its own temp folder and token; the runtime env a driver's connect gives
        ray_instance.start_private(
            num_cpus=2,
            num_gpus=LOGICAL_GPUS,
            object_store_memory=RAY_OBJECT_STORE_BYTES,
            include_dashboard=False,
            log_to_driver=False,
            runtime_env=ray_runtime_env(),
        )
    yield ray
    ray.shutdown()


@pytest.fixture(scope="session")
def micro_data(tmp_path_factory):
    """The ``micro`` synthetic dataset (2 scans, 5 views, 96x64), generated once."""
    from umvs.data import synthetic

    root = tmp_path_factory.mktemp("micro") / "data"
    synthetic.generate(synthetic.preset("micro"), root)
    return root


@pytest.fixture(scope="session")
def chain(cluster, tmp_path_factory):
    """``umvs demo --preset micro --set gpus_per_worker=0.5`` submitted once to the
    session's two-node cluster through the Jobs API: every step of
    ``jobs/configs/micro.yaml`` with half a (logical) GPU and one CPU per worker,
    actor and task (2 Ray Train workers per stage, one per node; labels on 2 Ray Data
    actors; flow cache, prediction and fusion one task per scan) on its own micro
    dataset. The pipeline's outcome (``pipeline.json``: ``steps`` with each step's
    ``checkpoint``, ``run_id``, ``metrics``, the label step's ``label_set``, the flow
    step's ``flow_cache``; ``evaluation``, ``tracking_uri``, ``parent_run_id``), plus
    ``table`` (the final table), ``root`` (the demo's folder), ``printed`` (the job's
    log), ``job`` (what :func:`cluster.submit.submit` returned), ``started_at`` and
    ``finished_at`` (epoch seconds), ``nodes`` (the cluster's node ids it ran on)."""
    import io
    import json

    from cluster.submit import submit
    from jobs.pipeline import final_table

    root = tmp_path_factory.mktemp("chain") / "demo"
    log = io.StringIO()
    nodes = sorted(node["node_id"] for node in cluster.nodes(want=2))  # a node-loss test replaces one later
    started_at = time.time()
    job = submit(
        cluster.dashboard_url,
        ["python", "-m", "jobs.cli", "demo", "--preset", "micro", "--out", str(root), "--set", f"gpus_per_worker={CHAIN_GPUS}"],
        working_dir=str(REPO),
        token=cluster.token,
        timeout_s=900,
        out=log,
    )
    assert job["status"] == "SUCCEEDED", job["logs_tail"]
    outcome = json.loads((root / "pipeline" / "pipeline.json").read_text())
    times = {"started_at": started_at, "finished_at": time.time(), "nodes": nodes}
    return {**outcome, **times, "table": final_table(outcome), "root": root, "printed": log.getvalue(), "job": job}


@pytest.fixture(scope="session")
def pretrained(ray_session, chain, micro_data, tmp_path_factory):
    """A micro pre-training on the session's Ray with flows from the chain's RGB2Flow
    computed on the fly (no cache), 2 epochs x 3 steps on 2 workers: ``(config, result,
    folder)``. The uninterrupted run that the resumed run and the run through node loss
    end equal to (``test_train.tiny_config`` names the settings)."""
    from test_train import tiny_config

    from umvs.train.trainer import train

    folder = tmp_path_factory.mktemp("pretrain")
    flow = chain["steps"]["flow"]["checkpoint"]
    config = tiny_config(micro_data, folder, "pretrain", "pre0", loss={"use_flow_depth": True}, flow_checkpoint=flow)
    return config, train(config), folder


@pytest.fixture(scope="session")
def cluster(tmp_path_factory):
    """A local two-node cluster (a head and a worker node with resource ``node_b``,
    each its own ``ray start`` on loopback, each with :data:`LOGICAL_GPUS` logical
    GPUs) and its MLflow tracking server, which every job finds through the nodes'
    ``MLFLOW_TRACKING_URI``; started once and stopped at the end.
    Tests talk to it through driver subprocesses and the Jobs API only: the test
    process may hold the session's other Ray."""
    from cluster.local import LocalCluster
    from umvs.devices import LOGICAL_GPUS_ENV

    root = tmp_path_factory.mktemp("cluster")
    with LocalCluster(
        root, num_gpus_head=LOGICAL_GPUS, num_gpus_worker=LOGICAL_GPUS, env={LOGICAL_GPUS_ENV: "1"}, tracking_server=True
    ) as running:
        yield running


class S3Server:
    """A moto S3 server on loopback with one bucket; :meth:`uri` names a new prefix."""

    BUCKET = "umvs-test"

    def __init__(self, endpoint: str):
        self.endpoint = endpoint
        self._count = 0

    def uri(self, name: str) -> str:
        self._count += 1
        return f"s3://{self.BUCKET}/{self._count:03d}-{name}"


@pytest.fixture(scope="session")
def s3():
    """An S3-compatible server (moto's server mode, a thread of this process) on
    127.0.0.1, named to every S3 client of the session through ``AWS_ENDPOINT_URL``
    (with dummy credentials), as a user points the project at MinIO or another
    S3-compatible store; Ray actors get it through the label job's runtime env."""
    import logging

    import pyarrow.fs as pafs
    from moto.server import ThreadedMotoServer

    logging.getLogger("werkzeug").setLevel(logging.WARNING)  # a line per request otherwise
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    settings = {
        "AWS_ENDPOINT_URL": f"http://{host}:{port}",
        "AWS_ACCESS_KEY_ID": "testing",
        "AWS_SECRET_ACCESS_KEY": "testing",
        "AWS_REGION": "us-east-1",
    }
    with pytest.MonkeyPatch.context() as environment:
        for name, value in settings.items():
            environment.setenv(name, value)
        pafs.S3FileSystem(endpoint_override=settings["AWS_ENDPOINT_URL"], region="us-east-1", allow_bucket_creation=True).create_dir(
            S3Server.BUCKET
        )
        try:
            yield S3Server(settings["AWS_ENDPOINT_URL"])
        finally:
            server.stop()


@pytest.fixture
def one_thread():
    """One intra-op thread: on 2 cores shared with other jobs, OpenMP's spinning
    threads make small 3-D convolutions ~20x slower than a single thread.

    The model test files use it for every test with
    ``pytestmark = pytest.mark.usefixtures("one_thread")``.
    """
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)
