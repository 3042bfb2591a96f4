# The two commands of the README: `make demo` (the main job) and `make test` (the suite, what CI runs).
# `make test` also fails on any formatting difference or clippy warning. Both install what they
# need first (`make setup`): the ONNX Runtime library and the converted models, cached under
# .cache/ so that a second run does nothing. `make test` also makes sure the PostgreSQL server
# binaries exist (`make test-deps`): the tests start throwaway clusters of their own.

CACHE_DIR ?= $(if $(SA6D_CACHE_DIR),$(SA6D_CACHE_DIR),$(CURDIR)/.cache)
export SA6D_CACHE_DIR := $(CACHE_DIR)

.PHONY: setup test-deps demo test lint train-segmentor train-confidence

setup:
	@bash models/setup.sh

test-deps:
	@bash tests/install-postgres.sh

demo: setup
	cargo build --release --workspace
	./target/release/sa6d demo

test: setup test-deps
	cargo fmt --all -- --check
	cargo clippy --workspace --all-targets -- -D warnings
	SA6D_REQUIRE_MODELS=1 cargo test --workspace

lint:
	cargo clippy --workspace --all-targets -- -D warnings

# Re-trains the learned segmentor's pair model (models/segment_affinity.onnx and .json) from
# generated scenes; prints its data size, training time and held-out figures.
train-segmentor: setup
	cargo build --release -p sa6d-cli
	$(CACHE_DIR)/venv/bin/python3 models/train_segmentor.py --work $(CACHE_DIR)/train_segmentor

# Fits the answer confidence on generated scenes with present and absent objects; prints the
# held-out figures and the constants engine/confidence.rs carries.
train-confidence: setup
	cargo build --release -p sa6d-cli
	$(CACHE_DIR)/venv/bin/python3 models/train_confidence.py --work $(CACHE_DIR)/train_confidence
