"""umvs.progress: plain progress lines off a terminal, a bar on one, nothing with -q;
worker lines tagged with stage and rank at the driver's verbosity; -v / -q on every
subcommand; the Ray job set-up; and what the session's pipeline run printed."""

from __future__ import annotations

import io
import logging
import os
import subprocess
import sys

import pytest

from umvs import progress
from umvs.progress import NORMAL, PROGRESS_LOGGER, QUIET, VERBOSE, VERBOSITY_ENV, Progress, track


class FakeClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


@pytest.fixture
def progress_lines(caplog):
    """The messages :data:`PROGRESS_LOGGER` logs, at the default verbosity."""
    logger = logging.getLogger(PROGRESS_LOGGER)
    level = logger.level
    logger.setLevel(logging.INFO)
    with caplog.at_level(logging.INFO, logger=PROGRESS_LOGGER):
        yield lambda: [r.getMessage() for r in caplog.records if r.name == PROGRESS_LOGGER]
    logger.setLevel(level)


def test_off_a_terminal_a_loop_prints_a_line_every_quarter_and_at_the_end(progress_lines):
    stream, clock = io.StringIO(), FakeClock()
    with Progress(10, "pretrain epoch 1/3", "step", stream=stream, clock=clock) as bar:
        for _ in range(10):
            clock.now += 1.0
            bar.update(1, loss=0.25, **{"samples/s": 4.0})
    lines = progress_lines()
    assert len(lines) == 4, lines  # after steps 3, 6, 9 (every ceil(10 / 4)) and the last
    assert lines[0] == "pretrain epoch 1/3: 3/10 step (30%), 1 step/s, elapsed 0:03, ETA 0:07, loss 0.25, samples/s 4"
    assert lines[-1].startswith("pretrain epoch 1/3: 10/10 step (100%)") and "ETA" not in lines[-1]
    assert stream.getvalue() == "", "no bar off a terminal"
    assert not any("\r" in line or "\n" in line for line in lines)


def test_a_slow_loop_prints_a_line_every_every_s_seconds(progress_lines):
    clock = FakeClock()
    with Progress(1000, "label scenes", "scene", every_s=30.0, stream=io.StringIO(), clock=clock) as bar:
        for _ in range(3):
            clock.now += 31.0
            bar.update(1)
    counts = [line.split(":")[1].split(",")[0].strip() for line in progress_lines()]
    assert counts == ["1/1000 scene (0%)", "2/1000 scene (0%)", "3/1000 scene (0%)"]


def test_on_a_terminal_a_tqdm_bar_and_no_lines(progress_lines):
    terminal = Terminal()
    assert list(track(range(5), "fusion scan1", "view", stream=terminal)) == [0, 1, 2, 3, 4]
    assert "fusion scan1" in terminal.getvalue() and "\r" in terminal.getvalue()
    assert progress_lines() == []


def test_quiet_shows_neither_bar_nor_lines(progress_lines, monkeypatch):
    monkeypatch.delenv(VERBOSITY_ENV, raising=False)
    level = logging.getLogger("jobs").level
    try:
        progress.configure_logging(QUIET)
        assert os.environ[VERBOSITY_ENV] == str(QUIET)
        terminal = Terminal()
        with Progress(4, "flow cache", "view", stream=terminal) as bar:
            bar.update(4)
        assert terminal.getvalue() == "" and progress_lines() == []
        progress.configure_logging(NORMAL)
        assert progress.progress_enabled() and logging.getLogger("jobs").isEnabledFor(logging.INFO)
    finally:
        logging.getLogger("jobs").setLevel(level)


def test_a_driver_logging_to_a_file_prints_rays_worker_lines_without_colour(monkeypatch):
    level = logging.getLogger("jobs").level
    try:
        for stream, expected in ((Terminal(), None), (io.StringIO(), "0")):
            monkeypatch.delenv("RAY_COLOR_PREFIX", raising=False)
            monkeypatch.setattr(sys, "stderr", stream)
            progress.configure_logging(NORMAL)
            assert os.environ.get("RAY_COLOR_PREFIX") == expected
        monkeypatch.setenv("RAY_COLOR_PREFIX", "1")  # a user's choice stays
        progress.configure_logging(NORMAL)
        assert os.environ["RAY_COLOR_PREFIX"] == "1"
        # ray.init's line, its dashboard URL in bold green as Ray logs it
        seen: list[str] = []
        handler = logging.Handler()
        handler.emit = lambda record: seen.append(record.getMessage())
        ray_init = logging.getLogger("ray._private.worker")
        ray_init.addHandler(handler)
        try:
            ray_init.warning(
                "Connected to Ray cluster. View the dashboard at %s%s%s %s%s", "\x1b[1m", "\x1b[32m", "http://x", "\x1b[39m", "\x1b[22m"
            )
        finally:
            ray_init.removeHandler(handler)
        assert seen == ["Connected to Ray cluster. View the dashboard at http://x "]
    finally:
        logging.getLogger("jobs").setLevel(level)


def test_disabled_progress_still_counts(progress_lines):
    with Progress(3, "synthetic views", "view", enabled=False, stream=Terminal()) as bar:
        bar.update(3)
    assert bar.n == 3 and progress_lines() == []


WORKER_SCRIPT = """
import logging
from umvs.progress import Progress, configure_worker
configure_worker("pretrain", 0)
with Progress(2, "pretrain epoch 1/1", "step") as bar:
    bar.update(2, loss=0.5)
logging.getLogger("umvs.train.loop").info("a detail")
logging.getLogger("umvs.train.loop").warning("a warning")
configure_worker("fuse 2/8")
logging.getLogger("umvs.eval.fusion").warning("fused")
"""


