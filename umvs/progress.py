"""Progress of long loops, and how drivers and Ray workers log.

:class:`Progress` (and :func:`track` over an iterable) is the one progress display of
the project: a tqdm bar where stderr is a terminal; elsewhere (a log file, a CI job, a
Ray worker, whose stderr the driver forwards) one plain line every ``every_steps``
steps or ``every_s`` seconds and one at the end, written through the logger
:data:`PROGRESS_LOGGER`, so a log never holds ``\\r`` redraws. It shows nothing where
that logger is off (``-q``).

Verbosity is one integer (:data:`QUIET`, :data:`NORMAL`, :data:`VERBOSE`):
:func:`configure_logging` applies it in a driver and exports it as
:data:`VERBOSITY_ENV` for the processes it starts; :func:`configure_worker` applies it
in a Ray worker and tags every line with the worker's stage and rank
(``[pretrain rank 0]``). :func:`ray_runtime_env` carries the verbosity and
:func:`setup_ray_worker` (a ``worker_process_setup_hook``) to every process of a Ray
job, including those of a remote cluster.
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
import sys
import time
from typing import Any, Callable, Iterable, Iterator, TextIO, TypeVar

T = TypeVar("T")

#: Logger of the plain progress lines; off (WARNING) with ``-q``.
PROGRESS_LOGGER = "umvs.progress"
#: Verbosity levels: ``-q``, the default, ``-v``.
QUIET, NORMAL, VERBOSE = -1, 0, 1
#: Environment variable that carries the driver's verbosity to the processes it starts.
VERBOSITY_ENV = "UMVS_VERBOSITY"
#: Plain lines per loop of known length (one every quarter), besides the time limit.
LINES_PER_LOOP = 4
#: Steps between plain lines of a loop of unknown length.
STEPS_PER_LINE_UNKNOWN_TOTAL = 100
#: Longest wait between two plain lines of one loop.
LINE_EVERY_S = 30.0
#: The hook :func:`ray_runtime_env` names (importable in every Ray worker).
SETUP_HOOK = "umvs.progress.setup_ray_worker"
#: Ray settings of every Ray job this project starts. Ray Train's preemption watcher
#: only logs node drains, and each of its starts logs an error-level line (its
#: constructor arguments live in the object store while it may restart): off. Ray
#: Train's controller polls its workers every 2 s by default and sees a finished run
#: only at its next poll: every 0.5 s (one small RPC per worker).
RAY_JOB_ENV = {"RAY_TRAIN_ENABLE_PREEMPTION_WATCHER": "0", "RAY_TRAIN_HEALTH_CHECK_INTERVAL_S": "0.5"}
#: Loggers of the project whose INFO lines a driver shows by default.
_DRIVER_INFO_LOGGERS = ("jobs",)
#: Libraries' loggers with handlers of their own whose INFO lines only ``-v`` shows
#: (MLflow's system-metrics monitor announces every start and stop).
_CHATTY_LOGGERS = ("mlflow.system_metrics",)
#: Ray Train's placement-group cleaner (a detached actor of every Train run).
_CLEANER_LOGGER = "ray.train.v2._internal.execution.controller.placement_group_cleaner"
#: The logger of ray.init's "Connected to Ray cluster. View the dashboard at <URL>",
#: the URL in colour codes; and what such a code looks like.
_RAY_INIT_LOGGER = "ray._private.worker"
_ANSI_ESCAPE = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")
#: Ray Train's warning when the autoscaling coordinator does not answer within 5 s (an
#: overloaded machine): its message says it is safe to ignore; its traceback is dropped.
_TIMEOUT_WARNING_LOGGER = "ray.train.v2._internal.execution.scaling_policy.autoscaling_coordinator_client"
#: The driver's line format; a worker's adds its tag after the time.
_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


class Progress:
    """A progress display of ``total`` steps (``None``: unknown) named ``desc``.

    ``update(n, **postfix)`` counts ``n`` steps and keeps ``postfix`` values (``loss``,
    ``samples/s``) to show beside the count; ``close()`` (or leaving the ``with``
    block) ends it, with a last plain line when the last one was not at the end.
    ``enabled=False`` or a quiet :data:`PROGRESS_LOGGER` shows nothing. ``stream``:
    where a bar goes and whose ``isatty()`` decides bar or lines (default stderr).
    ``clock``: seconds, monotonic (tests give their own).

    Example:
        >>> with Progress(3, "demo", "view", enabled=False) as bar:
        ...     for _ in range(3):
        ...         bar.update(1, loss=0.5)
        >>> bar.n
        3
    """

    def __init__(
        self,
        total: int | None,
        desc: str,
        unit: str = "it",
        *,
        initial: int = 0,
        enabled: bool = True,
        every_steps: int | None = None,
        every_s: float = LINE_EVERY_S,
        stream: TextIO | None = None,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.total, self.desc, self.unit = total, desc, unit
        self.n = self._start_n = self._line_n = initial
        self.postfix: dict[str, Any] = {}
        self.every_s = every_s
        self.every_steps = every_steps or _steps_per_line(total, initial)
        self._clock = clock
        self._started = self._line_t = clock()
        self._logger = logging.getLogger(PROGRESS_LOGGER)
        self._active = enabled and progress_enabled()
        stream = stream if stream is not None else sys.stderr
        self._bar = None
        if self._active and _is_terminal(stream):
            from tqdm import tqdm

            self._bar = tqdm(total=total, initial=initial, desc=desc, unit=unit, file=stream, dynamic_ncols=True)

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def update(self, n: int = 1, **postfix: Any) -> None:
        self.n += n
        self.postfix.update(postfix)
        if not self._active:
            return
        if self._bar is not None:
            if postfix:
                self._bar.set_postfix_str(_postfix_text(self.postfix), refresh=False)
            self._bar.update(n)
            return
        now = self._clock()
        if self.n - self._line_n >= self.every_steps or now - self._line_t >= self.every_s:
            self._write_line(now)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
        elif self._active and self.n != self._line_n:
            self._write_line(self._clock())
        self._active = False

    def line(self, now: float | None = None) -> str:
        """The plain line of the current state: ``desc: n/total unit (p%), rate,
        elapsed, ETA, postfix``."""
        now = self._clock() if now is None else now
        elapsed = max(now - self._started, 0.0)
        done = self.n - self._start_n
        rate = done / elapsed if elapsed > 0 else 0.0
        parts = [f"{self.n}/{self.total} {self.unit}" if self.total else f"{self.n} {self.unit}"]
        if self.total:
            parts[0] += f" ({100.0 * self.n / self.total:.0f}%)"
        parts.append(f"{rate:.3g} {self.unit}/s" if rate else f"- {self.unit}/s")
        parts.append(f"elapsed {_clock_text(elapsed)}")
        if self.total and self.n < self.total:
            parts.append(f"ETA {_clock_text((self.total - self.n) / rate) if rate else '?'}")
        if self.postfix:
            parts.append(_postfix_text(self.postfix))
        return f"{self.desc}: " + ", ".join(parts)

    def _write_line(self, now: float) -> None:
        self._logger.info(self.line(now))
        self._line_n, self._line_t = self.n, now


def track(items: Iterable[T], desc: str, unit: str = "it", *, total: int | None = None, enabled: bool = True, **kwargs: Any) -> Iterator[T]:
    """``items`` with a :class:`Progress` that counts one step per item (``total``
    defaults to ``len(items)`` where it has one)."""
    if total is None and hasattr(items, "__len__"):
        total = len(items)  # type: ignore[arg-type]  # checked just above
    with Progress(total, desc, unit, enabled=enabled, **kwargs) as bar:
        for item in items:
            yield item
            bar.update(1)


def progress_enabled() -> bool:
    """Whether progress is shown: :data:`PROGRESS_LOGGER` passes INFO, or nobody set
    its level (a library used without any logging set-up shows bars)."""
    logger = logging.getLogger(PROGRESS_LOGGER)
    return logger.level == logging.NOTSET or logger.isEnabledFor(logging.INFO)


def verbosity_from_env() -> int:
    """The verbosity :func:`configure_logging` exported (:data:`NORMAL` where none)."""
    try:
        return max(QUIET, min(VERBOSE, int(os.environ.get(VERBOSITY_ENV, NORMAL))))
    except ValueError:
        return NORMAL


# --------------------------------------------------------------------------- drivers


def configure_logging(verbosity: int) -> None:
    """A driver's logging: warnings always; progress lines and the jobs' INFO lines
    unless :data:`QUIET`; every INFO line with :data:`VERBOSE`. The handler (stderr)
    and the root level are set only where nothing configured the root logger yet
    (as ``logging.basicConfig``); the project's logger levels always. The verbosity
    is exported in :data:`VERBOSITY_ENV` for the Ray workers this process starts."""
    verbosity = max(QUIET, min(VERBOSE, int(verbosity)))
    root = logging.getLogger()
    if not root.handlers:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(_Formatter(_FORMAT))
        root.addHandler(handler)
        root.setLevel(logging.INFO if verbosity >= VERBOSE else logging.WARNING)
    shown = logging.INFO if verbosity >= NORMAL else logging.WARNING
    logging.getLogger(PROGRESS_LOGGER).setLevel(shown)
    for name in _DRIVER_INFO_LOGGERS:
        logging.getLogger(name).setLevel(shown)
    _quiet_chatty_loggers(verbosity)
    os.environ[VERBOSITY_ENV] = str(verbosity)
    if not _is_terminal(sys.stderr):
        # Ray colours, terminal or not, the "(RayTrainWorker pid=…)" prefix of each worker
        # line it prints in this process and the dashboard URL of ray.init's INFO line:
        # a log gets plain text.
        os.environ.setdefault("RAY_COLOR_PREFIX", "0")
        target = logging.getLogger(_RAY_INIT_LOGGER)
        if not any(isinstance(f, _PlainText) for f in target.filters):
            target.addFilter(_PlainText())


def ray_runtime_env(given: dict | None = None) -> dict:
    """``given`` (a ``ray.init`` runtime env) with :func:`setup_ray_worker` as the
    job's ``worker_process_setup_hook`` and :data:`VERBOSITY_ENV` and
    :data:`RAY_JOB_ENV` among its ``env_vars``. Nothing that ``given``, this process's
    environment or the submitted job's own runtime env (``ray job submit
    --runtime-env-json``) already sets is added: Ray refuses to merge a key set twice."""
    env = dict(given or {})
    job_env = _submitted_job_runtime_env()
    env_vars = dict(env.get("env_vars") or {})
    taken = set(env_vars) | set(job_env.get("env_vars") or {})
    wanted = {VERBOSITY_ENV: str(verbosity_from_env()), **RAY_JOB_ENV}
    for name, value in wanted.items():
        if name not in taken and (name == VERBOSITY_ENV or name not in os.environ):
            env_vars[name] = value
    if env_vars:
        env["env_vars"] = env_vars
    if "worker_process_setup_hook" not in env and "worker_process_setup_hook" not in job_env:
        env["worker_process_setup_hook"] = SETUP_HOOK
    return env


def _submitted_job_runtime_env() -> dict:
    """The runtime env of the Ray job this driver runs in, where it was submitted."""
    raw = os.environ.get("RAY_JOB_CONFIG_JSON_ENV_VAR")
    if not raw:
        return {}
    try:
        return dict(json.loads(raw).get("runtime_env") or {})
    except (ValueError, AttributeError, TypeError):
        return {}


# --------------------------------------------------------------------------- workers


def setup_ray_worker() -> None:
    """``worker_process_setup_hook`` of the project's Ray jobs, run as each of their
    worker processes starts: :func:`configure_worker` without a tag, the cluster's
    address in ``RAY_ADDRESS`` (Ray's own helpers inside the job, e.g. Ray Train's
    placement-group cleaner, otherwise look "the" cluster up among every instance on
    the machine and warn that there are several), and the cleaner's poll warning
    dropped: without a dashboard (how the project starts a local Ray) the State API
    never answers, and the cleaner warned once a second for the whole run. Its
    warning that it removes a dead controller's placement group still shows."""
    import ray

    configure_worker(None)
    try:
        address = ray.get_runtime_context().gcs_address if ray.is_initialized() else None
    except Exception:  # the hook must never keep a worker from starting
        address = None
    if address:
        os.environ.setdefault("RAY_ADDRESS", address)
    drop_log_lines(_CLEANER_LOGGER, "Failed to query Ray Train Controller actor state")
    coordinator = logging.getLogger(_TIMEOUT_WARNING_LOGGER)
    if not any(isinstance(f, _NoTimeoutTraceback) for f in coordinator.filters):
        coordinator.addFilter(_NoTimeoutTraceback())


