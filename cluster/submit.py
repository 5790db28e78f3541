"""Submit a job to a Ray cluster through the Jobs API and follow its logs.

    python -m cluster.submit --address http://127.0.0.1:8265 -- python -m jobs.pipeline --config mvsnet_dtu

The working folder is uploaded honouring ``.gitignore`` and ``.rayignore`` (Ray's limit:
512 MiB). Logs are followed by polling ``get_job_logs``, one plain HTTP request at a time
(no websocket), so it works behind a proxy and an interrupted follow resumes by job id.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import shlex
import sys
import time
from pathlib import Path
from typing import IO, Sequence

from cluster.address import DEFAULT_TIMEOUT_S, ClusterAuthError, ClusterUnreachableError, auth_headers, check_address, resolve_token
from umvs.errors import ConfigError, MissingFileError, UMVSError

logger = logging.getLogger(__name__)

#: Log lines kept in the result and in errors: enough to see a traceback's end.
LOG_TAIL_LINES = 30
#: Log polling interval: fast at first (short jobs), slower for long ones.
POLL_MIN_S = 0.25
POLL_MAX_S = 2.0
#: Statuses after which a job never changes again.
TERMINAL = ("SUCCEEDED", "FAILED", "STOPPED")
#: Environment variables by which Ray's client would override the given address.
_ADDRESS_OVERRIDES = ("RAY_API_SERVER_ADDRESS", "RAY_ADDRESS")


class JobSubmissionError(UMVSError, RuntimeError):
    """The Jobs API refused or failed a request (submit, status, logs)."""


class JobFailedError(JobSubmissionError):
    """A submitted job ended in FAILED or STOPPED; carries the log's last lines."""

    def __init__(self, job_id: str, status: str, message: str, logs_tail: str):
        self.job_id = job_id
        self.status = status
        self.message = message
        self.logs_tail = logs_tail
        text = f"job {job_id} ended {status}"
        if message:
            text += f": {message}"
        if logs_tail:
            text += f"\n--- last lines of its log ---\n{logs_tail}"
        super().__init__(text)

    def __reduce__(self):
        return (type(self), (self.job_id, self.status, self.message, self.logs_tail))


class JobTimeoutError(JobFailedError):
    """A followed job outlived ``timeout_s``; it was asked to stop."""


def submit(
    address: str | None,
    entrypoint: str | Sequence[str],
    working_dir: str | os.PathLike | None = ".",
    runtime_env: dict | None = None,
    follow: bool = True,
    timeout_s: float | None = None,
    job_id: str | None = None,
    *,
    token: str | None = None,
    token_file: str | os.PathLike | None = None,
    connect_timeout_s: float = DEFAULT_TIMEOUT_S,
    entrypoint_num_cpus: float | None = None,
    entrypoint_num_gpus: float | None = None,
    entrypoint_resources: dict[str, float] | None = None,
    out: IO[str] | None = None,
) -> dict:
    """Submit ``entrypoint`` as a Ray job at ``address``; with ``follow``, print its log
    as it grows and wait for its end.

    Args:
        entrypoint: a shell command string, or a list of arguments (quoted here).
        working_dir: uploaded as the job's working folder; ``None``: nothing uploaded.
        runtime_env: more of Ray's runtime environment; its ``working_dir`` wins.
        timeout_s: with ``follow``, stop the job and raise after this many seconds.
        job_id: must be new on the cluster.
        entrypoint_num_cpus, entrypoint_num_gpus, entrypoint_resources: what the
            driver itself reserves (default: nothing, so it runs anywhere).

    Returns:
        ``{"job_id", "status", "message", "logs_tail", "address"}``.

    Raises:
        ConfigError: empty entrypoint, bad working folder or runtime environment.
        ClusterUnreachableError, ClusterAuthError: see :mod:`cluster.address`.
        JobSubmissionError: the Jobs API failed a request.
        JobFailedError, JobTimeoutError: the followed job failed, or outlived ``timeout_s``.
    """
    command = _entrypoint_text(entrypoint)
    env = _runtime_env(runtime_env, working_dir)
    if timeout_s is not None and timeout_s <= 0:
        raise ConfigError("timeout_s", "a positive number of seconds or None", timeout_s)
    secret = resolve_token(token, token_file)
    url = check_address(address, timeout_s=connect_timeout_s, token=secret)["url"]
    client = _client(url, secret)
    options = {
        "entrypoint_num_cpus": entrypoint_num_cpus,
        "entrypoint_num_gpus": entrypoint_num_gpus,
        "entrypoint_resources": entrypoint_resources,
    }
    with _client_errors(url):
        submission_id = client.submit_job(
            entrypoint=command,
            runtime_env=env,
            submission_id=job_id,
            metadata={"submitted_by": "umvs"},
            **{k: v for k, v in options.items() if v is not None},
        )
    logger.info("submitted job %s to %s", submission_id, url)
    if not follow:
        with _client_errors(url):
            status = str(client.get_job_status(submission_id))
        return {"job_id": submission_id, "status": status, "message": "", "logs_tail": "", "address": url}
    return follow_job(client, submission_id, url, timeout_s=timeout_s, out=out)


