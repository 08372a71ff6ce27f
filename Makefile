# Two commands on a fresh clone: `make demo` runs the main demo, `make test` runs the tests.
# Both create the virtual environment and install the package first (once), with the exact
# versions and hashes in requirements.lock (`make lock` regenerates it from pyproject.toml).

VENV    ?= .venv
PYTHON  ?= python3
PY      := $(VENV)/bin/python
STAMP   := $(VENV)/.installed-stamp
LOCK    := requirements.lock
PIP_VERSION := 26.3.1
PIP_TOOLS_VERSION := 7.7.0
PYTEST_ARGS := -n 2 --dist loadfile -q -p no:cacheprovider -m "not soak"
export MUJOCO_GL ?= egl
export PYOPENGL_PLATFORM ?= egl

.PHONY: setup demo test lint bench clean lock test-latest test-oldest mutation soak

$(STAMP): pyproject.toml $(LOCK)
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet pip==$(PIP_VERSION)
	$(PY) -m pip install --quiet --require-hashes -r $(LOCK)
	$(PY) -m pip install --quiet --no-deps -e .
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/impact up configs/graph/wipe_demo.toml

test: $(STAMP)
	$(VENV)/bin/ruff check impact_hal tests bench tools
	$(PY) -m pytest $(PYTEST_ARGS)

lint: $(STAMP)
	$(VENV)/bin/ruff check impact_hal tests bench tools
	$(VENV)/bin/ruff format --check impact_hal tests bench tools

bench: $(STAMP)
	$(VENV)/bin/impact bench control --json

# Regenerate requirements.lock with hashes: `make lock` keeps the current pins and adds what
# pyproject.toml now needs; `make lock LOCK_UPGRADE=--upgrade` moves everything to the newest allowed.
LOCK_UPGRADE ?=
lock:
	$(PYTHON) -m venv .venv-lock
	.venv-lock/bin/pip install --quiet pip==$(PIP_VERSION) pip-tools==$(PIP_TOOLS_VERSION)
	.venv-lock/bin/pip-compile --quiet $(LOCK_UPGRADE) --extra all --generate-hashes --strip-extras \
		--unsafe-package impact-hal --no-emit-index-url --no-emit-find-links \
		--constraint lock-constraints.txt --output-file $(LOCK) pyproject.toml

# Not gating: the newest versions pyproject.toml allows (not the lock), so the next break shows here first.
test-latest:
	rm -rf .venv-latest
	$(PYTHON) -m venv .venv-latest
	.venv-latest/bin/pip install --quiet --upgrade pip
	.venv-latest/bin/pip install --quiet --upgrade --upgrade-strategy eager torch==2.13.0 -e '.[all]'
	.venv-latest/bin/python -m pip freeze | grep -iE '^(mujoco|pin|pybullet|numba|numpy|eclipse-zenoh|rerun-sdk|torch)=='
	.venv-latest/bin/python -m pytest $(PYTEST_ARGS)

# The oldest MuJoCo pyproject.toml allows, everything else from the lock.
test-oldest:
	rm -rf .venv-oldest
	$(PYTHON) -m venv .venv-oldest
	.venv-oldest/bin/pip install --quiet pip==$(PIP_VERSION)
	.venv-oldest/bin/pip install --quiet --require-hashes -r $(LOCK)
	.venv-oldest/bin/pip install --quiet --no-deps -e .
	.venv-oldest/bin/pip install --quiet mujoco==4.0.1
	.venv-oldest/bin/python -m pytest $(PYTEST_ARGS)

# Mutation testing of control/safety.py, transport/codec.py and the kernel's safety code
# (slow, tens of minutes; not part of `make test`; README "Development").
mutation: $(STAMP)
	NUMBA_DISABLE_JIT=1 $(PY) tools/mutation.py --sample 150 --seed 21

# The long fuzz soaks (codec: 3000 hypothesis examples and 100k mutated messages; controller:
# 100 target sequences on the mock, 50 on MuJoCo); `IMPACT_FUZZ_SOAK=N` sets the example count.
soak: $(STAMP)
	$(PY) -m pytest -q -p no:cacheprovider -m soak tests/test_fuzz_codec.py tests/test_fuzz_controller.py

clean:
	rm -rf $(VENV) .venv-lock .venv-latest .venv-oldest out .pytest_cache
