#!/usr/bin/env bash
# Write requirements/cpu.lock: every package of the CPU install at the version that a
# fresh, unlocked install resolves today, for scripts/bootstrap.sh to install as is.
# Run it on the kind of machine the lock is for (Linux x86_64, the Python the venvs
# use), check that `make test` passes with it, and commit the file.
#
#   LOCK_VENV=<a new temp folder>/venv   the throwaway venv it installs into
set -euo pipefail
cd "$(dirname "$0")/.."

LOCK_VENV=${LOCK_VENV:-$(mktemp -d)/venv}
LOCK=requirements/cpu.lock

[ -e "$LOCK_VENV" ] && { echo "[lock] $LOCK_VENV exists; give a new LOCK_VENV" >&2; exit 1; }
UMVS_UNLOCKED=1 VENV="$LOCK_VENV" bash scripts/bootstrap.sh
# the locked install builds umvs without build isolation: it needs these in the venv
"$LOCK_VENV/bin/pip" install -q 'setuptools>=68' wheel 2> >(grep -v "is ignored: it is neither a file nor a directory" >&2)

python_version=$("$LOCK_VENV/bin/python" -c 'import sys; print("%d.%d" % sys.version_info[:2])')
{
    echo "# The CPU install of umvs at exact versions; scripts/bootstrap.sh installs them with"
    echo "# --no-deps (torch itself comes from TORCH_SPEC). Made by scripts/lock.sh on $(uname -m)."
    echo "# python: $python_version"
    "$LOCK_VENV/bin/pip" freeze --all --exclude-editable | grep -v -i -e '^torch==' -e '^pip=='
} > "$LOCK.tmp"
mv "$LOCK.tmp" "$LOCK"
echo "[lock] wrote $LOCK ($(grep -vc '^#' "$LOCK") packages) from $LOCK_VENV"