def follow_job(client, job_id: str, url: str, *, timeout_s: float | None = None, out: IO[str] | None = None) -> dict:
    """Print the job's log as it grows until it ends; return as :func:`submit` does.

    Raises :class:`JobTimeoutError` (after stopping the job) past ``timeout_s``.
    """
    out = sys.stdout if out is None else out
    deadline = None if timeout_s is None else time.monotonic() + timeout_s
    printed, pause = 0, POLL_MIN_S
    try:
        while True:
            with _client_errors(url):
                status = str(client.get_job_status(job_id))  # status first: logs read after it are complete
                logs = client.get_job_logs(job_id)
            if len(logs) > printed:
                out.write(logs[printed:])
                out.flush()
                printed, pause = len(logs), POLL_MIN_S
            if status in TERMINAL:
                break
            if deadline is not None and time.monotonic() > deadline:
                with _client_errors(url):
                    client.stop_job(job_id)
                raise JobTimeoutError(job_id, "STOPPED", f"stopped after the follow limit of {timeout_s:g} s", _tail(logs))
            time.sleep(pause)
            pause = min(POLL_MAX_S, pause * 1.5)
    except KeyboardInterrupt:
        print(f"\nstopped following; job {job_id} keeps running on {url} (ray job stop {job_id})", file=sys.stderr)
        raise
    with _client_errors(url):
        message = client.get_job_info(job_id).message or ""
    result = {"job_id": job_id, "status": status, "message": message, "logs_tail": _tail(logs), "address": url}
    if status != "SUCCEEDED":
        raise JobFailedError(job_id, status, message, result["logs_tail"])
    return result


def _client(url: str, token: str | None):
    """A ``JobSubmissionClient`` of exactly ``url`` sending ``token``."""
    try:
        from ray.job_submission import JobSubmissionClient
    except ImportError as exc:  # pragma: no cover - ray is a dependency of the project
        raise JobSubmissionError(f"the Ray Jobs SDK cannot be imported: {exc}") from None
    with _client_errors(url), _without_address_overrides():
        return JobSubmissionClient(url, headers=auth_headers(token))


@contextlib.contextmanager
def _without_address_overrides():
    """Ray's client takes RAY_API_SERVER_ADDRESS / RAY_ADDRESS over the address it is
    given (a job's own driver has RAY_ADDRESS set): hide them while it is made."""
    saved = {name: os.environ.pop(name) for name in _ADDRESS_OVERRIDES if name in os.environ}
    try:
        yield
    finally:
        os.environ.update(saved)


@contextlib.contextmanager
def _client_errors(url: str):
    """Turn the Ray client's errors into the project's, naming the address."""
    from ray.exceptions import AuthenticationError

    try:
        yield
    except UMVSError:
        raise
    except AuthenticationError as exc:
        raise ClusterAuthError(url, str(exc).strip()) from None
    except ConnectionError as exc:
        raise ClusterUnreachableError(url, "a Ray Jobs API", str(exc)) from None
    except (RuntimeError, ValueError, TypeError) as exc:
        raise JobSubmissionError(f"{url}: the Jobs API request failed: {exc}") from None
    except Exception as exc:  # requests' own errors (timeouts, protocol errors)
        if type(exc).__module__.startswith(("requests", "urllib3")):
            raise ClusterUnreachableError(url, "a Ray Jobs API", f"{type(exc).__name__}: {exc}") from None
        raise


