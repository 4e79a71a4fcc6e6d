# Two commands do all set-up on a fresh machine: `make train` and `make test`.
# Each creates the virtual environment in .venv/ and installs what it needs.
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: test test-all lint docs lock train tensorboard venv clean

# constraints.txt pins every package to the versions the suite last passed with
# (`make lock` refreshes it from the newest releases that pyproject.toml allows).
$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[test]" -c constraints.txt
	touch $(STAMP)

venv: $(STAMP)

# Two worker processes, one test file each (pytest-xdist): XLA compiles on one core, so
# two files compiling at once use both cores of a 2-core CI machine.
test: lint
	JAX_DEFAULT_MATMUL_PRECISION=highest $(PY) -m pytest -q -n 2 --dist loadfile

# The tests marked slow too (pyproject's addopts keeps them out of `make test`: a fast
# test covers the same behaviour).
test-all: lint
	JAX_DEFAULT_MATMUL_PRECISION=highest $(PY) -m pytest -q -n 2 --dist loadfile -m ""

# ruff (format check, then lint), mypy and import-linter's layer contract, configured in
# pyproject.toml (ruff and mypy also pre-commit hooks: .pre-commit-config.yaml;
# `ruff format $(LINTED)` applies the format).
LINTED := lehpa_mjx tests experiments/scripts docs/hooks
lint: $(STAMP)
	$(PY) -m ruff format --check $(LINTED)
	$(PY) -m ruff check $(LINTED)
	$(PY) -m mypy
	$(VENV)/bin/lint-imports

# The docs site (mkdocs.yml) into site/; --strict: a broken link, anchor or repository path
# fails the build, as in tests/test_docs.py.
docs: $(STAMP)
	NO_MKDOCS_2_WARNING=1 $(PY) -m mkdocs build --strict --site-dir site

# A fresh environment from the newest allowed releases, frozen into constraints.txt; run
# `make test` on the result before committing it.
lock:
	rm -rf .venv-lock
	$(PYTHON) -m venv .venv-lock
	.venv-lock/bin/pip install --quiet --upgrade pip
	.venv-lock/bin/pip install --quiet -e ".[test]"
	{ echo "# pip constraints: the versions make installs (refresh: make lock)"; \
	  .venv-lock/bin/pip freeze --exclude-editable; } > constraints.txt
	rm -rf .venv-lock

# RESUME=<run dir> continues a run exactly where it stopped (STEP=N: from checkpoint N);
# DEVICES=N trains over N devices.
train: $(STAMP)
	JAX_DEFAULT_MATMUL_PRECISION=highest $(PY) -m lehpa_mjx.train $(if $(RESUME),--resume $(RESUME),) $(if $(STEP),--step $(STEP),) $(if $(DEVICES),--devices $(DEVICES),)

# RUN=runs/<name> (or an experiment's --out): its training curves, live. TensorBoard is
# not a dependency; the first use installs it into the venv.
tensorboard: $(STAMP)
	@test -n "$(RUN)" || { echo "usage: make tensorboard RUN=runs/<name>"; exit 2; }
	@$(PY) -c "import tensorboard" 2>/dev/null || $(PY) -m pip install --quiet tensorboard
	$(PY) -m tensorboard.main --logdir $(RUN)

clean:
	rm -rf $(VENV)