def drop_log_lines(logger: str, prefix: str) -> None:
    """Drop the records of ``logger`` (itself, not its children) whose message starts
    with ``prefix``, from now on in this process (added once)."""
    target = logging.getLogger(logger)
    if not any(isinstance(f, _DropMessages) and f.prefix == prefix for f in target.filters):
        target.addFilter(_DropMessages(prefix))


def configure_worker(stage: str | None, rank: int | str | None = None) -> None:
    """Logging of a Ray worker process (Ray Train worker, labelling actor, task): one
    stderr handler (Ray forwards it to the driver) whose lines carry ``[stage rank]``,
    passing what the driver's verbosity (:data:`VERBOSITY_ENV`) shows; Ray Train's
    own INFO chatter (checkpoint reports) only with :data:`VERBOSE`. Called again in
    the same process (Ray reuses workers for tasks), it only changes the tag."""
    verbosity = verbosity_from_env()
    parts = [stage] if stage else []
    if rank is not None:
        parts.append(f"rank {rank}" if isinstance(rank, int) else str(rank))
    tag = " ".join(parts)
    root = logging.getLogger()
    ours = [h for h in root.handlers if isinstance(h, _WorkerHandler)]
    for worker_handler in ours:
        worker_handler.tag, worker_handler.verbosity = tag, verbosity
    if not ours:
        for handler in list(root.handlers):  # Ray's console handler: ours replaces it
            if _is_console(handler):
                root.removeHandler(handler)
        root.addHandler(_WorkerHandler(tag, verbosity))
    # INFO reaches the handler, which filters: prints in Ray Train workers are INFO records.
    if root.level == logging.NOTSET or root.level > logging.INFO:
        root.setLevel(logging.INFO)
    logging.getLogger(PROGRESS_LOGGER).setLevel(logging.INFO if verbosity >= NORMAL else logging.WARNING)
    _quiet_chatty_loggers(verbosity)
    for train_handler in logging.getLogger("ray.train").handlers:
        if _is_console(train_handler) and not any(isinstance(f, _BelowWarning) for f in train_handler.filters):
            train_handler.addFilter(_BelowWarning())


