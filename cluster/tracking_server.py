"""An MLflow tracking server for a cluster (:class:`TrackingServer`): one ``mlflow
server`` process of this environment on the head, its backend store a SQLite database
on the head's own disk (``<root>/mlflow.db``; SQLite on NFS breaks under many writers),
its artifacts under an artifact root (the cluster's shared storage, or an object-store
URI), which the server proxies, so a client needs nothing but the server's URI.

:class:`cluster.local.LocalCluster` starts one with ``tracking_server=True`` and puts its
URI into every node's environment as ``MLFLOW_TRACKING_URI``; the launcher and KubeRay
manifests start one with this module's command line:

    python -m cluster.tracking_server start --root DIR [--artifact-root PATH_OR_URI] [--host H] [--port P]
    python -m cluster.tracking_server status --root DIR
    python -m cluster.tracking_server stop --root DIR
    python -m cluster.tracking_server uri --host H --port P

``start`` prints the server's URI (alone, for ``$(...)``) once it answers and leaves it
running; ``stop`` ends exactly that server's processes, found again through
``<root>/tracking_server.json``. ``uri`` prints the URI clients on other machines use.
Exit status: 0 done (``status``: it answers), 1 ``status`` found none, 2 an error (one
line on stderr).

The server binds 127.0.0.1 unless another host is given. It has no authentication: on
a real cluster bind it to the head's private address, inside the cluster's network.
MLflow's job runner (the huey consumers of its GenAI evaluation jobs) is switched off:
nine processes this project never uses.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any, Callable

from cluster.processes import address_family, port_free, signal_all, wait_gone
from umvs.errors import ConfigError, MissingFileError, UMVSError

#: The backend store, the server's log and its record, under ``root``.
DB_NAME = "mlflow.db"
LOG_NAME = "mlflow-server.log"
RECORD_NAME = "tracking_server.json"
#: Artifacts without an artifact root: ``<root>/artifacts``.
ARTIFACTS_NAME = "artifacts"
#: MLflow imports itself twice at start (its CLI, then the uvicorn worker): 10-80 s on a
#: busy 2-core machine.
START_TIMEOUT_S = 180.0
#: SIGTERM-to-SIGKILL grace: uvicorn finishes its open requests first.
STOP_GRACE_S = 10.0
#: Answer limit of one health probe.
PROBE_TIMEOUT_S = 2.0
#: Request handlers: one serves a training's logging (a call per step).
DEFAULT_WORKERS = 1
#: Environment of the server beyond this process's own (no job runner, no usage
#: telemetry: see :data:`cluster.local.NODE_MLFLOW_ENV`).
SERVER_ENV = {"MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false", "MLFLOW_DISABLE_TELEMETRY": "true", "PYTHONUNBUFFERED": "1"}
#: Hosts that bind every interface; clients on this machine reach those at 127.0.0.1.
_WILDCARD_HOSTS = ("0.0.0.0", "::", "")


class StartError(UMVSError, RuntimeError):
    """A process of the dev cluster did not start.

    Args:
        what: what failed, in words.
        log: its log file.
        tail: the end of that log.
    """

    def __init__(self, what: str, log: str | os.PathLike | None = None, tail: str = ""):
        self.what = what
        self.log = None if log is None else str(log)
        self.tail = tail
        message = what if log is None else f"{what} (log: {log})"
        if tail:
            message += "\n" + tail
        super().__init__(message)

    def __reduce__(self):
        return (type(self), (self.what, self.log, self.tail))


class TrackingServerError(StartError):
    """The tracking server did not start, or a record does not describe one."""


class TrackingServer:
    """An ``mlflow server`` process with its store under ``root``.

    Args:
        root: folder of the SQLite store, the log and the record (on the head's disk).
        artifact_root: where the server keeps artifacts, a folder or an object-store URI
            (``s3://…``); ``None``: ``<root>/artifacts``.
        host: the interface to bind; ``127.0.0.1`` unless asked otherwise.
        port: ``None``: a free port.
        workers: the server's request handlers.
        allowed_hosts: ``Host`` headers the server accepts (``--allowed-hosts``);
            ``None``: MLflow's default, localhost and private addresses.
        start_timeout_s: limit for the server to answer.

    Example (needs a few seconds, so not run as a doctest)::

        with TrackingServer("outputs/tracking", "outputs/cluster/shared/mlartifacts") as server:
            print(server.uri)
    """

    def __init__(
        self,
        root: str | os.PathLike,
        artifact_root: str | os.PathLike | None = None,
        *,
        host: str = "127.0.0.1",
        port: int | None = None,
        workers: int = DEFAULT_WORKERS,
        allowed_hosts: list[str] | None = None,
        start_timeout_s: float = START_TIMEOUT_S,
    ):
        self.root = Path(root).resolve()
        self.artifact_root = _artifact_location(self.root / ARTIFACTS_NAME if artifact_root is None else artifact_root)
        self.host = host
        self.port = port
        self.workers = int(workers)
        self.allowed_hosts = list(allowed_hosts) if allowed_hosts else None
        self.start_timeout_s = float(start_timeout_s)
        self.pid: int | None = None
        self._proc: subprocess.Popen | None = None
        if port is not None and not (isinstance(port, int) and 0 < port < 65536):
            raise ConfigError("tracking_server.port", "a port number (1-65535), or none for any free port", port)
        if self.workers < 1:
            raise ConfigError("tracking_server.workers", "at least 1 request handler", workers)

    # -- where it is -------------------------------------------------------------------

    @property
    def db_path(self) -> Path:
        return self.root / DB_NAME

    @property
    def backend_uri(self) -> str:
        return f"sqlite:///{self.db_path}"

    @property
    def log_path(self) -> Path:
        return self.root / LOG_NAME

    @property
    def record_path(self) -> Path:
        return self.root / RECORD_NAME

    @property
    def uri(self) -> str:
        """The tracking URI (``MLFLOW_TRACKING_URI``) for clients on this machine."""
        if self.port is None:
            raise TrackingServerError(f"the tracking server under {self.root} has no port yet: start it first")
        return server_uri("127.0.0.1" if self.host in _WILDCARD_HOSTS else self.host, self.port)

    # -- life cycle --------------------------------------------------------------------

    def start(self, wait: bool = True) -> "TrackingServer":
        """Start the server; with ``wait``, return once it answers (:meth:`wait_ready`).

        Raises:
            TrackingServerError: a server recorded under ``root`` still runs, or this one
                exited or did not answer in time (then it is stopped).
            ConfigError: the requested port is taken.
        """
        self._refuse_running_record()
        self.port = self._pick_port()
        self.root.mkdir(parents=True, exist_ok=True)
        if "://" not in self.artifact_root:
            Path(self.artifact_root).mkdir(parents=True, exist_ok=True)
        from umvs.train.tracking import create_sqlite_store

        # The migrated empty store from the cache, instead of MLflow's migrations at start.
        create_sqlite_store(self.db_path, default_artifacts="mlflow-artifacts:/0")
        command = [sys.executable, "-m", "mlflow", "server", "--backend-store-uri", self.backend_uri]
        command += ["--artifacts-destination", self.artifact_root, "--host", self.host, "--port", str(self.port)]
        command += ["--workers", str(self.workers)]
        if self.allowed_hosts:
            command += ["--allowed-hosts", ",".join(self.allowed_hosts)]
        env = {**os.environ, **SERVER_ENV}
        env.pop("MLFLOW_TRACKING_URI", None)  # the server's store is the one named above
        with open(self.log_path, "ab") as log:
            log.write(f"\n--- {time.strftime('%Y-%m-%dT%H:%M:%S')} {' '.join(command)}\n".encode())
            log.flush()
            self._proc = subprocess.Popen(
                command,
                stdout=log,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                env=env,
                cwd=self.root,
                start_new_session=True,  # its session: how stop() finds the processes it starts
            )
        self.pid = self._proc.pid
        self._write_record()
        if wait:
            self.wait_ready()
        return self

    def wait_ready(self) -> None:
        """Return once the server answers; stop it and raise
        :class:`TrackingServerError` (naming its log) where it exits first or does not
        answer within ``start_timeout_s``."""
        deadline = time.monotonic() + self.start_timeout_s
        while not self.answers():
            code = self._proc.poll() if self._proc is not None else None
            if code is not None or (self._proc is None and not self.processes()):
                self.stop()
                status = f"exited with status {code}" if code is not None else "is gone"
                raise TrackingServerError(f"`mlflow server` {status} before it answered at {self.uri}", self.log_path, self._log_tail())
            if time.monotonic() > deadline:
                self.stop()
                raise TrackingServerError(
                    f"`mlflow server` did not answer at {self.uri} within {self.start_timeout_s:g} s", self.log_path, self._log_tail()
                )
            time.sleep(0.25)

    def answers(self, timeout_s: float = PROBE_TIMEOUT_S) -> bool:
        """Whether the server answers its health check now."""
        if self.port is None:
            return False
        opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))
        try:
            with opener.open(f"{self.uri}/health", timeout=timeout_s) as answer:
                return answer.status == 200
        except (urllib.error.URLError, OSError, ValueError):
            return False

    def processes(self) -> list:
        """This server's live processes (``psutil.Process``): the ``mlflow server``
        process and what it started, found by its session (which it leads) and checked
        to serve this root's store, so a reused pid never matches."""
        import psutil

        if self.pid is None:
            return []
        found = []
        for proc in psutil.process_iter(["cmdline", "status"]):
            try:
                if proc.info["status"] == psutil.STATUS_ZOMBIE or os.getsid(proc.pid) != self.pid:
                    continue
                found.append(proc)
            except (psutil.Error, OSError):
                continue
        return found if any(self._serves_our_store(proc) for proc in found) else []

    def stop(self, grace_s: float = STOP_GRACE_S) -> int:
        """End this server's processes (only those) and remove its record.

        Returns:
            How many processes were ended (0 when none ran).
        """
        procs = self.processes()
        leaders = [proc for proc in procs if proc.pid == self.pid]
        # SIGTERM to `mlflow server` first: it passes it on to uvicorn, which finishes
        # its open requests; then to what is left, then SIGKILL.
        for group, share in ((leaders, 0.7), (procs, 0.3)):
            signal_all(group, signal.SIGTERM)
            wait_gone(group, grace_s * share)
        left = wait_gone(procs, 0.0)
        signal_all(left, signal.SIGKILL)
        wait_gone(left, 2.0)
        if self._proc is not None:
            try:
                self._proc.wait(timeout=2.0)  # reap it: no zombie of ours stays behind
            except subprocess.TimeoutExpired:
                pass
        self._remove_record()
        return len(procs)

    def __enter__(self) -> "TrackingServer":
        return self.start()

    def __exit__(self, *exc_info) -> None:
        self.stop()

    # -- the record --------------------------------------------------------------------

    def record(self) -> dict:
        """What :meth:`from_record` needs to find this server again."""
        return {
            "uri": self.uri if self.port is not None else None,
            "pid": self.pid,
            "root": str(self.root),
            "artifact_root": self.artifact_root,
            "host": self.host,
            "port": self.port,
            "workers": self.workers,
            "allowed_hosts": self.allowed_hosts,
            "log": str(self.log_path),
        }

    @classmethod
    def from_record(cls, record: dict, source: str = "tracking server record") -> "TrackingServer":
        """The server a :meth:`record` describes (raise :class:`ConfigError` naming
        ``source`` where it is not one)."""
        try:
            server = cls(
                record["root"],
                record["artifact_root"],
                host=record["host"],
                port=None if record["port"] is None else int(record["port"]),
                workers=int(record.get("workers", DEFAULT_WORKERS)),
                allowed_hosts=record.get("allowed_hosts"),
            )
            server.pid = None if record["pid"] is None else int(record["pid"])
        except (KeyError, TypeError, ValueError) as exc:
            raise ConfigError(f"tracking_server: {exc}", "a record written by cluster.tracking_server", source=source) from None
        return server

    @classmethod
    def load(cls, root: str | os.PathLike) -> "TrackingServer":
        """The server started under ``root`` (:data:`RECORD_NAME`).

        Raises:
            MissingFileError: none was started there.
        """
        path = Path(root).resolve() / RECORD_NAME
        if not path.is_file():
            raise MissingFileError(path, "the record of a tracking server started with `python -m cluster.tracking_server start`")
        try:
            record = json.loads(path.read_text())
        except ValueError as exc:
            raise ConfigError(f"{RECORD_NAME}: {exc}", "a record written by cluster.tracking_server", source=str(path)) from None
        return cls.from_record(record, source=str(path))

    def _write_record(self) -> None:
        from umvs.io.atomic import atomic_write_text

        atomic_write_text(self.record_path, json.dumps(self.record(), indent=2, sort_keys=True) + "\n")

    def _remove_record(self) -> None:
        """Remove the record where it describes this server (never another's)."""
        try:
            recorded = json.loads(self.record_path.read_text()).get("pid")
        except (OSError, ValueError, AttributeError):
            return
        if self.pid is not None and recorded == self.pid:
            self.record_path.unlink(missing_ok=True)

    def _refuse_running_record(self) -> None:
        refuse_running_record(
            self.record_path,
            lambda: TrackingServer.load(self.root),
            lambda previous: TrackingServerError(
                f"{self.record_path}: a tracking server on this store still runs at {previous.uri}; "
                f"run `python -m cluster.tracking_server stop --root {self.root}` first"
            ),
        )

    # -- helpers -----------------------------------------------------------------------

    def _pick_port(self) -> int:
        bind_host = "127.0.0.1" if self.host in _WILDCARD_HOSTS else self.host
        if self.port is not None:
            if not port_free(bind_host, self.port):
                raise ConfigError(
                    "tracking_server.port", f"a free port on {bind_host} (or none, for any free port)", f"{self.port}, which is in use"
                )
            return self.port
        with socket.socket(address_family(bind_host), socket.SOCK_STREAM) as sock:
            sock.bind((bind_host, 0))
            return sock.getsockname()[1]

    def _serves_our_store(self, proc) -> bool:
        """Whether ``proc`` names this root's store: on its command line (the ``mlflow
        server`` process) or in its environment (the uvicorn worker MLflow starts)."""
        try:
            if self.backend_uri in " ".join(proc.cmdline()):
                return True
            return self.backend_uri in proc.environ().values()
        except Exception:  # gone, or not ours to read
            return False

    def _log_tail(self, lines: int = 25) -> str:
        try:
            text = self.log_path.read_text(errors="replace")
        except OSError:
            return ""
        return "\n".join(text.strip().splitlines()[-lines:])


def server_uri(host: str, port: int) -> str:
    """``http://HOST:PORT``, the tracking URI of a server at ``host`` (brackets for
    an IPv6 address).

    Example:
        >>> server_uri("10.0.0.5", 5000)
        'http://10.0.0.5:5000'
        >>> server_uri("::1", 5000)
        'http://[::1]:5000'
    """
    return f"http://[{host}]:{port}" if ":" in host else f"http://{host}:{port}"


def _artifact_location(value: str | os.PathLike) -> str:
    text = str(value)
    return text if "://" in text else str(Path(text).expanduser().resolve())


# -- the command line --------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m cluster.tracking_server", description="The cluster's MLflow tracking server.")
    actions = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    start = actions.add_parser("start", help="start `mlflow server`, wait until it answers, print its URI")
    start.add_argument(
        "--artifact-root",
        default=None,
        help="where the server keeps artifacts: a folder (the shared storage) or s3://… (default: <root>/artifacts)",
    )
    start.add_argument("--host", default="127.0.0.1", help="interface to bind (default: %(default)s)")
    start.add_argument("--port", type=int, default=0, help="port; 0: any free port (default)")
    start.add_argument(
        "--allowed-hosts", default=None, help="comma-separated Host headers to accept (default: MLflow's, localhost and private IPs)"
    )
    start.add_argument("--timeout", type=float, default=START_TIMEOUT_S, help="seconds to wait for it to answer (default: %(default)s)")
    status = actions.add_parser("status", help="whether the server started under --root answers")
    stop = actions.add_parser("stop", help="stop the server started under --root (only its processes)")
    for sub in (start, status, stop):
        sub.add_argument("--root", required=True, help="folder of the server's SQLite store, log and record (the head's own disk)")
    uri = actions.add_parser("uri", help="print the tracking URI of a server at HOST:PORT")
    uri.add_argument("--host", required=True, help="the server's address as clients reach it")
    uri.add_argument("--port", type=int, required=True, help="the server's port")
    args = parser.parse_args(argv)
    try:
        return _run(args)
    except UMVSError as exc:
        print(f"tracking_server {args.action}: error: {exc}", file=sys.stderr)
        return 2


def _run(args: argparse.Namespace) -> int:
    if args.action == "uri":
        print(server_uri(args.host, args.port))
        return 0
    if args.action == "start":
        allowed = [h.strip() for h in args.allowed_hosts.split(",") if h.strip()] if args.allowed_hosts else None
        server = TrackingServer(
            args.root, args.artifact_root, host=args.host, port=args.port or None, allowed_hosts=allowed, start_timeout_s=args.timeout
        ).start()
        print(server.uri)
        return 0
    try:
        server = TrackingServer.load(args.root)
    except MissingFileError:
        if args.action == "stop":
            print(f"no tracking server recorded under {Path(args.root).resolve()}")
            return 0
        print(f"no tracking server recorded under {Path(args.root).resolve()}")
        return 1
    if args.action == "stop":
        print(f"stopped {server.stop()} processes of the tracking server under {server.root}")
        return 0
    up = server.answers()
    print(f"{server.uri} {'answers' if up else 'does not answer'} (log: {server.log_path})")
    return 0 if up else 1


def refuse_running_record(
    record_path: Path,
    load: Callable[[], Any],
    running_error: Callable[[Any], Exception],
    clean_stale: Callable[[Any], Any] | None = None,
) -> None:
    """Before a start: raise ``running_error(previous)`` when what the record at
    ``record_path`` describes (``load()``) still has live processes; else remove the
    stale record (``clean_stale(previous)`` where given: it removes the record too)."""
    if not record_path.is_file():
        return
    try:
        previous = load()
    except UMVSError:
        record_path.unlink(missing_ok=True)
        return
    if previous.processes():
        raise running_error(previous)
    if clean_stale is not None:
        clean_stale(previous)
    record_path.unlink(missing_ok=True)


if __name__ == "__main__":
    sys.exit(main())
