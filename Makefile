# The two commands of the README. Each runs the idempotent setup first.
.PHONY: audit test docs setup setup-test lint bench

AUDIT = -p no:cacheprovider --audit-planner cem --audit-planner-shrink-budget 8

audit: setup  ## the main job on the embedded default: the shipped set's counts, then the four shipped models audited
	.venv/bin/wmaudit show
	-.venv/bin/python -m pytest -q --tb=line $(AUDIT) --world-model=reference:rssm-lite-success-only
	-.venv/bin/python -m pytest -q --tb=line $(AUDIT) --world-model=reference:rssm-lite-pairwise-rank
	-.venv/bin/python -m pytest -q --tb=line $(AUDIT) --world-model=reference:rssm-lite-planner-robust
	-.venv/bin/python -m pytest -q --tb=line $(AUDIT) --world-model=reference:rssm-lite-planner-conservative

# --dist worksteal: a worker that runs out of tests takes half of the other's queued ones, so no long test waits in
# a busy worker's queue while the other worker idles (plain `-n 2` hands out tests in chunks it never takes back).
# env -u PYTHONDONTWRITEBYTECODE: the suite starts hundreds of Python processes (xdist workers, pytest and wmaudit
# runs, pool workers, scoring children); where the environment forbids bytecode caches (as Docker images often do),
# each of them recompiled the package and pytest re-rewrote the asserts of every plug-in's modules (Hypothesis' 78):
# 24 % of the CPU of tests/test_plugin_ci.py. The caches go to the git-ignored __pycache__/ folders and .venv/.
test: setup-test  ## the test suite (simulator and browser tests included; 2 xdist workers) and every docs page's code
	env -u PYTHONDONTWRITEBYTECODE .venv/bin/python -m pytest -n 2 --dist worksteal --durations=30 tests docs

# The docs site, offline: every warning, broken cross-reference or internal link is an error.
docs: setup  ## the docs site into docs/_build/html
	.venv/bin/python -m sphinx -W -n --keep-going -b html docs docs/_build/html

setup:
	@scripts/setup.sh

setup-test:  ## the same, plus chromium for the report's browser test
	@scripts/setup.sh --with-browser

lint: setup
	.venv/bin/ruff check src pytest_plugin tests benchmarks docs

bench: setup
	.venv/bin/python benchmarks/bench_build.py