class _WorkerHandler(logging.StreamHandler):
    """stderr, tagged ``[stage rank]``; passes warnings, and below them what
    ``verbosity`` shows: progress lines, the jobs' INFO lines and prints (the root
    logger's records) by default, every INFO line with :data:`VERBOSE`."""

    def __init__(self, tag: str, verbosity: int):
        super().__init__(sys.stderr)
        self.tag, self.verbosity = tag, verbosity
        self.setFormatter(_Formatter(_FORMAT))

    def emit(self, record: logging.LogRecord) -> None:
        self.stream = sys.stderr  # whatever it is now: Ray may redirect it after start-up
        super().emit(record)

    def filter(self, record: logging.LogRecord) -> bool:
        record.umvs_tag = self.tag
        if record.levelno >= logging.WARNING or self.verbosity >= VERBOSE:
            return True
        if self.verbosity <= QUIET:
            return False
        return record.name == "root" or _under(record.name, (PROGRESS_LOGGER, *_DRIVER_INFO_LOGGERS))


class _Formatter(logging.Formatter):
    """``_FORMAT``, a worker's ``[tag]`` after the time, and progress lines as time and
    message only."""

    def format(self, record: logging.LogRecord) -> str:
        tag = getattr(record, "umvs_tag", "")
        when = self.formatTime(record, "%H:%M:%S")
        prefix = f"{when} [{tag}] " if tag else f"{when} "
        if record.name == PROGRESS_LOGGER and record.levelno == logging.INFO:
            return prefix + record.getMessage()
        text = f"{prefix}{record.levelname} {record.name}: {record.getMessage()}"
        if record.exc_info:
            text += "\n" + self.formatException(record.exc_info)
        return text


