#!/usr/bin/env bash
# Set up the project's virtual environment from nothing: the system library open3d
# needs, a torch build that fits the machine, then the package with its test extras,
# every dependency at the exact version of requirements/cpu.lock (no resolution).
# Idempotent; `make` calls it whenever pyproject.toml or this file changes.
#
#   VENV=.venv              where the environment goes
#   PYTHON=python3          the interpreter that creates it (3.10 or newer)
#   TORCH_SPEC=torch==2.13.0
#   TORCH_INDEX_URL=        a wheel index for torch, e.g. PyTorch's CUDA index from
#                           the install selector on pytorch.org (GPU users), or its
#                           CPU index on machines that have no local CPU wheel
#   UMVS_UNLOCKED=1         resolve the dependencies afresh from pyproject.toml's
#                           ranges (newer versions) instead of installing the lock
#   UMVS_LOCK=requirements/cpu.lock
#   UMVS_BROWSER=0          no Chromium (the tests render the pipeline's report.html
#                           in it, headless; nothing else uses it)
set -euo pipefail

VENV=${VENV:-.venv}
PYTHON=${PYTHON:-python3}
TORCH_SPEC=${TORCH_SPEC:-torch==2.13.0}
TORCH_INDEX_URL=${TORCH_INDEX_URL:-}
UMVS_UNLOCKED=${UMVS_UNLOCKED:-}
UMVS_LOCK=${UMVS_LOCK:-requirements/cpu.lock}
UMVS_BROWSER=${UMVS_BROWSER:-1}

say() { printf '[bootstrap] %s\n' "$*"; }

have_libusb() {
    ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0' \
        || ls /usr/lib/*/libusb-1.0.so.0 /usr/lib/libusb-1.0.so.0 >/dev/null 2>&1
}

ensure_libusb() {
    have_libusb && return 0
    if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
        say "installing libusb-1.0-0 (open3d needs it)"
        apt-get update -qq
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
    else
        say "open3d needs the system library libusb-1.0. Install it, then run make again:"
        say "    sudo apt-get install -y libusb-1.0-0"
        exit 1
    fi
}

have_chromium() {
    command -v chromium >/dev/null 2>&1 || command -v chromium-browser >/dev/null 2>&1
}

ensure_chromium() {
    [ "$UMVS_BROWSER" = "0" ] && return 0
    have_chromium && return 0
    if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null 2>&1; then
        say "installing chromium (the report test renders report.html in it, headless; UMVS_BROWSER=0 skips this)"
        apt-get update -qq
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends chromium fonts-dejavu-core >/dev/null
    else
        # not fatal: only tests/test_report.py needs it, and it fails naming this command
        say "the report test needs a headless Chromium:  sudo apt-get install -y chromium  (UMVS_BROWSER=0 silences this)"
    fi
}

ensure_venv() {
    if [ ! -x "$VENV/bin/python" ]; then
        "$PYTHON" -c 'import sys; sys.exit(sys.version_info < (3, 10))' || {
            say "$PYTHON is older than 3.10; set PYTHON=python3.11 (or newer)"; exit 1; }
        say "creating $VENV with $("$PYTHON" --version)"
        "$PYTHON" -m venv "$VENV"
    fi
}

# pip without the "is ignored" warnings of index locations a machine configures but lacks
quiet_pip() {
    "$VENV/bin/pip" "$@" 2> >(grep -v "is ignored: it is neither a file nor a directory" >&2)
}

install_torch() {
    local args=(-q "$TORCH_SPEC")
    [ -n "$TORCH_INDEX_URL" ] && args+=(--index-url "$TORCH_INDEX_URL")
    if "$VENV/bin/python" -c "import torch" >/dev/null 2>&1 && [ -z "$TORCH_INDEX_URL" ]; then
        say "torch $("$VENV/bin/python" -c 'import torch; print(torch.__version__)') already present"
        return 0
    fi
    say "installing $TORCH_SPEC ${TORCH_INDEX_URL:+from $TORCH_INDEX_URL}"
    quiet_pip install "${args[@]}"
}

# The lock applies where it was made: its "# python:" line against this venv's Python.
lock_fits() {
    [ -z "$UMVS_UNLOCKED" ] && [ -f "$UMVS_LOCK" ] || return 1
    local made here
    made=$(sed -n 's/^# python: //p' "$UMVS_LOCK")
    here=$("$VENV/bin/python" -c 'import sys; print("%d.%d" % sys.version_info[:2])')
    [ "$made" = "$here" ] && return 0
    say "$UMVS_LOCK was made with Python $made, this venv has $here: resolving afresh instead"
    return 1
}

install_locked() {
    say "installing the exact versions of $UMVS_LOCK (UMVS_UNLOCKED=1 resolves afresh)"
    # --no-deps: the lock lists every package, so pip resolves nothing; no byte-compiling
    # of whole packages at install time (Python compiles what it imports, once)
    quiet_pip install -q --no-deps --no-compile -r "$UMVS_LOCK"
    quiet_pip install -q --no-deps --no-build-isolation -e .
    # a venv may hold more than the lock (packages installed by hand): report, go on;
    # the imports below fail if the lock itself lacks something
    if ! "$VENV/bin/pip" check >/dev/null 2>&1; then
        say "pip check reports unmet requirements (from packages outside $UMVS_LOCK, or a stale lock: scripts/lock.sh):"
        "$VENV/bin/pip" check >&2 || true
    fi
}

install_unlocked() {
    say "installing umvs and its dependencies (resolved afresh)"
    quiet_pip install -q -e '.[test]'
}

ensure_libusb
ensure_chromium
ensure_venv
install_torch
if lock_fits; then install_locked; else install_unlocked; fi
"$VENV/bin/python" -c "import torch, ray, mlflow, open3d, cv2, pyarrow; print('[bootstrap] ready: torch', torch.__version__, '| cuda', torch.cuda.is_available(), '| ray', ray.__version__, '| mlflow', mlflow.__version__, '| open3d', open3d.__version__)"
touch "$VENV/.installed"
