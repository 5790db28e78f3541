"""The command line of the local cluster (:mod:`cluster.local`), as ``umvs cluster`` and
as ``python -m cluster.local``:

    python -m cluster.local up     [--root outputs/cluster] [--dashboard-port 8265] [--no-tracking-server]
    python -m cluster.local status [--root outputs/cluster] [--json]
    python -m cluster.local down   [--root outputs/cluster]

``up`` starts a :class:`~cluster.local.LocalCluster` under ``--root``, with its MLflow
tracking server unless ``--no-tracking-server`` (every job on the cluster logs there
through ``MLFLOW_TRACKING_URI``), and prints where they listen; ``status`` and ``down``
find that cluster again through the record ``up`` left in ``<root>/cluster.json``, so
they work from another shell.

Exit status of :func:`main`: 0 done (``status``: a cluster runs); 1 ``status`` found
none running; 2 an error: argparse's usage message for arguments it rejects, else
``cluster ACTION: error: …`` on stderr, one line (a failed start adds the tail of its
log), no traceback. ``down`` with nothing to stop is not an error. ``umvs cluster``
runs :func:`run_from_args` and reports errors with its own prefix.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from cluster.local import BUILTIN_RESOURCES, DEFAULT_WORKER_RESOURCES, LocalCluster
from umvs.errors import ConfigError, MissingFileError, UMVSError

#: Default ``--root`` (under the git-ignored outputs/).
DEFAULT_ROOT = "outputs/cluster"


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the ``up`` / ``down`` / ``status`` sub-commands to ``parser`` (for
    ``umvs cluster``); run the parsed arguments with :func:`run_from_args`."""
    actions = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    up = actions.add_parser("up", help="start a head and a worker node on this machine")
    up.add_argument("--dashboard-port", type=int, default=8265, help="Jobs API port; 0: any free port (default: %(default)s)")
    up.add_argument("--head-port", type=int, default=0, help="GCS port; 0: any free port (default)")
    up.add_argument("--num-cpus-head", type=float, default=1.0, help="CPUs the head node offers (default: %(default)s)")
    up.add_argument("--num-cpus-worker", type=float, default=1.0, help="CPUs the worker node offers (default: %(default)s)")
    up.add_argument(
        "--worker-resources",
        default=json.dumps(DEFAULT_WORKER_RESOURCES),
        help="custom resources of the worker node, as JSON (default: %(default)s)",
    )
    up.add_argument("--token-file", default=None, help="the cluster's auth token file (default: <root>/auth_token, created)")
    up.add_argument("--no-dashboard", action="store_true", help="start without the dashboard (no Jobs API)")
    up.add_argument(
        "--no-tracking-server",
        action="store_true",
        help="start without the MLflow tracking server (jobs then log to their own SQLite store under `out`)",
    )
    status = actions.add_parser("status", help="show the recorded cluster and its alive nodes")
    down = actions.add_parser("down", help="stop the recorded cluster (only its processes)")
    for sub in (up, status, down):
        sub.add_argument("--root", default=DEFAULT_ROOT, help="folder of the cluster's record, logs and token (default: %(default)s)")
        sub.add_argument("--json", action="store_true", help="print JSON")
    return parser


def run_from_args(args: argparse.Namespace) -> int:
    """Run ``up``, ``status`` or ``down`` from parsed arguments; return the exit status
    (``status``: 0 running, 1 not running). Errors are :class:`UMVSError`."""
    if args.action == "up":
        return _up(args)
    if args.action == "status":
        return _status(args)
    return _down(args)


def _up(args: argparse.Namespace) -> int:
    try:
        resources = json.loads(args.worker_resources)
    except ValueError:
        raise ConfigError("--worker-resources", 'a JSON object such as {"node_b": 1}', args.worker_resources) from None
    if not isinstance(resources, dict):
        raise ConfigError("--worker-resources", 'a JSON object such as {"node_b": 1}', args.worker_resources)
    cluster = LocalCluster(
        args.root,
        head_port=args.head_port or None,
        dashboard_port=args.dashboard_port or None,
        num_cpus_head=args.num_cpus_head,
        num_cpus_worker=args.num_cpus_worker,
        worker_resources=resources,
        token_file=args.token_file,
        include_dashboard=False if args.no_dashboard else None,
        tracking_server=not args.no_tracking_server,
    ).start()
    _print_status(cluster.status(probe=False), args.json)
    return 0


def _status(args: argparse.Namespace) -> int:
    try:
        cluster = LocalCluster.load(args.root)
    except MissingFileError:
        _print_status({"running": False, "root_dir": str(Path(args.root).resolve())}, args.json)
        return 1
    info = cluster.status(probe=True)
    _print_status(info, args.json)
    return 0 if info["running"] else 1


def _down(args: argparse.Namespace) -> int:
    try:
        cluster = LocalCluster.load(args.root)
    except MissingFileError:
        ended = 0
    else:
        ended = cluster.stop()
    print(json.dumps({"stopped": ended}) if args.json else f"stopped {ended} processes of the cluster under {Path(args.root).resolve()}")
    return 0


def _print_status(info: dict, as_json: bool) -> None:
    """Print :meth:`LocalCluster.status` as JSON or as lines for a person."""
    if as_json:
        print(json.dumps(info, indent=2, sort_keys=True))
        return
    if not info["running"]:
        print(f"no cluster runs from {info['root_dir']}")
        return
    print(f"cluster address : {info['address']}   (ray.init(address=...), ray start --address ...)")
    if info["dashboard_url"]:
        print(f"jobs API        : {info['dashboard_url']}   (umvs submit --address ...)")
    else:
        print("jobs API        : none (install ray[default] for the dashboard and `umvs submit`)")
    if info.get("tracking_uri"):
        answers = "   NOT ANSWERING" if info.get("tracking_answers") is False else ""
        print(f"tracking URI    : {info['tracking_uri']}   (MLFLOW_TRACKING_URI of every job on the cluster; the MLflow UI){answers}")
    else:
        print("tracking URI    : none (each job logs to the SQLite store under its `out`)")
    print(f"auth token file : {info['token_file']}   (export RAY_AUTH_TOKEN_PATH=... for the ray CLI)")
    print(f"shared storage  : {info['shared_storage']}")
    print(f"processes       : {info['processes']}")
    for node in info.get("nodes", []):
        role = "head  " if node["is_head"] else "worker"
        custom = {k: v for k, v in node["resources"].items() if k not in BUILTIN_RESOURCES and not k.startswith("node:")}
        print(
            f"  {role} {node['node_id'][:12]}  CPU={node['resources'].get('CPU', 0):g}  "
            f"GPU={node['resources'].get('GPU', 0):g}  {custom or ''}"
        )


def main(argv: list[str] | None = None) -> int:
    parser = add_arguments(
        argparse.ArgumentParser(
            prog="python -m cluster.local", description="A local multi-node Ray cluster: a head and a worker node on this machine."
        )
    )
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        return run_from_args(args)
    except UMVSError as exc:
        print(f"cluster {args.action}: error: {exc}", file=sys.stderr)
        return 2