class _BelowWarning(logging.Filter):
    """Drops records below WARNING (of a console handler of Ray Train's logger) unless
    the worker runs :data:`VERBOSE`."""

    def filter(self, record: logging.LogRecord) -> bool:
        return record.levelno >= logging.WARNING or verbosity_from_env() >= VERBOSE


class _DropMessages(logging.Filter):
    """Drops records whose message starts with ``prefix``."""

    def __init__(self, prefix: str):
        super().__init__()
        self.prefix = prefix

    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith(self.prefix)


class _PlainText(logging.Filter):
    """Keeps a record, its message without ANSI escape sequences (colours, bold)."""

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        if "\x1b[" in message:
            record.msg, record.args = _ANSI_ESCAPE.sub("", message), ()
        return True


class _NoTimeoutTraceback(logging.Filter):
    """Keeps a record but drops its traceback where the exception is Ray's get timeout."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.exc_info and type(record.exc_info[1]).__name__ == "GetTimeoutError":
            record.exc_info, record.exc_text = None, None
        return True


def _quiet_chatty_loggers(verbosity: int) -> None:
    for name in _CHATTY_LOGGERS:
        logging.getLogger(name).setLevel(logging.INFO if verbosity >= VERBOSE else logging.WARNING)


def _is_console(handler: logging.Handler) -> bool:
    """A handler that writes to stdout or stderr (not a file)."""
    if isinstance(handler, logging.FileHandler) or not isinstance(handler, logging.StreamHandler):
        return False
    if type(handler).__name__ == "PlainRayHandler":  # Ray's: picks stdout or stderr per record
        return True
    return getattr(handler, "stream", None) in (sys.stderr, sys.stdout, sys.__stderr__, sys.__stdout__)


def _under(name: str, parents: tuple[str, ...]) -> bool:
    return any(name == parent or name.startswith(parent + ".") for parent in parents)


def _is_terminal(stream: Any) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # no isatty, or a closed stream
        return False


def _steps_per_line(total: int | None, initial: int) -> int:
    if not total:
        return STEPS_PER_LINE_UNKNOWN_TOTAL
    return max(1, math.ceil((total - initial) / LINES_PER_LOOP))


def _postfix_text(values: dict[str, Any]) -> str:
    return ", ".join(f"{key} {value:.4g}" if isinstance(value, float) else f"{key} {value}" for key, value in values.items())


def _clock_text(seconds: float) -> str:
    """``seconds`` as ``M:SS`` or ``H:MM:SS``."""
    seconds = int(round(seconds))
    hours, rest = divmod(seconds, 3600)
    minutes, secs = divmod(rest, 60)
    return f"{hours}:{minutes:02d}:{secs:02d}" if hours else f"{minutes}:{secs:02d}"
