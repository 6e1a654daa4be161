"""The simulator layer: the only ManiSkill importer, executors and per-process simulators."""
