# The two commands of the README. Each runs the idempotent setup first.
.PHONY: audit test setup lint bench

audit: setup  ## the main job on the embedded default: the shipped reference audit set's counts
	.venv/bin/wmaudit show

test: setup  ## the test suite (simulator tests included; 2 xdist workers)
	.venv/bin/python -m pytest -n 2 tests

setup:
	@scripts/setup.sh

lint: setup
	.venv/bin/ruff check src pytest_plugin tests benchmarks

bench: setup
	.venv/bin/python benchmarks/bench_build.py
