# Two commands do everything on a fresh machine with Python 3.11 and make:
#   make demo   - create .venv, install, run the default demo into out/
#   make test   - create .venv, install with test extras, run the test suite on the CPU backend
# Both install the versions pinned in $(LOCK) (pyproject.toml keeps the ranges): `make lock` regenerates it,
# `make test-latest` runs the suite in .venv-latest against the newest releases the ranges allow.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
LOCK := requirements/test.lock
# pytest-xdist: one worker per core (each initialises Taichi once), an idle one takes tests queued for the
# other (worksteal); --durations: the slowest tests
PYTEST_ARGS ?= -q -n auto --dist worksteal --durations=15

.PHONY: demo test test-latest lock bench mutate clean

$(BIN)/activate:
	$(PYTHON) -m venv $(VENV)

# uv installs the lock's wheels in parallel and byte-compiles them on every core: 18 s from an empty pip cache
# with the venv, against 33 s for pip (which compiles one file after another). Where uv cannot be installed or
# cannot reach the index, pip makes the same install from the same lock file.
UV_VERSION := 0.13.15
define install_locked
	( $(BIN)/python -m pip install --quiet uv==$(UV_VERSION) && \
	  $(BIN)/uv pip install --quiet --python $(BIN)/python --compile-bytecode -c $(LOCK) -e '$(1)' ) || \
	( echo "uv failed: installing with pip" && $(BIN)/python -m pip install --quiet --upgrade pip && \
	  $(BIN)/python -m pip install --quiet -c $(LOCK) -e '$(1)' )
endef

$(VENV)/.installed: pyproject.toml $(LOCK) | $(BIN)/activate
	$(call install_locked,.)
	touch $@

$(VENV)/.installed-test: pyproject.toml $(LOCK) | $(BIN)/activate
	$(call install_locked,.[test])
	touch $@ $(VENV)/.installed

demo: $(VENV)/.installed
	$(BIN)/kltaichi run scenarios/thesis_5_2_1_multi.toml --out out/thesis_5_2_1_multi

test: $(VENV)/.installed-test
	KLTAICHI_ARCH=cpu $(BIN)/python -m pytest $(PYTEST_ARGS)

# The newest releases within pyproject's ranges, in a venv of their own (nothing from the lock file)
test-latest:
	rm -rf .venv-latest
	$(PYTHON) -m venv .venv-latest
	.venv-latest/bin/python -m pip install --quiet --upgrade pip
	.venv-latest/bin/python -m pip install --quiet --upgrade --upgrade-strategy eager -e '.[test]'
	.venv-latest/bin/python -m pip list --format=freeze | grep -iE '^(taichi|numpy|scipy|osqp|h5py|matplotlib|imageio|dask|hypothesis|pytest)='
	KLTAICHI_ARCH=cpu .venv-latest/bin/python -m pytest $(PYTEST_ARGS)

# Pins every dependency, for Python 3.11 and later on every platform, from pyproject's ranges (uv's resolver)
lock: | $(BIN)/activate
	$(BIN)/python -m pip install --quiet uv==$(UV_VERSION)
	$(BIN)/uv pip compile pyproject.toml --extra test --extra sweep --universal --python-version 3.11 --quiet \
		-o $(LOCK)

bench: $(VENV)/.installed-test
	$(BIN)/kltaichi bench cells
	$(BIN)/kltaichi bench accuracy
	$(BIN)/kltaichi bench record
	$(BIN)/kltaichi bench sweep
	$(BIN)/kltaichi bench robots
	$(BIN)/kltaichi bench thesis
	$(BIN)/kltaichi bench targets
	$(BIN)/kltaichi bench run scale_500

# Mutation testing (docs/mutation.md; not part of `make test`): about two hours on 2 cores (the loop group most of it; sample it with `python tests/mutate.py --group loop --sample 4`).
mutate: $(VENV)/.installed-test
	$(BIN)/python tests/mutate.py

clean:
	rm -rf $(VENV) .venv-latest out .pytest_cache mutants mutants-work
