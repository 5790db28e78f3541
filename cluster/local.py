"""A local multi-node Ray cluster for development: a head and a worker node on one
machine, as separate ``ray start`` processes (:class:`LocalCluster`). Its command line,
``python -m cluster.local up|status|down`` (``umvs cluster``), is :mod:`cluster.local_cli`.

It records ports, address, session ids and temp folder in ``<root>/cluster.json``;
:meth:`LocalCluster.stop` ends exactly those processes (never ``ray stop``, which ends
every Ray process on the machine). The worker carries the custom resource ``node_b``
and the head has no GPUs, as on the real cluster. Token authentication stays on
(``<root>/auth_token``): Ray's gRPC servers listen on every interface, and the token is
what keeps others out; the dashboard binds 127.0.0.1 only. Without ``ray[default]``
there is no Jobs API (:attr:`LocalCluster.jobs_api` is False).

With ``tracking_server=True`` it also runs the cluster's MLflow tracking server
(:class:`cluster.tracking_server.TrackingServer`: its store under ``<root>/tracking``,
its artifacts under ``<root>/shared/mlartifacts``, bound to 127.0.0.1) and gives its URI
to both nodes' Ray as ``MLFLOW_TRACKING_URI``, so every job driver and Ray worker on the
cluster logs there; :meth:`LocalCluster.stop` stops it after the nodes.
"""

from __future__ import annotations

import importlib
import json
import logging
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from cluster.address import AUTH_MODE_ENV, TOKEN_ENV, TOKEN_PATH_ENV, ClusterAuthError, ClusterUnreachableError, check_address
from cluster.processes import port_free, signal_all, wait_gone
from cluster.tracking_server import StartError, TrackingServer, refuse_running_record
from umvs.errors import ConfigError, MissingFileError, UMVSError

logger = logging.getLogger(__name__)

#: The record :meth:`LocalCluster.start` writes and :meth:`LocalCluster.load` reads.
RECORD_NAME = "cluster.json"
#: The cluster's own auth token, unless a token file is given.
TOKEN_NAME = "auth_token"
#: Ray's temp folders: short, because Ray puts Unix sockets inside (paths <= 107 bytes).
TEMP_PREFIX = "umvs-ray-"
#: The worker node's own temp folder, inside the head's (:meth:`LocalCluster.node_temp_dir`).
WORKER_TEMP_DIR = "w"
#: Object store per node: a dev cluster moves little data (Ray's minimum is 75 MiB).
OBJECT_STORE_BYTES = 128 * 1024**2
#: Time for one ``ray start`` and for both nodes to show up alive.
START_TIMEOUT_S = 90.0
#: Tries of one node's ``ray start`` whose raylet missed Ray's own (fixed, 30 s)
#: registration limit, and the line ``ray start`` then ends with.
START_ATTEMPTS = 3
RAYLET_TIMEOUT_MESSAGE = "timed out during startup"
#: SIGTERM-to-SIGKILL grace when stopping: Ray's processes exit within a second or two.
STOP_GRACE_S = 6.0
#: The tracking server's folder (store, log) under the root, and its artifacts' under
#: the shared storage.
TRACKING_DIR = "tracking"
TRACKING_ARTIFACTS_DIR = "mlartifacts"
#: MLflow settings of the nodes' processes with a tracking server. MLflow's usage
#: telemetry is off, as Ray's usage stats are: its start-up thread, where the telemetry
#: endpoint does not answer, removes a variable from ``os.environ`` while the HTTP
#: client may be iterating it (a ``KeyError`` in a request).
NODE_MLFLOW_ENV = {"MLFLOW_DISABLE_TELEMETRY": "true"}
#: The worker node's default custom resources.
DEFAULT_WORKER_RESOURCES = {"node_b": 1.0}
#: Resources that ``ray start`` sets from its own flags, never from ``--resources``.
BUILTIN_RESOURCES = ("CPU", "GPU", "memory", "object_store_memory")
#: Environment variables that would point Ray clients at another cluster.
_FOREIGN_ENV = ("RAY_ADDRESS", "RAY_API_SERVER_ADDRESS", "RAY_TMPDIR", TOKEN_ENV)
#: Per-node ports, each picked free on 127.0.0.1 (Ray's fixed defaults collide when two
#: nodes or two clusters share a machine).
_NODE_PORTS = (
    "node-manager-port",
    "object-manager-port",
    "metrics-export-port",
    "dashboard-agent-listen-port",
    "dashboard-agent-grpc-port",
    "runtime-env-agent-port",
)
#: Marks the probe's answer among Ray's own output.
_PROBE_MARK = "UMVS_NODES "
#: A driver that waits for ``want`` alive nodes and prints them as one JSON line.
_NODES_PROBE = r"""
import json, sys, time
import ray
address, want, timeout_s = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
ray.init(address=address, log_to_driver=False, logging_level="ERROR", configure_logging=False)
deadline = time.monotonic() + timeout_s
while True:
    nodes = [
        {"node_id": n["NodeID"], "ip": n["NodeManagerAddress"], "resources": n["Resources"],
         "is_head": "node:__internal_head__" in n["Resources"]}
        for n in ray.nodes() if n["Alive"]
    ]
    if len(nodes) >= want or time.monotonic() > deadline:
        break
    time.sleep(0.2)
print("UMVS_NODES " + json.dumps(nodes), flush=True)
ray.shutdown()
"""


