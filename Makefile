# One command per job on a fresh machine: `make serve` runs the service on the bundled model,
# `make test` passes the tests, `make onboard MODELS=DIR NAME=NAME` turns your meshes into a served
# model (docs/own_objects.md). They create .venv/ first when it is missing.
PY      := .venv/bin/python
PIP     := .venv/bin/pip
HOST    ?= 127.0.0.1
PORT    ?= 8000
# make serve [MODEL=NAME@REF] [STORE=ROOT]; make onboard MODELS=DIR NAME=NAME [BUDGET=] [STORE=] [PROMOTE=] [ARGS=]
MODEL   ?=
STORE   ?=
BUDGET  ?= quick
PROMOTE ?= production
# Every install reads the same pins: torch/open3d in constraints.txt, the rest in the lock.
LOCK    := -c docker/constraints.txt -c docker/requirements.lock

.PHONY: install lint test test-fast serve onboard bench card lock

.venv/.installed: pyproject.toml docker/constraints.txt docker/requirements.lock
	python3 -m venv .venv
	$(PIP) install -q --upgrade pip
	# torch first and pinned: on a CPU machine this takes the CPU build from local disk instead
	# of a several-GB CUDA build.
	$(PIP) install -q -c docker/constraints.txt torch
	# dev = train (serve + icp + training) + pytest, ruff, mypy.
	$(PIP) install -q $(LOCK) -e '.[dev]'
	touch $@

install: .venv/.installed

# ruff lint and mypy, configured in pyproject.toml; .ci/run runs this before `make test`.
lint: .venv/.installed
	$(PY) -m ruff check .
	$(PY) -m ruff format --check .
	$(PY) -m mypy

# Every tier: unit, model, server, deploy, onboard (and slow), in two pytest-xdist workers (one per
# core: about half the time of one process, docs/benchmarks.md "Tests").
test: .venv/.installed
	$(PY) -m pytest -q -n 2

# The unit tier only, in two workers: under a minute on the 2-core development machine.
test-fast: .venv/.installed
	$(PY) -m pytest -q -n 2 -m "unit and not slow"

serve: .venv/.installed
	$(PY) -m service --host $(HOST) --port $(PORT) $(if $(MODEL),--model $(MODEL)) $(if $(STORE),--model-store $(STORE))

# Meshes in, a calibrated model out: render, train, calibrate, evaluate, publish NAME@k to STORE
# (default: the bundled store) and move NAME@PROMOTE. ARGS= passes more flags (--names FILE, --resume).
onboard: .venv/.installed
	$(if $(and $(MODELS),$(NAME)),,$(error usage: make onboard MODELS=DIR NAME=NAME [BUDGET=quick|standard|full] [STORE=ROOT]))
	$(PY) -m training.onboard --models $(MODELS) --name $(NAME) --budget $(BUDGET) --promote $(PROMOTE) $(if $(STORE),--store $(STORE)) $(ARGS)

# docs/model_card.md from the manifests (store + docs/model_history); a test checks it is current.
card: .venv/.installed
	$(PY) -m training.model_card

# docker/requirements.lock from the installed .venv (after `make install` and a passing `make test`).
lock: .venv/.installed
	$(PY) docker/lock.py

bench: .venv/.installed
	mkdir -p runs/bench
	$(PY) bench/sparse_conv.py --json runs/bench/sparse_conv.json
	$(PY) bench/synth.py --json runs/bench/synth.json
	$(PY) bench/registration.py --json runs/bench/registration.json
	$(PY) bench/latency.py --json runs/bench/latency.json
