# The two set-up commands: `make fly` and `make test`. Both build .venv when it is missing.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: fly test lint bench clean

$(STAMP): pyproject.toml
	python3 -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test,mavlink,cluster]'
	touch $(STAMP)

fly: $(STAMP)
	MUJOCO_GL=egl $(VENV)/bin/bopomdp fly

lint: $(STAMP)
	$(VENV)/bin/ruff check .

test: lint
	MUJOCO_GL=egl $(PY) -m pytest -q

bench: $(STAMP)
	MUJOCO_GL=egl $(PY) benchmarks/bench_gp.py
	MUJOCO_GL=egl $(PY) benchmarks/bench_planner.py

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
