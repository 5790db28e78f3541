"""The local multi-node cluster, the address checks and job submission, on real Ray
processes on this machine.

The clusters here are separate ``ray start`` processes; this test process never calls
``ray.init()`` (it may hold another Ray) and talks to them only through driver
subprocesses, the Jobs API and the record files. Every cluster is stopped when its test
(or module) ends, also on failure.
"""

from __future__ import annotations

import http.server
import io
import json
import socket
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest
from conftest import LOGICAL_GPUS

from cluster.address import ClusterAuthError, ClusterUnreachableError, check_address, resolve_address, resolve_token
from cluster.local import ClusterStartError, LocalCluster, _cluster_processes, _free_ports, jobs_api_available
from cluster.submit import JobFailedError, submit
from umvs.errors import ConfigError, MissingFileError, UMVSError

REPO = Path(__file__).resolve().parents[1]
#: The promise for an address that does not answer: a clear error within seconds.
UNREACHABLE_LIMIT_S = 5.0


# -- addresses and tokens (no cluster) ---------------------------------------------------


@pytest.mark.parametrize(
    "typed, url",
    [
        ("http://127.0.0.1:8265", "http://127.0.0.1:8265"),
        ("127.0.0.1:8265", "http://127.0.0.1:8265"),
        ("http://head.local:9000/", "http://head.local:9000"),
        ("https://head.local", "https://head.local:8265"),
        ("ray://head.local:10001", "http://head.local:8265"),
        ("[::1]:8265", "http://[::1]:8265"),
        (None, "http://127.0.0.1:8265"),
        ("auto", "http://127.0.0.1:8265"),
    ],
)
def test_resolve_address_forms(typed, url):
    assert resolve_address(typed) == url


@pytest.mark.parametrize("typed", ["ftp://head:21", "http://", "head:port", "http://head:8265/api/jobs", "head:70000"])
def test_resolve_address_rejects_bad_forms(typed):
    with pytest.raises(ConfigError, match="address"):
        resolve_address(typed)


def test_check_address_refused_port_fails_fast():
    (port,) = _free_ports(1)  # free a moment ago: nothing listens there
    started = time.monotonic()
    with pytest.raises(ClusterUnreachableError) as caught:
        check_address(f"127.0.0.1:{port}")
    assert time.monotonic() - started < UNREACHABLE_LIMIT_S
    message = str(caught.value)
    assert f"http://127.0.0.1:{port}" in message and "Jobs API" in message and "cannot connect" in message


def test_check_address_silent_listener_times_out_instead_of_hanging():
    with socket.socket() as listener:  # accepts TCP (backlog) but never answers
        listener.bind(("127.0.0.1", 0))
        listener.listen(4)
        started = time.monotonic()
        with pytest.raises(ClusterUnreachableError, match="no HTTP answer within 1 s"):
            check_address(f"127.0.0.1:{listener.getsockname()[1]}", timeout_s=1.0)
        assert time.monotonic() - started < 1.0 + 2.0


class _Server:
    """A plain HTTP server on 127.0.0.1: with ``ray_like``, it answers /api/version as a
    Ray dashboard with token auth does (200 only for the bearer token ``good``, Ray's
    refusal text without a token); otherwise it stands for "something else on that
    port"."""

    def __init__(self, status_without_token: int = 401, ray_like: bool = True):
        outer = self
        self.seen_headers: list[str | None] = []

        class Handler(http.server.BaseHTTPRequestHandler):
            def do_GET(self):
                outer.seen_headers.append(self.headers.get("Authorization"))
                if self.path != "/api/version":
                    self.send_error(404)
                elif self.headers.get("Authorization") == "Bearer good":
                    body = json.dumps({"ray_version": "2.61.0", "version": "4"}).encode()
                    self.send_response(200)
                    self.send_header("Content-Type", "application/json")
                    self.send_header("Content-Length", str(len(body)))
                    self.end_headers()
                    self.wfile.write(body)
                elif self.headers.get("Authorization"):
                    self.send_error(403)
                elif ray_like and status_without_token == 401:
                    body = b"Unauthorized: Missing authentication token"
                    self.send_response(401)
                    self.send_header("Content-Length", str(len(body)))
                    self.end_headers()
                    self.wfile.write(body)
                else:
                    self.send_error(status_without_token)

            def log_message(self, *args):
                pass

        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.httpd.shutdown()
        self.httpd.server_close()


