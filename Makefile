# HOT-GP model server: set-up, the main job, tests and benchmarks.
# `make demo` and `make test` each do all set-up on a fresh machine.

PY := .venv/bin/python
STAMP := .venv/.installed
CARGO ?= cargo

.PHONY: setup build demo model-demo test test-rust test-python lint bench bench-service bench-loop bench-learner quality clean

$(STAMP): requirements-dev.txt clients/requirements-tasks.txt clients/pyproject.toml
	python3 -m venv .venv
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements-dev.txt
	touch $(STAMP)

setup: $(STAMP) build

build:
	$(CARGO) build --release --workspace

# Main job: start hotgpd on the loopback default, train HOT-GP on sparse Reacher for a
# short budget, end with the learning curve (runs/demo/learning_curve.png) and a summary.
demo: setup
	$(PY) -m hotgp demo

# The model library alone: fit on a synthetic task and show what each rollout rule does.
model-demo: setup
	./target/release/hotgp-tool demo

lint: $(STAMP)
	$(CARGO) fmt --all --check
	$(CARGO) clippy --release --workspace --all-targets -- -D warnings
	$(PY) -m ruff check tests bench clients
	$(PY) -m ruff format --check tests bench clients

test-rust:
	$(CARGO) test --release --workspace

test-python: setup
	HOTGP_TOOL=$(CURDIR)/target/release/hotgp-tool HOTGPD=$(CURDIR)/target/release/hotgpd \
		$(PY) -m pytest -q tests

test: setup lint test-rust test-python

# Benchmarks (not tests): this crate vs GPyTorch and the reference layout, as ratios.
bench: setup
	mkdir -p runs
	./target/release/hotgp-tool bench --out runs/bench_rust.json
	$(PY) bench/gpytorch_bench.py --out runs/bench_gpytorch.json
	$(PY) bench/report.py runs/bench_rust.json runs/bench_gpytorch.json
	$(PY) bench/interleaved.py --rounds 9 --out runs/bench_interleaved.json

# hotgpd over Zenoh vs the same rollout in-process (HalfCheetah sizes), as a ratio; p50/p99
# latency and the time a training loop sees for 100k rollouts per refit.
bench-service: setup
	mkdir -p runs
	$(PY) bench/service_bench.py --hotgpd $(CURDIR)/target/release/hotgpd --out runs/bench_service.json

# What the model costs the training loop: HOT-GP vs model-free SAC per real step.
bench-loop: setup
	$(PY) bench/loop_overhead.py --out runs/loop_overhead.json

# SB3 SAC vs SBX SAC: gradient steps/s in interleaved rounds (1 and 2 threads), achieved
# GFLOP/s against a float32 GEMM, then the whole loop per real step through the CLI.
bench-learner: setup
	mkdir -p runs
	$(PY) bench/learner_bench.py --out runs/bench_learner.json
	$(PY) bench/learner_bench.py --loop --out runs/bench_learner_loop.json

# Model quality on Reacher-v5 and HalfCheetah-v5 vs a skilled GPyTorch user.
quality: setup
	$(PY) bench/quality/compare.py

clean:
	$(CARGO) clean
	rm -rf .venv runs
