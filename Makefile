# The two commands for a fresh machine:  `make demo`  and  `make test`.
SHELL := /bin/bash
PY := .venv/bin/python

.PHONY: setup demo test lint bench clean

setup:
	@bash scripts/bootstrap.sh

demo: setup
	@source scripts/ros_env.sh && $(PY) -m offroad_vla_training.demo $(DEMO_ARGS)

test: setup
	@source scripts/ros_env.sh && $(PY) -m flake8 && $(PY) -m pytest -q $(PYTEST_ARGS)

lint: setup
	@$(PY) -m flake8

bench: setup
	@source scripts/ros_env.sh && for b in benchmarks/bench_*.py; do echo "== $$b"; $(PY) $$b || exit 1; done

clean:
	rm -rf build install log demo_output