@pytest.mark.parametrize("verbosity", [QUIET, NORMAL, VERBOSE])
def test_a_workers_lines_carry_stage_and_rank_at_the_drivers_verbosity(verbosity):
    env = {**os.environ, VERBOSITY_ENV: str(verbosity)}
    done = subprocess.run([sys.executable, "-c", WORKER_SCRIPT], env=env, capture_output=True, text=True, timeout=60, check=True)
    lines = done.stderr.splitlines()
    progress_lines = [line for line in lines if "pretrain epoch 1/1: 2/2 step" in line]
    assert len(progress_lines) == (0 if verbosity == QUIET else 1), lines
    assert all("[pretrain rank 0] " in line for line in progress_lines)
    assert any("[pretrain rank 0] WARNING umvs.train.loop: a warning" in line for line in lines), lines
    assert any("a detail" in line for line in lines) == (verbosity == VERBOSE)
    assert any("[fuse 2/8] WARNING umvs.eval.fusion: fused" in line for line in lines), "a task re-tags a reused worker"
    assert "\r" not in done.stderr


def test_the_ray_hook_drops_the_cleaners_poll_warning_and_a_timeouts_traceback_only():
    script = (
        "import logging\n"
        "from umvs.progress import setup_ray_worker\n"
        "setup_ray_worker()\n"
        "cleaner = logging.getLogger('ray.train.v2._internal.execution.controller.placement_group_cleaner')\n"
        "cleaner.warning('Failed to query Ray Train Controller actor state. State API may be temporarily unavailable.')\n"
        "cleaner.warning('Detected that the Ray Train controller actor (x) is dead.')\n"
        "import ray.exceptions\n"
        "coordinator = logging.getLogger('ray.train.v2._internal.execution.scaling_policy.autoscaling_coordinator_client')\n"
        "try:\n"
        "    raise ray.exceptions.GetTimeoutError('Get timed out')\n"
        "except Exception:\n"
        "    coordinator.warning('Failed to send resource request for train-1.', exc_info=True)\n"
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120, check=True)
    assert "Failed to query" not in done.stderr and "controller actor (x) is dead" in done.stderr
    assert "Failed to send resource request for train-1." in done.stderr and "Traceback" not in done.stderr


def test_the_ray_runtime_env_leaves_what_the_job_or_caller_sets(monkeypatch):
    monkeypatch.setenv(VERBOSITY_ENV, str(VERBOSE))
    for name in (*progress.RAY_JOB_ENV, "RAY_JOB_CONFIG_JSON_ENV_VAR"):
        monkeypatch.delenv(name, raising=False)
    env = progress.ray_runtime_env({"env_vars": {"X": "1"}})
    assert env["worker_process_setup_hook"] == progress.SETUP_HOOK
    assert env["env_vars"] == {
        "X": "1",
        VERBOSITY_ENV: "1",
        "RAY_TRAIN_ENABLE_PREEMPTION_WATCHER": "0",
        "RAY_TRAIN_HEALTH_CHECK_INTERVAL_S": "0.5",
    }
    submitted = '{"runtime_env": {"env_vars": {"UMVS_VERBOSITY": "-1"}, "worker_process_setup_hook": "their.hook"}}'
    monkeypatch.setenv("RAY_JOB_CONFIG_JSON_ENV_VAR", submitted)
    monkeypatch.setenv("RAY_TRAIN_ENABLE_PREEMPTION_WATCHER", "1")
    monkeypatch.setenv("RAY_TRAIN_HEALTH_CHECK_INTERVAL_S", "2")
    assert progress.ray_runtime_env() == {}, "Ray refuses to merge a key the submitted job sets"


def test_every_subcommand_takes_v_and_q():
    import argparse

    from jobs.cli import build_parser

    def leaves(parser, path):
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        if not subs:
            yield path, parser
        for action in subs:
            for name, sub in action.choices.items():
                yield from leaves(sub, (*path, name))

    parser = build_parser()
    found = list(leaves(parser, ()))
    assert len(found) > 10
    for path, sub in found:
        options = {option for action in sub._actions for option in action.option_strings}
        assert {"-v", "-q", "--verbose", "--quiet"} <= options, path
    assert parser.parse_args(["synth", "--out", "x"]).verbose == NORMAL
    assert parser.parse_args(["synth", "--out", "x", "-q"]).verbose == QUIET
    assert parser.parse_args(["-v", "synth", "--out", "x"]).verbose == VERBOSE, "the command's flag survives the subcommand's"
    assert parser.parse_args(["config", "show", "-v"]).verbose == VERBOSE
    with pytest.raises(SystemExit):
        parser.parse_args(["synth", "--out", "x", "-q", "-v"])


def test_the_pipeline_log_shows_tagged_progress_and_no_redraws(chain):
    """The session's one pipeline run (2 Ray Train workers per stage on the cluster)."""
    printed = chain["printed"]
    assert "\r" not in printed, "a bar redrawn into a log"
    assert "\x1b[" not in printed, "colour codes in a log (Ray's worker-line prefix)"
    epochs = [line for line in printed.splitlines() if "[pretrain rank 0] pretrain epoch " in line]
    assert epochs and all("loss" in line and "samples/s" in line for line in epochs), printed[-3000:]
    assert not any("[pretrain rank 1]" in line and "epoch" in line for line in printed.splitlines()), "only rank 0 shows progress"
    # the driver's own progress: 2 scenes, and fusion of 3 models x 2 scans in one round
    assert "label scenes: 2/2 scene (100%)" in printed and "fuse: 6/6 scene (100%)" in printed, "the driver's own progress"
    silenced = ("PreemptionWatcher", "Failed to query Ray Train Controller actor state", "Found multiple active Ray instances")
    for noise in (*silenced, "Progress bars disabled"):
        assert noise not in printed