def _entrypoint_text(entrypoint: str | Sequence[str]) -> str:
    command = entrypoint if isinstance(entrypoint, str) else shlex.join(str(part) for part in entrypoint)
    if not command.strip():
        raise ConfigError("entrypoint", "a command to run, e.g. python -m jobs.pipeline --config tiny_cpu", repr(entrypoint))
    return command


def _runtime_env(runtime_env: dict | None, working_dir: str | os.PathLike | None) -> dict:
    if runtime_env is not None and not isinstance(runtime_env, dict):
        raise ConfigError("runtime_env", "a dict of Ray runtime-environment fields", type(runtime_env).__name__)
    env = dict(runtime_env or {})
    folder = env.get("working_dir", working_dir)
    if folder is None:
        env.pop("working_dir", None)
        return env
    if isinstance(folder, (str, os.PathLike)) and "://" not in str(folder):
        path = Path(folder).expanduser().resolve()
        if not path.is_dir():
            raise MissingFileError(path, "the job's working folder (an existing directory)")
        folder = str(path)
    env["working_dir"] = folder
    return env


def _tail(text: str, lines: int = LOG_TAIL_LINES) -> str:
    return "\n".join(text.rstrip().splitlines()[-lines:])


# -- command line ------------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the options of ``umvs submit`` to ``parser``; run them with
    :func:`run_from_args`. The command comes after ``--``."""
    parser.add_argument("--address", default=None, help="the cluster's Jobs API, e.g. http://127.0.0.1:8265 (default: that)")
    parser.add_argument("--working-dir", default=".", help="folder uploaded as the job's working folder (default: %(default)s)")
    parser.add_argument("--no-working-dir", action="store_true", help="upload nothing (the code is on the nodes already)")
    parser.add_argument("--runtime-env-json", default=None, help='more runtime environment as JSON, e.g. \'{"env_vars": {"X": "1"}}\'')
    parser.add_argument("--job-id", default=None, help="submission id (default: Ray picks one)")
    parser.add_argument("--no-follow", action="store_true", help="return after submitting; do not follow the log")
    parser.add_argument("--timeout", type=float, default=None, help="stop the followed job after this many seconds")
    parser.add_argument(
        "--token-file", default=None, help="the cluster's auth token file (default: RAY_AUTH_TOKEN(_PATH), ~/.ray/auth_token)"
    )
    parser.add_argument("--entrypoint-num-cpus", type=float, default=None, help="CPUs the driver reserves on the cluster")
    parser.add_argument("--entrypoint-num-gpus", type=float, default=None, help="GPUs the driver reserves on the cluster")
    parser.add_argument("--json", action="store_true", help="print the result as one JSON line at the end")
    parser.add_argument("entrypoint", nargs="+", metavar="-- COMMAND", help="the job's command, after --")
    return parser


def run_from_args(args: argparse.Namespace) -> int:
    """Submit from parsed arguments; return 0 when the job succeeded (or was submitted,
    with ``--no-follow``), 1 when it failed. Other errors are :class:`UMVSError`."""
    runtime_env = None
    if args.runtime_env_json:
        try:
            runtime_env = json.loads(args.runtime_env_json)
        except ValueError:
            raise ConfigError("--runtime-env-json", "a JSON object", args.runtime_env_json) from None
    entrypoint = args.entrypoint[0] if len(args.entrypoint) == 1 else args.entrypoint
    try:
        result = submit(
            args.address,
            entrypoint,
            working_dir=None if args.no_working_dir else args.working_dir,
            runtime_env=runtime_env,
            follow=not args.no_follow,
            timeout_s=args.timeout,
            job_id=args.job_id,
            token_file=args.token_file,
            entrypoint_num_cpus=args.entrypoint_num_cpus,
            entrypoint_num_gpus=args.entrypoint_num_gpus,
        )
    except JobFailedError as exc:
        print(f"job {exc.job_id} ended {exc.status}" + (f": {exc.message}" if exc.message else ""), file=sys.stderr)
        if args.json:
            print(json.dumps({"job_id": exc.job_id, "status": exc.status, "message": exc.message}))
        return 1
    if args.json:
        print(json.dumps({k: result[k] for k in ("job_id", "status", "message", "address")}))
    else:
        print(f"job {result['job_id']}: {result['status']}", file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = add_arguments(
        argparse.ArgumentParser(prog="python -m cluster.submit", description="Submit a job to a Ray cluster and follow its log.")
    )
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        return run_from_args(args)
    except UMVSError as exc:
        print(f"submit: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
