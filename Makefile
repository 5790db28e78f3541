# The two commands a new user needs:  make demo   and   make test
VENV ?= .venv
PY := $(VENV)/bin/python
export VENV

.PHONY: setup demo test test-fast lint format bench clean

#: Every Python tree the lint gate covers.
LINTED := umvs jobs labeling cluster tests bench

$(VENV)/.installed: pyproject.toml scripts/bootstrap.sh requirements/cpu.lock
	bash scripts/bootstrap.sh

setup: $(VENV)/.installed

demo: $(VENV)/.installed
	$(VENV)/bin/umvs demo

#: pytest-xdist workers of `make test` (0: one process). Two: the cluster group (the
#: session's two-node cluster and its chain) on one, the session's Ray and the rest on
#: the other; `make test TEST_WORKERS=0` runs everything in this process.
TEST_WORKERS ?= 2

test: $(VENV)/.installed
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadgroup umvs jobs cluster labeling tests

# The inner loop: no Ray, no cluster, no long fits.
test-fast: $(VENV)/.installed
	$(PY) -m pytest -q -m "not ray and not cluster and not slow" umvs jobs cluster labeling tests

# The gate every change passes: ruff (pyflakes, pycodestyle, isort, bugbear), ruff's
# formatting, mypy on the library. `make format` applies ruff's fixes and formatting.
lint: $(VENV)/.installed
	$(VENV)/bin/ruff check $(LINTED)
	$(VENV)/bin/ruff format --check $(LINTED)
	$(VENV)/bin/mypy

format: $(VENV)/.installed
	$(VENV)/bin/ruff check --fix $(LINTED)
	$(VENV)/bin/ruff format $(LINTED)

bench: $(VENV)/.installed
	$(PY) bench/synthetic.py

clean:
	rm -rf $(VENV) outputs .pytest_cache
