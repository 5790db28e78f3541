"""Connect to a Ray cluster, or start a private local instance, without surprises.

Ray helpers that run inside a cluster (the State API used by Ray Train's placement
group cleaner, for one) find "the" cluster through ``RAY_ADDRESS``, then through the
``ray_current_cluster`` file of Ray's default temp folder, which every local instance on
the machine shares. A local instance started here is therefore private:

- its own temp folder (``RAY_TMPDIR`` in the environment of the processes it starts),
  whose ``ray_current_cluster`` names this instance and no other;
- token authentication, with a token file of its own;
- the dashboard, when asked for, on 127.0.0.1.

Listeners that cannot be confined: ``ray.init`` resolves 127.0.0.1 to the machine's
address for the node, and the GCS, raylet, object manager and worker gRPC servers listen
on every interface. The token guards them. A cluster started with ``ray start
--node-ip-address 127.0.0.1`` (``umvs cluster up``) keeps its node listeners on loopback.

A given address is probed first, so a dead one fails in seconds instead of the minutes
``ray.init`` retries for.
"""

from __future__ import annotations

import contextlib
import logging
import os
import secrets
import socket
import sys
import tempfile
from pathlib import Path
from typing import Any, Iterator

from umvs.errors import ConfigError, UMVSError

log = logging.getLogger(__name__)

#: Seconds to wait for a given address to answer as a gRPC server (Ray's GCS).
PROBE_TIMEOUT_S = 5.0
#: Prefix of the temp folders of private instances (kept short: Ray puts Unix sockets
#: inside, and a socket path has at most 107 bytes).
TEMP_PREFIX = "umvs-ray-"
#: Variables that would make Ray attach to or authenticate against another cluster.
_FOREIGN_ENV = ("RAY_ADDRESS", "RAY_API_SERVER_ADDRESS", "RAY_AUTH_TOKEN", "RAY_AUTH_TOKEN_PATH", "RAY_AUTH_MODE", "RAY_TMPDIR")


class RayUnreachableError(UMVSError, ConnectionError):
    """Nothing that speaks Ray's protocol answers at an address."""

    def __init__(self, address: str, reason: str):
        self.address = address
        self.reason = reason
        super().__init__(f"{address}: expected a running Ray cluster (its GCS address, host:port); {reason}")

    def __reduce__(self):
        return (type(self), (self.address, self.reason))


def connect(address: str | None = None, **init_kwargs: Any) -> bool:
    """Attach to ``address`` (or ``RAY_ADDRESS``), else start a private local instance.

    ``init_kwargs`` go to ``ray.init``, the runtime env with the project's worker set-up
    (:func:`umvs.progress.ray_runtime_env`: logging at the driver's verbosity). Returns
    False when this process was already connected (nothing done), True otherwise.

    Raises:
        RayUnreachableError: the address does not answer within :data:`PROBE_TIMEOUT_S`.
    """
    import ray

    from umvs.progress import ray_runtime_env

    if ray.is_initialized():
        return False
    init_kwargs["runtime_env"] = ray_runtime_env(init_kwargs.get("runtime_env"))
    address = address or os.environ.get("RAY_ADDRESS") or None
    if address and address != "auto":
        probe(address)
        ray.init(address=address, **init_kwargs)
        return True
    if address == "auto":
        ray.init(address="auto", **init_kwargs)
        return True
    start_private(**init_kwargs)
    return True


#: Tries of a private instance's start: Ray gives its raylet a fixed 30 s to register,
#: which a machine busy starting other clusters can miss.
START_ATTEMPTS = 3
STARTUP_TIMEOUT_MESSAGE = "timed out during startup"


def start_private(**init_kwargs: Any) -> str:
    """``ray.init`` a local instance isolated from every other one on this machine;
    returns its GCS address. Its logs stay in ``/tmp/umvs-ray-*/ray/session_*``."""
    import ray

    root = Path(tempfile.mkdtemp(prefix=TEMP_PREFIX, dir="/tmp" if os.path.isdir("/tmp") else None))
    token_file = root / "auth_token"
    token_file.write_text(secrets.token_hex(32))
    token_file.chmod(0o600)
    temp_dir = root / "ray"
    private_env = {"RAY_TMPDIR": str(root), "RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN_PATH": str(token_file)}
    init_kwargs.setdefault("include_dashboard", False)
    if init_kwargs["include_dashboard"]:
        init_kwargs.setdefault("dashboard_host", "127.0.0.1")
    for attempt in range(1, START_ATTEMPTS + 1):
        try:
            with _environment(private_env):  # the processes ray.init starts inherit it
                context = ray.init(_temp_dir=str(temp_dir), **init_kwargs)
            break
        except Exception as exc:  # Ray raises a bare Exception for this one
            if attempt == START_ATTEMPTS or STARTUP_TIMEOUT_MESSAGE not in str(exc):
                raise
            log.warning("the local Ray's raylet did not register in Ray's 30 s (a busy machine); starting it again (%s)", exc)
            ray.shutdown()
            _kill_processes_of(temp_dir)  # the failed start's GCS and raylet are nobody's now
    gcs_address = context.address_info["gcs_address"]  # type: ignore[attr-defined]  # a RayContext
    # Ray's own "latest cluster" file, read where no address is given (the State API).
    (temp_dir / "ray_current_cluster").write_text(gcs_address)
    _PRIVATE.clear()
    _PRIVATE.update(private_env, RAY_ADDRESS=gcs_address)
    log.info("private Ray instance %s, temp folder %s", gcs_address, temp_dir)
    return gcs_address