def test_check_address_sends_the_token_and_names_auth_failures():
    with _Server() as server:
        assert check_address(server.url, timeout_s=2.0, token="good")["ray_version"] == "2.61.0"
        assert server.seen_headers[-1] == "Bearer good"
        with pytest.raises(ClusterAuthError, match="has none"):
            check_address(server.url, timeout_s=2.0, token=None)
        with pytest.raises(ClusterAuthError, match="refused this client's auth token"):
            check_address(server.url, timeout_s=2.0, token="wrong")


def test_check_address_sends_the_token_only_to_a_server_that_answers_as_ray():
    with _Server(ray_like=False) as server:
        with pytest.raises(ClusterUnreachableError, match="HTTP 401"):
            check_address(server.url, timeout_s=2.0, token="good")
        assert server.seen_headers == [None]  # asked once, without credentials


def test_check_address_other_http_server_is_not_a_jobs_api():
    with _Server(status_without_token=404) as server:
        with pytest.raises(ClusterUnreachableError, match="HTTP 404"):
            check_address(server.url, timeout_s=2.0)


def test_resolve_token_precedence(tmp_path, monkeypatch):
    for name in ("RAY_AUTH_TOKEN", "RAY_AUTH_TOKEN_PATH", "RAY_AUTH_MODE"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))  # ~/.ray/auth_token inside tmp_path
    assert resolve_token() is None
    (tmp_path / ".ray").mkdir()
    (tmp_path / ".ray" / "auth_token").write_text("home\n")
    assert resolve_token() == "home"
    (tmp_path / "path_token").write_text("from-path")
    monkeypatch.setenv("RAY_AUTH_TOKEN_PATH", str(tmp_path / "path_token"))
    assert resolve_token() == "from-path"
    monkeypatch.setenv("RAY_AUTH_TOKEN", "from-env")
    assert resolve_token() == "from-env"
    (tmp_path / "file_token").write_text("from-file")
    assert resolve_token(token_file=tmp_path / "file_token") == "from-file"
    assert resolve_token(token="explicit", token_file=tmp_path / "file_token") == "explicit"
    monkeypatch.setenv("RAY_AUTH_MODE", "disabled")
    assert resolve_token() is None
    with pytest.raises(ConfigError, match="token_file"):
        resolve_token(token_file=tmp_path / "missing")
    (tmp_path / "empty").write_text("  \n")
    with pytest.raises(ConfigError, match="empty"):
        resolve_token(token_file=tmp_path / "empty")


def test_submit_rejects_bad_input_before_contacting_anything(tmp_path):
    with pytest.raises(ConfigError, match="entrypoint"):
        submit("127.0.0.1:1", "  ")
    with pytest.raises(MissingFileError, match="working folder"):
        submit("127.0.0.1:1", ["echo", "hi"], working_dir=tmp_path / "nope")
    with pytest.raises(ConfigError, match="timeout_s"):
        submit("127.0.0.1:1", "echo hi", working_dir=None, timeout_s=0)


def test_submit_cli_to_a_dead_address_exits_2_within_seconds():
    (port,) = _free_ports(1)
    started = time.monotonic()
    done = subprocess.run(
        [sys.executable, "-m", "cluster.submit", "--address", f"127.0.0.1:{port}", "--", "python", "-c", "print(1)"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert time.monotonic() - started < UNREACHABLE_LIMIT_S + 5.0  # + the interpreter's start
    assert done.returncode == 2
    assert f"127.0.0.1:{port}" in done.stderr and "Jobs API" in done.stderr and "Traceback" not in done.stderr


def test_local_cluster_rejects_bad_settings_before_starting(tmp_path):
    with pytest.raises(ConfigError, match="worker_resources.CPU"):
        LocalCluster(tmp_path, worker_resources={"CPU": 2})
    with pytest.raises(ConfigError, match="num_cpus_head"):
        LocalCluster(tmp_path, num_cpus_head=0)
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen(1)
        with pytest.raises(ConfigError, match="in use"):
            LocalCluster(tmp_path, dashboard_port=taken.getsockname()[1]).start()
    assert not (tmp_path / "cluster.json").exists()


def test_failed_start_ends_what_it_started(tmp_path):
    cluster = LocalCluster(tmp_path, start_timeout_s=1.5)  # `ray start --head` needs longer
    with pytest.raises(ClusterStartError, match="took longer than 1.5 s"):
        cluster.start()
    assert cluster.processes() == []
    assert not cluster.temp_dir.exists() and not (tmp_path / "cluster.json").exists()


# -- a running cluster (head + worker) ---------------------------------------------------


# ``cluster``: the session's head + worker (tests/conftest.py).


def _driver(cluster: LocalCluster, code: str, env: dict | None = None, timeout_s: float = 90.0) -> subprocess.CompletedProcess:
    """Run ``code`` as a driver of ``cluster`` in its own process."""
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code), cluster.address],
        env=cluster.driver_env() if env is None else env,
        capture_output=True,
        text=True,
        timeout=timeout_s,
        cwd=REPO,
    )