class ClusterStartError(StartError):
    """A node of the local cluster did not start (``what``: which step; ``log``: its log file)."""


def jobs_api_available() -> bool:
    """Whether this Ray install can serve the Jobs API (the dashboard's ``ray[default]``
    dependencies import). Without them Ray runs its dashboard in a minimal mode that
    has no HTTP server."""
    try:
        importlib.import_module("ray.dashboard.optional_deps")
    except ImportError:
        return False
    return True


class LocalCluster:
    """A head and a worker node on this machine, as separate ``ray start`` processes.

    Args:
        root_dir: folder of the record (``cluster.json``), the start logs, the token
            and ``shared/`` (the dev cluster's shared storage for checkpoints and label
            sets: a local path here, an object-store URI or NFS on a real cluster).
        head_port: GCS port; ``None``: a free port.
        dashboard_port: dashboard / Jobs API port; ``None``: a free port (8265 is
            Ray's default, taken by the CLI).
        num_cpus_head, num_cpus_worker: logical CPUs of each node.
        num_gpus_head, num_gpus_worker: GPUs each node declares to Ray (the head none,
            as on the real cluster; the worker ``None``: what Ray detects). Declared
            GPUs need no hardware: with ``env={"UMVS_LOGICAL_GPUS": "1"}`` the work
            given them runs on the CPU (:mod:`umvs.devices`), to test scheduling.
        env: extra environment of both nodes' processes, and so of every worker and
            job driver they start.
        worker_resources: custom resources of the worker node.
        token_file: the cluster's auth token file; ``None``: ``<root_dir>/auth_token``.
            Created with a fresh token where missing; an existing one is kept.
        object_store_bytes: object store of each node.
        include_dashboard: ``None``: where the Jobs API's dependencies are installed;
            ``True``: required (raise if they are missing); ``False``: no dashboard.
        start_timeout_s: limit for each ``ray start`` and for the nodes to be alive.
        tracking_server: also run an MLflow tracking server (:attr:`tracking_uri`) and
            set ``MLFLOW_TRACKING_URI`` to it for every process of the nodes.

    Example (needs a few seconds and free CPUs, so not run as a doctest)::

        with LocalCluster("outputs/cluster") as cluster:
            print(cluster.status()["nodes"])
    """

    def __init__(
        self,
        root_dir: str | os.PathLike,
        *,
        head_port: int | None = None,
        dashboard_port: int | None = None,
        num_cpus_head: float = 1,
        num_cpus_worker: float = 1,
        worker_resources: dict[str, float] | None = None,
        num_gpus_head: float = 0,
        num_gpus_worker: float | None = None,
        env: dict[str, str] | None = None,
        token_file: str | os.PathLike | None = None,
        object_store_bytes: int = OBJECT_STORE_BYTES,
        include_dashboard: bool | None = None,
        start_timeout_s: float = START_TIMEOUT_S,
        tracking_server: bool = False,
    ):
        self.root_dir = Path(root_dir).resolve()
        self.head_port = head_port
        self.dashboard_port = dashboard_port
        self.num_cpus_head = num_cpus_head
        self.num_cpus_worker = num_cpus_worker
        self.worker_resources = dict(DEFAULT_WORKER_RESOURCES if worker_resources is None else worker_resources)
        self.num_gpus_head, self.num_gpus_worker = num_gpus_head, num_gpus_worker
        self.env = dict(env or {})
        self.token_file = Path(token_file).expanduser().resolve() if token_file is not None else self.root_dir / TOKEN_NAME
        self.object_store_bytes = int(object_store_bytes)
        self.include_dashboard = include_dashboard
        self.start_timeout_s = float(start_timeout_s)
        self.temp_dir: Path | None = None
        self.sessions: dict[str, int] = {}
        self.ports: dict[str, int] = {}
        self.jobs_api = False
        self.tracking_server = bool(tracking_server)
        self.tracking: TrackingServer | None = None
        _check_positive("num_cpus_head", num_cpus_head)
        _check_positive("num_cpus_worker", num_cpus_worker)
        for field, gpus in (("num_gpus_head", num_gpus_head), ("num_gpus_worker", num_gpus_worker)):
            if gpus is not None and not (isinstance(gpus, (int, float)) and not isinstance(gpus, bool) and gpus >= 0):
                raise ConfigError(field, "a number of GPUs >= 0", gpus)
        for name, amount in self.worker_resources.items():
            if name in BUILTIN_RESOURCES:
                raise ConfigError(f"worker_resources.{name}", "a custom resource (CPUs are num_cpus_worker; GPUs are detected)", name)
            if not isinstance(amount, (int, float)) or amount <= 0:
                raise ConfigError(f"worker_resources.{name}", "a positive number of units", amount)

    # -- where it is -------------------------------------------------------------------

    @property
    def record_path(self) -> Path:
        return self.root_dir / RECORD_NAME

    @property
    def address(self) -> str:
        """The GCS address for ``ray.init(address=…)`` and ``ray start --address``."""
        return f"127.0.0.1:{self.ports['gcs']}"

    @property
    def dashboard_url(self) -> str | None:
        """The Jobs API address (``umvs submit --address``), or ``None`` without one."""
        return f"http://127.0.0.1:{self.ports['dashboard']}" if self.jobs_api else None

    @property
    def shared_storage(self) -> Path:
        """The dev cluster's shared storage folder (every node is this machine)."""
        return self.root_dir / "shared"

    @property
    def tracking_uri(self) -> str | None:
        """The tracking server's URI (``MLFLOW_TRACKING_URI`` on the nodes), or ``None``."""
        return self.tracking.uri if self.tracking is not None and self.tracking.port is not None else None

    @property
    def token(self) -> str:
        """The cluster's auth token."""
        return self.token_file.read_text().strip()

    def driver_env(self, base: dict[str, str] | None = None) -> dict[str, str]:
        """Environment for a process that talks to this cluster (its nodes, drivers, job
        clients): token auth on, this cluster's token file, no address of another one."""
        env = dict(os.environ if base is None else base)
        for name in _FOREIGN_ENV:
            env.pop(name, None)
        env[AUTH_MODE_ENV] = "token"
        env[TOKEN_PATH_ENV] = str(self.token_file)
        env["RAY_USAGE_STATS_ENABLED"] = "0"
        # Jobs' entrypoints (``python -m jobs.X``) must find this environment's Python.
        bin_dir = str(Path(sys.executable).parent)
        if env.get("PATH", "").split(os.pathsep)[0] != bin_dir:
            env["PATH"] = bin_dir + os.pathsep + env.get("PATH", "")
        return env

    # -- life cycle --------------------------------------------------------------------

    def start(self) -> "LocalCluster":
        """Start the head, then the worker; return once both nodes are alive (and the
        Jobs API answers, where there is one).

        Raises:
            UMVSError: a cluster recorded under ``root_dir`` still runs.
            ConfigError: a requested port is taken.
            ClusterStartError: a node did not start; everything started is ended.
        """
        self._refuse_running_record()
        self.jobs_api = self._want_dashboard()
        self.root_dir.mkdir(parents=True, exist_ok=True)
        (self.root_dir / "logs").mkdir(exist_ok=True)
        self.shared_storage.mkdir(exist_ok=True)
        _ensure_token_file(self.token_file)
        self.ports, self.sessions = self._pick_ports(), {}
        self.temp_dir = Path(tempfile.mkdtemp(prefix=TEMP_PREFIX, dir=_short_tmp()))
        try:
            if self.tracking_server:  # its URI goes into the nodes' environment; it comes up meanwhile
                self.tracking = TrackingServer(self.root_dir / TRACKING_DIR, self.shared_storage / TRACKING_ARTIFACTS_DIR)
                self.tracking.start(wait=False)
            self._ray_start("head")
            self._ray_start("worker")
            self._wait_ready()
            if self.tracking is not None:
                self.tracking.wait_ready()
        except BaseException:
            self.stop()
            raise
        logger.info("local cluster up: %s (dashboard %s, tracking %s)", self.address, self.dashboard_url, self.tracking_uri)
        return self

    def stop(self, grace_s: float = STOP_GRACE_S) -> int:
        """End this cluster's processes (only those), remove its temp folder and record.

        Returns:
            How many processes were ended (0 when nothing ran).
        """
        ended = 0
        if self.temp_dir is not None:
            ended = _end_processes(set(self.sessions.values()), str(self.temp_dir), grace_s)
            if self.temp_dir.name.startswith(TEMP_PREFIX):
                shutil.rmtree(self.temp_dir, ignore_errors=True)
        if self.tracking is not None:  # after the nodes: their jobs may log to it until they end
            ended += self.tracking.stop()
        self.record_path.unlink(missing_ok=True)
        return ended

    def kill_worker_node(self) -> list[int]:
        """Kill the worker node as a lost machine dies: SIGKILL to its raylet and every
        other process of its ``ray start`` (Ray workers included), no shutdown. For
        fault tests; :meth:`restart_worker_node` brings it back. Returns the pids."""
        session = self.sessions.get("worker")
        if self.temp_dir is None or session is None:
            raise UMVSError("the local cluster has no running worker node to kill")
        procs = [p for p in _cluster_processes({session}, str(self.temp_dir)) if _session_of(p) == session]
        signal_all(procs, signal.SIGKILL)
        wait_gone(procs, 5.0)
        return sorted(p.pid for p in procs)

    def restart_worker_node(self) -> None:
        """Start the worker node again (a new node, on fresh ports) after
        :meth:`kill_worker_node`; returns once both nodes are alive."""
        self._fresh_node_ports("worker")
        self._ray_start("worker")
        self.nodes(want=2, timeout_s=self.start_timeout_s)

    def processes(self) -> list[int]:
        """Pids of this cluster's live processes, its tracking server's included (none
        after :meth:`stop`)."""
        pids = [] if self.temp_dir is None else [p.pid for p in _cluster_processes(set(self.sessions.values()), str(self.temp_dir))]
        if self.tracking is not None:
            pids += [p.pid for p in self.tracking.processes()]
        return sorted(pids)

    def status(self, probe: bool = True, timeout_s: float = 30.0) -> dict:
        """What runs: ``{"running", "address", "dashboard_url", "jobs_api", "tracking_uri",
        "nodes", "tracking_answers", "processes", "token_file", "shared_storage",
        "root_dir"}``; ``nodes`` (the alive nodes, from a short driver) and
        ``tracking_answers`` (where there is a tracking server) only with ``probe``."""
        pids = self.processes()
        info: dict = {
            "running": bool(pids),
            "address": self.address if self.ports else None,
            "dashboard_url": self.dashboard_url if self.ports else None,
            "jobs_api": self.jobs_api,
            "tracking_uri": self.tracking_uri,
            "processes": len(pids),
            "token_file": str(self.token_file),
            "shared_storage": str(self.shared_storage),
            "root_dir": str(self.root_dir),
        }
        if probe and pids:
            info["nodes"] = self.nodes(want=1, timeout_s=timeout_s)
            if self.tracking is not None:
                info["tracking_answers"] = self.tracking.answers()
        return info

    def nodes(self, want: int = 1, timeout_s: float = 30.0) -> list[dict]:
        """The alive nodes (``node_id``, ``ip``, ``resources``, ``is_head``), waiting up to
        ``timeout_s`` until there are ``want`` of them. Runs a short driver process (the
        caller's own process never connects to the cluster)."""
        command = [sys.executable, "-c", _NODES_PROBE, self.address, str(want), str(timeout_s)]
        try:
            done = subprocess.run(
                command, env=self.driver_env(), capture_output=True, text=True, timeout=timeout_s + 60, stdin=subprocess.DEVNULL
            )
        except subprocess.TimeoutExpired:
            raise ClusterUnreachableError(self.address, "a Ray GCS answering a driver", f"no answer within {timeout_s + 60:g} s") from None
        for line in done.stdout.splitlines():
            if line.startswith(_PROBE_MARK):
                return json.loads(line[len(_PROBE_MARK) :])
        raise ClusterUnreachableError(
            self.address, "a Ray GCS answering a driver", "the driver failed:\n" + _tail(done.stdout + done.stderr)
        )

    def __enter__(self) -> "LocalCluster":
        return self.start()

    def __exit__(self, *exc_info) -> None:
        self.stop()

    # -- the record --------------------------------------------------------------------

    @classmethod
    def load(cls, root_dir: str | os.PathLike) -> "LocalCluster":
        """The cluster recorded in ``<root_dir>/cluster.json`` by :meth:`start`.

        Raises:
            MissingFileError: no cluster was started from ``root_dir``.
        """
        path = Path(root_dir).resolve() / RECORD_NAME
        if not path.is_file():
            raise MissingFileError(path, "the record of a cluster started with `python -m cluster.local up` (none runs from this root)")
        try:
            record = json.loads(path.read_text())
            cluster = cls(
                root_dir,
                num_cpus_head=record["num_cpus_head"],
                num_cpus_worker=record["num_cpus_worker"],
                worker_resources=record["worker_resources"],
                token_file=record["token_file"],
                object_store_bytes=record["object_store_bytes"],
            )
            cluster.temp_dir = Path(record["temp_dir"])
            cluster.sessions = {role: int(sid) for role, sid in record["sessions"].items()}
            cluster.ports = {name: int(port) for name, port in record["ports"].items()}
            cluster.jobs_api = bool(record["jobs_api"])
            if record.get("tracking_server"):
                cluster.tracking = TrackingServer.from_record(record["tracking_server"], source=str(path))
                cluster.tracking_server = True
        except (ValueError, KeyError, TypeError) as exc:
            raise ConfigError(f"cluster.json: {exc}", "a record written by `python -m cluster.local up`", source=str(path)) from None
        return cluster

    def _write_record(self) -> None:
        from umvs.io.atomic import atomic_write_text

        record = {
            "address": self.address,
            "dashboard_url": self.dashboard_url,
            "jobs_api": self.jobs_api,
            "tracking_uri": self.tracking_uri,
            "tracking_server": self.tracking.record() if self.tracking is not None else None,
            "ports": self.ports,
            "sessions": self.sessions,
            "temp_dir": str(self.temp_dir),
            "token_file": str(self.token_file),
            "shared_storage": str(self.shared_storage),
            "num_cpus_head": self.num_cpus_head,
            "num_cpus_worker": self.num_cpus_worker,
            "worker_resources": self.worker_resources,
            "object_store_bytes": self.object_store_bytes,
            "started_at": time.strftime("%Y-%m-%dT%H:%M:%S"),
        }
        atomic_write_text(self.record_path, json.dumps(record, indent=2, sort_keys=True) + "\n")

    def _refuse_running_record(self) -> None:
        refuse_running_record(
            self.record_path,
            lambda: LocalCluster.load(self.root_dir),
            lambda previous: UMVSError(
                f"{self.record_path}: a cluster started from this root still runs at {previous.address}; "
                f"run `python -m cluster.local down --root {self.root_dir}` first"
            ),
            clean_stale=lambda previous: previous.stop(),  # its temp folder too
        )

    # -- starting ----------------------------------------------------------------------

    def _want_dashboard(self) -> bool:
        available = jobs_api_available()
        if self.include_dashboard and not available:
            raise ConfigError("include_dashboard", "the Jobs API's dependencies (pip install 'ray[default]')", "they are not installed")
        return available if self.include_dashboard is None else bool(self.include_dashboard)

    def _pick_ports(self) -> dict[str, int]:
        wanted = {"gcs": self.head_port, "dashboard": self.dashboard_port}
        for name, port in wanted.items():
            if port is not None and not port_free("127.0.0.1", port):
                raise ConfigError(f"{name}_port", "a free port on 127.0.0.1 (or none, for any free port)", f"{port}, which is in use")
        names = [f"head-{p}" for p in _NODE_PORTS] + [f"worker-{p}" for p in _NODE_PORTS]
        names += [name for name, port in wanted.items() if port is None]
        free = dict(zip(names, _free_ports(len(names)), strict=True))
        return {**{name: port for name, port in wanted.items() if port is not None}, **free}

    def _head_args(self) -> list[str]:
        args = ["--head", "--port", str(self.ports["gcs"]), "--num-cpus", _num(self.num_cpus_head)]
        args += ["--num-gpus", _num(self.num_gpus_head)]
        args += ["--dashboard-host", "127.0.0.1", "--dashboard-port", str(self.ports["dashboard"])]
        args += ["--include-dashboard", "true" if self.jobs_api else "false"]
        return args + self._common_args("head")

    def _worker_args(self) -> list[str]:
        args = ["--address", self.address, "--num-cpus", _num(self.num_cpus_worker), "--resources", json.dumps(self.worker_resources)]
        if self.num_gpus_worker is not None:
            args += ["--num-gpus", _num(self.num_gpus_worker)]
        return args + self._common_args("worker")

    def node_temp_dir(self, role: str) -> Path:
        """The ``role`` node's own Ray temp folder, as each machine of a real cluster has
        one: the head's is :attr:`temp_dir`, the worker's a folder in it. Sharing one, the
        worker's runtime-env agent unpacked a job's ``working_dir`` again over the
        head's, and the job's driver, whose working folder it is, lost its cwd."""
        assert self.temp_dir is not None
        return self.temp_dir if role == "head" else self.temp_dir / WORKER_TEMP_DIR

    def _common_args(self, role: str) -> list[str]:
        args = ["--node-ip-address", "127.0.0.1", "--temp-dir", str(self.node_temp_dir(role))]
        args += ["--object-store-memory", str(self.object_store_bytes)]
        for name in _NODE_PORTS:
            args += [f"--{name}", str(self.ports[f"{role}-{name}"])]
        return args + ["--disable-usage-stats", "--log-style", "record", "--log-color", "false"]

    def _fresh_node_ports(self, role: str) -> None:
        """New free ports for the ``role`` node's own servers (not the GCS's)."""
        fresh = [f"{role}-{name}" for name in _NODE_PORTS]
        self.ports.update(zip(fresh, _free_ports(len(fresh)), strict=True))

    def _ray_start(self, role: str) -> None:
        """``ray start`` the ``role`` node (``head`` or ``worker``). A raylet that
        misses Ray's fixed 30 s to register (a busy machine) is killed with every
        process of its start, and started again, up to :data:`START_ATTEMPTS` times."""
        for attempt in range(1, START_ATTEMPTS + 1):
            try:
                self._ray_start_once(role)
                return
            except ClusterStartError as exc:
                if attempt == START_ATTEMPTS or RAYLET_TIMEOUT_MESSAGE not in str(exc):
                    raise
                logger.warning("the %s node's raylet did not register in Ray's 30 s; starting it again", role)
                session = self.sessions.pop(role)
                procs = [p for p in _cluster_processes({session}, str(self.temp_dir)) if _session_of(p) == session]
                signal_all(procs, signal.SIGKILL)
                wait_gone(procs, 5.0)
                self._fresh_node_ports(role)

    def _ray_start_once(self, role: str) -> None:
        args = self._head_args() if role == "head" else self._worker_args()
        log_path = self.root_dir / "logs" / f"{role}-start.log"
        with open(log_path, "wb") as log:
            proc = subprocess.Popen(
                [_ray_executable(), "start", *args],
                stdout=log,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                # RAY_ADDRESS: how the processes of these nodes find their own cluster
                # (the State API would otherwise read Ray's machine-wide default files).
                env={**self.driver_env(), **self.env, "RAY_ADDRESS": self.address, **self._tracking_env()},
                cwd=self.root_dir,
                start_new_session=True,  # its daemons keep this session id: how stop() finds them
            )
        self.sessions[role] = proc.pid
        self._write_record()
        try:
            code = proc.wait(timeout=self.start_timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            raise ClusterStartError(
                f"`ray start` of the {role} node took longer than {self.start_timeout_s:g} s",
                log_path,
                _tail(log_path.read_text(errors="replace")),
            ) from None
        if code != 0:
            raise ClusterStartError(
                f"`ray start` of the {role} node exited with status {code}", log_path, _tail(log_path.read_text(errors="replace"))
            )

    def _tracking_env(self) -> dict[str, str]:
        """``MLFLOW_TRACKING_URI`` and the bounds on MLflow's HTTP retries for the nodes'
        processes (each bound only where this environment sets none); empty without a
        tracking server."""
        if self.tracking_uri is None:
            return {}
        from umvs.train.tracking import HTTP_LIMITS

        own = {k: os.environ[k] for k in (*HTTP_LIMITS, *NODE_MLFLOW_ENV) if k in os.environ}
        return {**HTTP_LIMITS, **NODE_MLFLOW_ENV, **own, "MLFLOW_TRACKING_URI": self.tracking_uri}

    def _wait_ready(self) -> None:
        deadline = time.monotonic() + self.start_timeout_s
        nodes = self.nodes(want=2, timeout_s=self.start_timeout_s)
        if len(nodes) < 2:
            raise ClusterStartError(f"only {len(nodes)} of 2 nodes alive after {self.start_timeout_s:g} s", self.root_dir / "logs")
        while self.jobs_api:
            try:
                check_address(self.dashboard_url, timeout_s=2.0, token=self.token)
                break
            except (ClusterUnreachableError, ClusterAuthError) as exc:
                if time.monotonic() > deadline:
                    raise ClusterStartError(f"the Jobs API at {self.dashboard_url} did not answer: {exc}", self.temp_dir) from None
                time.sleep(0.3)


# -- processes ---------------------------------------------------------------------------


def _cluster_processes(sessions: set[int], marker: str):
    """Live processes of the cluster: members of its sessions (only where one of them
    names the cluster's temp folder, so a reused session id never matches), and any
    process that names the temp folder. Zombies (already dead) are left out."""
    import psutil

    members, named = [], []
    own = {os.getpid(), os.getppid()}
    for proc in psutil.process_iter(["cmdline", "status"]):
        try:
            if proc.pid in own or proc.info["status"] == psutil.STATUS_ZOMBIE:
                continue
            has_marker = marker in " ".join(proc.info["cmdline"] or ())
            if os.getsid(proc.pid) in sessions:
                members.append((proc, has_marker))
            elif has_marker:
                named.append(proc)
        except (psutil.Error, OSError):
            continue
    ours = any(has_marker for _, has_marker in members)
    return named + ([proc for proc, _ in members] if ours else [])


def _end_processes(sessions: set[int], marker: str, grace_s: float) -> int:
    """SIGTERM the cluster's processes (raylets and agents first, the GCS last, as
    ``ray stop`` orders them), SIGKILL what is left after the grace time."""
    procs = _cluster_processes(sessions, marker)
    gcs = [p for p in procs if _name(p) == "gcs_server"]
    rest = [p for p in procs if p not in gcs]
    for group, share in ((rest, 0.6), (gcs, 0.4)):
        signal_all(group, signal.SIGTERM)
        left = wait_gone(group, grace_s * share)
        signal_all(left, signal.SIGKILL)
        wait_gone(left, 2.0)
    stragglers = _cluster_processes(sessions, marker)  # anything spawned meanwhile
    signal_all(stragglers, signal.SIGKILL)
    wait_gone(stragglers, 2.0)
    return len(procs) + len(stragglers)


def _session_of(proc) -> int | None:
    try:
        return os.getsid(proc.pid)
    except OSError:
        return None


def _name(proc) -> str:
    try:
        return proc.name()
    except Exception:
        return ""


# -- small helpers -----------------------------------------------------------------------


def _ray_executable() -> str:
    beside = Path(sys.executable).parent / "ray"
    if beside.is_file():
        return str(beside)
    found = shutil.which("ray")
    if found is None:
        raise MissingFileError(beside, "the `ray` command of this Python environment (pip install 'ray[default]')")
    return found


def _ensure_token_file(path: Path) -> None:
    if path.is_file() and path.read_text().strip():
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    # Ray's own token format: 256 random bits as hex (authentication_token_generator).
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as file:
        file.write(secrets.token_hex(32))


def _free_ports(count: int) -> list[int]:
    """``count`` distinct ports that are free on 127.0.0.1 now (the OS picks them)."""
    sockets = []
    try:
        for _ in range(count):
            sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            sock.bind(("127.0.0.1", 0))
            sockets.append(sock)
        return [sock.getsockname()[1] for sock in sockets]
    finally:
        for sock in sockets:
            sock.close()


def _short_tmp() -> str:
    return "/tmp" if os.path.isdir("/tmp") else tempfile.gettempdir()


def _num(value: float) -> str:
    return str(int(value)) if float(value).is_integer() else str(value)


def _check_positive(field: str, value: float) -> None:
    if not isinstance(value, (int, float)) or value <= 0:
        raise ConfigError(field, "a positive number of CPUs", value)


def _tail(text: str, lines: int = 25) -> str:
    return "\n".join(text.strip().splitlines()[-lines:])


if __name__ == "__main__":  # `python -m cluster.local`: the command line lives in cluster.local_cli
    from cluster.local_cli import main

    sys.exit(main())
