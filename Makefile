# The two commands of the README: `make run` starts the station, `make test` runs the tests.
# Both do all set-up first (scripts/setup.sh: system packages, .venv, the project).
VENV ?= .venv
PY := $(VENV)/bin/python
export PYOPENGL_PLATFORM ?= egl

.PHONY: setup run test bench docs clean

setup:
	@bash scripts/setup.sh

run: setup
	$(VENV)/bin/station serve

test: setup
	$(PY) -m pytest -q $(PYTEST_ARGS)

bench: setup
	$(PY) benchmarks/catalog_build.py
	$(PY) benchmarks/sim_capture.py
	$(PY) benchmarks/measure_model.py --per-family 10

docs: setup
	$(VENV)/bin/station catalog render --out docs/catalog

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