def test_cluster_has_a_head_and_a_worker_with_node_b(cluster):
    info = cluster.status()
    assert info["running"] and info["processes"] > 0
    nodes = info["nodes"]
    assert len(nodes) == 2
    (head,) = [n for n in nodes if n["is_head"]]
    (worker,) = [n for n in nodes if not n["is_head"]]
    assert worker["resources"].get("node_b") == 1 and "node_b" not in head["resources"]
    # the session's cluster declares LOGICAL_GPUS on each node (a LocalCluster's head has none by default)
    assert head["resources"].get("GPU", 0) == LOGICAL_GPUS and worker["resources"].get("GPU", 0) == LOGICAL_GPUS
    assert Path(info["shared_storage"]).is_dir()


def test_task_needing_node_b_runs_on_the_worker_node(cluster):
    done = _driver(
        cluster,
        """
        import sys, ray
        ray.init(address=sys.argv[1], log_to_driver=False)
        @ray.remote(num_cpus=0, resources={"node_b": 1})
        def where():
            return ray.get_runtime_context().get_node_id()
        print("TASK_NODE", ray.get(where.remote(), timeout=60))
        print("NODE_B", *[n["NodeID"] for n in ray.nodes() if n["Alive"] and "node_b" in n["Resources"]])
        print("HEAD", *[n["NodeID"] for n in ray.nodes() if n["Alive"] and "node:__internal_head__" in n["Resources"]])
        """,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    printed = {line.split()[0]: line.split()[1:] for line in done.stdout.splitlines() if line.split()}
    (task_node,), (worker_node,), (head_node,) = printed["TASK_NODE"], printed["NODE_B"], printed["HEAD"]
    assert task_node == worker_node != head_node


def test_cluster_refuses_a_driver_without_its_token(cluster, tmp_path):
    wrong = tmp_path / "wrong_token"
    wrong.write_text("0" * 64)
    env = {**cluster.driver_env(), "RAY_AUTH_TOKEN_PATH": str(wrong)}
    done = _driver(cluster, "import sys, ray; ray.init(address=sys.argv[1]); print('CONNECTED')", env=env, timeout_s=60)
    assert done.returncode != 0 and "CONNECTED" not in done.stdout
    assert "AuthenticationError" in done.stderr


def test_record_describes_the_running_cluster(cluster):
    loaded = LocalCluster.load(cluster.root_dir)
    assert loaded.address == cluster.address and loaded.token == cluster.token
    assert loaded.processes() == cluster.processes() != []
    assert (cluster.token_file.stat().st_mode & 0o777) == 0o600


def test_second_start_from_the_same_root_is_refused(cluster):
    with pytest.raises(UMVSError, match="still runs"):
        LocalCluster(cluster.root_dir).start()
    assert cluster.status(probe=False)["running"]


def test_jobs_api_is_installed():
    assert jobs_api_available()  # ray[default] is a dependency: the dashboard serves the Jobs API


def test_submit_follows_a_job_to_success(cluster, tmp_path):
    (tmp_path / "hello.py").write_text("import sys\nprint('hello from the job', sys.argv[1])\n")
    out = io.StringIO()
    result = submit(
        cluster.dashboard_url, ["python", "hello.py", "umvs"], working_dir=tmp_path, token=cluster.token, timeout_s=120, out=out
    )
    assert result["status"] == "SUCCEEDED"
    assert "hello from the job umvs" in result["logs_tail"] and "hello from the job umvs" in out.getvalue()


def test_submitted_job_runs_its_node_b_task_on_the_worker(cluster, tmp_path):
    (tmp_path / "where.py").write_text(
        textwrap.dedent(
            """
            import os
            import ray
            start = os.stat(os.getcwd())
            ray.init(address="auto")
            @ray.remote(num_cpus=0, resources={"node_b": 1})
            def where():
                print("PRINTED_ON_THE_WORKER_NODE")
                return ray.get_runtime_context().get_node_id()
            print("TASK_NODE", ray.get(where.remote()))
            now = os.stat(os.getcwd())
            print("SAME_CWD", (now.st_dev, now.st_ino) == (start.st_dev, start.st_ino))
            """
        )
    )
    result = submit(cluster.dashboard_url, "python where.py", working_dir=tmp_path, token=cluster.token, timeout_s=120, out=io.StringIO())
    (worker,) = [n for n in cluster.status()["nodes"] if not n["is_head"]]
    assert f"TASK_NODE {worker['node_id']}" in result["logs_tail"]
    # the worker node unpacks the job's working_dir in its own temp folder (it unpacked
    # it over the head's, where the driver runs, before), and its log monitor sends the
    # task's print to the driver
    assert "SAME_CWD True" in result["logs_tail"], result["logs_tail"]
    assert "PRINTED_ON_THE_WORKER_NODE" in result["logs_tail"], result["logs_tail"]


def test_failing_job_raises_with_its_log_tail(cluster):
    with pytest.raises(JobFailedError) as caught:
        submit(
            cluster.dashboard_url,
            ["python", "-c", "import sys; print('about to fail'); sys.exit(3)"],
            working_dir=None,
            token=cluster.token,
            timeout_s=120,
            out=io.StringIO(),
        )
    assert caught.value.status == "FAILED"
    assert "about to fail" in caught.value.logs_tail and "about to fail" in str(caught.value)


# -- the command line: up / status / down ------------------------------------------------


def _daemons(cluster: LocalCluster) -> set[int]:
    """Pids of the cluster's GCS and raylets (its long-lived daemons)."""
    import psutil

    return {pid for pid in cluster.processes() if psutil.Process(pid).name() in ("gcs_server", "raylet")}


def _cli(*args: str, timeout_s: float = 150.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cluster.local", *args], cwd=REPO, capture_output=True, text=True, timeout=timeout_s)


def test_cli_up_status_down_leaves_nothing_behind_and_spares_other_clusters(cluster, tmp_path):
    root = tmp_path / "cli"
    bystanders = _daemons(cluster)  # the module's cluster must survive this one's `down`
    assert len(bystanders) >= 3, "expected the GCS and two raylets"
    try:
        up = _cli("up", "--root", str(root), "--dashboard-port", "0", "--json")
        assert up.returncode == 0, up.stderr[-3000:]
        assert json.loads(up.stdout)["running"]
        record = json.loads((root / "cluster.json").read_text())
        status = _cli("status", "--root", str(root), "--json")
        assert status.returncode == 0, status.stderr[-3000:]
        assert len(json.loads(status.stdout)["nodes"]) == 2
        down = _cli("down", "--root", str(root), "--json")
        assert down.returncode == 0 and json.loads(down.stdout)["stopped"] > 0
        left = _cluster_processes(set(record["sessions"].values()), record["temp_dir"])
        assert left == [], f"left behind: {[p.pid for p in left]}"
        assert not Path(record["temp_dir"]).exists() and not (root / "cluster.json").exists()
        assert _cli("status", "--root", str(root)).returncode == 1
        assert _daemons(cluster) == bystanders, "down stopped another cluster's processes too"
    finally:
        if (root / "cluster.json").exists():
            LocalCluster.load(root).stop()


def test_cli_reports_bad_input_as_one_line(tmp_path):
    bad = _cli("up", "--root", str(tmp_path), "--worker-resources", "{not json", timeout_s=60)
    assert bad.returncode == 2 and "--worker-resources" in bad.stderr and "Traceback" not in bad.stderr
    assert _cli("down", "--root", str(tmp_path / "never"), timeout_s=60).returncode == 0
