# Two commands do everything on a fresh machine with Python 3.11 and make:
#   make demo   - create .venv, install, run the default demo into out/
#   make test   - create .venv, install with test extras, run the test suite on the CPU backend
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: demo test bench mutate clean

$(BIN)/activate:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(VENV)/.installed: pyproject.toml | $(BIN)/activate
	$(BIN)/python -m pip install --quiet -e .
	touch $@

$(VENV)/.installed-test: pyproject.toml | $(BIN)/activate
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $@ $(VENV)/.installed

demo: $(VENV)/.installed
	$(BIN)/kltaichi run scenarios/thesis_5_2_1_multi.toml --out out/thesis_5_2_1_multi

test: $(VENV)/.installed-test
	KLTAICHI_ARCH=cpu $(BIN)/python -m pytest -q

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
	rm -rf $(VENV) out .pytest_cache mutants mutants-work