def _kill_processes_of(temp_dir: Path) -> None:
    """SIGKILL every process whose command line names ``temp_dir`` (a private
    instance's GCS, raylet and their helpers), and wait for them to end."""
    import psutil

    mine = []
    for process in psutil.process_iter(["cmdline"]):
        if any(str(temp_dir) in part for part in process.info["cmdline"] or ()):
            with contextlib.suppress(psutil.Error):
                process.kill()
                mine.append(process)
    psutil.wait_procs(mine, timeout=10)


def private_env() -> dict[str, str]:
    """Environment for another process to join this process's private instance (its
    address, temp folder and token file); empty when none was started here."""
    return dict(_PRIVATE)


_PRIVATE: dict[str, str] = {}


def probe(address: str, timeout_s: float = PROBE_TIMEOUT_S) -> None:
    """Raise :class:`RayUnreachableError` unless a gRPC server (Ray's GCS or its client
    server, for ``ray://``) accepts a connection at ``address`` within ``timeout_s``."""
    import grpc

    target = address.removeprefix("ray://")
    host, _, port = target.rpartition(":")
    if not host or not port.isdigit():
        raise RayUnreachableError(address, "it is not of the form host:port")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s).close()
    except OSError as exc:
        raise RayUnreachableError(address, f"cannot connect ({exc.strerror or exc})") from None
    channel = grpc.insecure_channel(target)
    try:
        grpc.channel_ready_future(channel).result(timeout=timeout_s)
    except grpc.FutureTimeoutError:
        raise RayUnreachableError(address, f"something listens there but does not speak gRPC within {timeout_s:g} s") from None
    finally:
        channel.close()


def project_error(exc: BaseException) -> UMVSError | None:
    """The project's error inside a Ray-wrapped one (a worker's or an actor's bad input):
    Ray keeps it as ``cause`` (tasks, actors), in ``worker_failures`` (Ray Train) or as
    ``controller_failure``; ``None`` if there is none."""
    seen: set[int] = set()
    stack: list[Any] = [exc]
    while stack:
        current = stack.pop()
        if current is None or id(current) in seen:
            continue
        seen.add(id(current))
        if isinstance(current, UMVSError):
            return current
        if isinstance(current, BaseException):
            stack += [getattr(current, "cause", None), getattr(current, "controller_failure", None), current.__cause__, current.__context__]
            stack += list((getattr(current, "worker_failures", None) or {}).values())
    return None


def placement(device: Any = None) -> dict[str, Any]:
    """Where the calling worker, actor or task runs, read from inside it: its node id,
    the resources Ray assigned to it (``{"CPU": 1.0, "GPU": 0.5}``), host, pid and the
    torch device it computes on. Outside Ray: node ``None``, no resources (Ray is
    asked only in a process that already imported it)."""
    record: dict[str, Any] = {"node_id": None, "resources": {}, "host": socket.gethostname(), "pid": os.getpid()}
    ray = sys.modules.get("ray")
    if ray is not None and ray.is_initialized():
        context = ray.get_runtime_context()
        record["node_id"] = context.get_node_id()
        if context.worker.mode == ray.WORKER_MODE:  # a driver has no assigned resources
            record["resources"] = {name: float(amount) for name, amount in sorted(context.get_assigned_resources().items())}
    record["device"] = None if device is None else str(device)
    return record


def check_fits(field: str, cpus: float, gpus: float, what: str) -> None:
    """Raise :class:`~umvs.errors.ConfigError` naming ``field`` when no node of the
    connected cluster has ``cpus`` CPUs and ``gpus`` GPUs in all (a request Ray would
    wait for forever); a fit on some node is left to Ray's scheduler."""
    import ray

    nodes = [node.get("Resources", {}) for node in ray.nodes() if node.get("Alive")]
    if any(float(r.get("CPU", 0.0)) >= cpus and float(r.get("GPU", 0.0)) >= gpus for r in nodes):
        return
    have = "; ".join(f"{r.get('CPU', 0.0):g} CPU + {r.get('GPU', 0.0):g} GPU" for r in nodes) or "no live nodes"
    raise ConfigError(field, f"what one node of the cluster has ({have})", f"{cpus:g} CPU + {gpus:g} GPU per worker of {what}")


def foreign_env_removed(env: dict[str, str]) -> dict[str, str]:
    """``env`` without the variables that point Ray at another cluster or token."""
    return {name: value for name, value in env.items() if name not in _FOREIGN_ENV}


@contextlib.contextmanager
def _environment(values: dict[str, str]) -> Iterator[None]:
    saved = {name: os.environ.get(name) for name in (*_FOREIGN_ENV, *values)}
    for name in _FOREIGN_ENV:
        os.environ.pop(name, None)
    os.environ.update(values)
    try:
        yield
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value
