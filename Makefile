# Entry points, each with its own virtual environment:
#   make demo          set up, then fly the paper scenario with physics and write video + figures to out/paper
#   make test          set up with the test extras, then run the test suite
#   make wheel-check   build a wheel, install it in a fresh venv, fly it outside the repo
PYTHON ?= python3
DEMO_VENV := .venv-demo
TEST_VENV := .venv-test

.PHONY: demo test wheel-check clean

$(DEMO_VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(DEMO_VENV)
	$(DEMO_VENV)/bin/pip install -e '.[fast]'
	touch $@

$(TEST_VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(TEST_VENV)
	$(TEST_VENV)/bin/pip install -e '.[test,cluster,parquet,fast]'
	touch $@

demo: $(DEMO_VENV)/.installed
	$(DEMO_VENV)/bin/mjsim kinematic --out out/paper-kinematic
	$(DEMO_VENV)/bin/mjsim fly --out out/paper --video

test: $(TEST_VENV)/.installed
	$(TEST_VENV)/bin/python -m pytest -q

wheel-check:
	PYTHON=$(PYTHON) bash .ci/wheel_check

clean:
	rm -rf $(DEMO_VENV) $(TEST_VENV) out
