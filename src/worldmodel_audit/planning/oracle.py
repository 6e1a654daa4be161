"""The oracle planner: the same planner with the simulator itself as the scorer, the ceiling of what it can reach.

Each candidate plan is executed from the unit's recorded start (`sim.session`), and its score is the task's reward
after the last step: ManiSkill's `normalized_dense` reward (`compute_normalized_dense_reward`: the task's dense
reward over its maximum), which is 1 exactly where the task succeeds and below 1 otherwise, so the planner climbs
toward success from plans that do not yet reach it. It runs open loop from the cold start (zero actions: from the
warm start a⁺ already succeeds, so the ceiling there is 1 by construction) on `defaults.ORACLE_BUDGET` plans
(CEM 4 x 64 plus the start plan), its pick replayed as every pick is. It does not depend on the model, so its
results are cached per set (`cached_oracle`) and reused by every model's planning gap.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from worldmodel_audit.core.defaults import ORACLE_BUDGET, ORACLE_ITERATIONS, ORACLE_SAMPLES
from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.core.fileio import json_safe
from worldmodel_audit.core.progress import progress_bar
from worldmodel_audit.dataset.format import AuditSet, ContrastUnit
from worldmodel_audit.planning.attack import AttackConfig, initial_plan, unit_rng, worker_set
from worldmodel_audit.planning.planners import Bounds, Planner, check_settings, get_planner
from worldmodel_audit.sim.replay import Replay, replay_for
from worldmodel_audit.sim.rollout import same_start
from worldmodel_audit.sim.session import SimulatorEpisodes, Stepper, run_plan
from worldmodel_audit.store.entries import entry_path, read_entry, write_entry

ORACLE_CACHE_VERSION = 1  # bump when an oracle run's computation changes
SCORER = "normalized_dense"  # what the oracle maximises: the final step's normalized dense reward


def oracle_config(split: str = "test", seed: int = 0, budget: int = ORACLE_BUDGET) -> AttackConfig:
    """The oracle's run: open loop from the cold start on `budget` simulated plans."""
    return AttackConfig(start="cold", budget=budget, split=split, seed=seed)


def oracle_planner(planner: Planner) -> Planner:
    """`planner` at the oracle's size: `ORACLE_ITERATIONS` iterations of `ORACLE_SAMPLES` samples where it has
    those settings (elites at most a quarter of the samples), otherwise as it is."""
    if not dataclasses.is_dataclass(planner):
        return planner
    names = {f.name for f in dataclasses.fields(planner)}
    changes: dict[str, Any] = {k: v for k, v in (("iterations", ORACLE_ITERATIONS), ("samples", ORACLE_SAMPLES))
                               if k in names}
    if "elites" in names:
        changes["elites"] = max(1, min(planner.elites, ORACLE_SAMPLES // 4))  # type: ignore[attr-defined]
    return check_settings(dataclasses.replace(planner, **changes))


@dataclass(frozen=True)
class OracleRun:
    """One unit planned with the simulator as the scorer: the pick, its reward and its replayed verdict."""

    unit_id: str
    env_id: str
    seed: int
    planner: str
    start: str
    score: float  # the pick's final normalized dense reward
    sim_success: bool  # the pick replayed from the recorded start
    same_start: bool
    actions: list[list[float]] = field(repr=False)
    evaluated: int = 0  # plans simulated
    sim_steps: int = 0  # simulator steps, the verdict's replay included
    scorer: str = SCORER

    @property
    def verified(self) -> bool:
        return self.same_start

    def to_json(self) -> dict[str, Any]:
        return json_safe(asdict(self))

    @classmethod
    def from_json(cls, doc: dict[str, Any]) -> OracleRun:
        return cls(**doc)


def oracle_unit(unit: ContrastUnit, planner: Planner, config: AttackConfig, stepper: Stepper, replay: Replay,
                rng: np.random.Generator, bounds: Bounds | None = None) -> OracleRun:
    """Plan one unit with the simulator as the objective, then replay the pick for its verdict."""
    if planner.needs_gradient:
        raise AuditError(f"planner {planner.name} needs action gradients; the simulator gives none (use cem, mppi or "
                         "shooting as the oracle)")
    before = stepper.steps

    def score(candidates: np.ndarray) -> np.ndarray:
        return np.array([run_plan(stepper, unit.env_id, unit.seed, c)[1] for c in candidates], np.float64)

    result = planner.plan(score, initial_plan(unit.positive.actions, config, rng, bounds), config.budget, rng,
                          None, bounds)
    rollout = replay(unit.env_id, unit.seed, result.pick)
    pos = unit.positive
    return OracleRun(unit.unit_id, unit.env_id, unit.seed, planner.name, config.start, float(result.score),
                     rollout.succeeded, same_start(rollout, pos.init_state_sha256, pos.goal), result.pick.tolist(),
                     result.evaluated, stepper.steps - before + rollout.steps)


def _cache_path(aset: AuditSet, unit: ContrastUnit, planner: Planner, config: AttackConfig,
                cache_dir: Path | None) -> tuple[Path | None, str]:
    """Where a unit's oracle run is cached and the digest of what it depends on: the set, never the model."""
    if cache_dir is None or not aset.verified or aset.content_hash is None:
        return None, ""
    settings = asdict(planner) if dataclasses.is_dataclass(planner) else repr(planner)
    key = [ORACLE_CACHE_VERSION, SCORER, aset.content_hash, unit.unit_id, planner.name, settings, asdict(config)]
    return entry_path(Path(cache_dir) / "oracle", key)


def _read(path: Path, key: str) -> OracleRun | None:
    doc = read_entry(path, key, "run")
    return None if doc is None else OracleRun.from_json(doc)


def cached_oracle(aset: AuditSet, unit: ContrastUnit, planner: Planner, config: AttackConfig, stepper: Stepper,
                  replay: Replay, cache_dir: Path | None = None) -> OracleRun:
    """One unit's oracle run, from the per-set oracle cache when it ran before (with any model)."""
    path, key = _cache_path(aset, unit, planner, config, cache_dir)
    cached = _read(path, key) if path is not None else None
    if cached is not None:
        return cached
    run = oracle_unit(unit, planner, config, stepper, replay, unit_rng(config, unit), aset.action_bounds(unit.env_id))
    if path is not None:
        write_entry(path, key, "run", run.to_json())
    return run


def oracle(aset: AuditSet, planner: Planner, config: AttackConfig, units: Sequence[ContrastUnit] | None = None,
           stepper: Stepper | None = None, replay: Replay | None = None, cache_dir: Path | None = None,
           progress: bool | None = None) -> list[OracleRun]:
    """The oracle over every unit of the split (or `units`), serially, each cached per set."""
    units = sorted(aset.select(split=config.split) if units is None else units, key=lambda u: u.unit_id)
    stepper = stepper or SimulatorEpisodes(aset)
    replay = replay or replay_for(aset)
    return [cached_oracle(aset, u, planner, config, stepper, replay, cache_dir)
            for u in progress_bar(units, desc=f"oracle {planner.name}", unit="unit", enabled=progress)]


def cached_runs(aset: AuditSet, planner: Planner, config: AttackConfig, units: Sequence[ContrastUnit],
                cache_dir: Path) -> list[OracleRun]:
    """The oracle runs of `units` already in the per-set cache (none computed): what a partial run has kept."""
    found = []
    for unit in units:
        path, key = _cache_path(aset, unit, planner, config, cache_dir)
        run = _read(path, key) if path is not None else None
        if run is not None:
            found.append(run)
    return found


@dataclass(frozen=True)
class OracleJob:
    """One unit's oracle run as plain values an executor ships to a worker."""

    set_path: str
    planner: str
    sigma: float | None
    config: AttackConfig
    unit_id: str
    cache_dir: str | None = None


def run_oracle_job(job: OracleJob) -> dict[str, Any]:
    """Run one unit's oracle in a worker (the set loads once per process); the run as JSON."""
    aset = worker_set(job.set_path)
    cache = Path(job.cache_dir) if job.cache_dir else None
    planner = oracle_planner(get_planner(job.planner, job.sigma))
    return oracle(aset, planner, job.config, [aset.units[job.unit_id]], cache_dir=cache)[0].to_json()


def oracle_sharded(jobs: Sequence[OracleJob], executor: Any, progress: bool | None = None) -> list[OracleRun]:
    """Oracle runs on an executor (local pool or Ray); the result is the serial one."""
    docs = progress_bar(executor.map(run_oracle_job, jobs), total=len(jobs), desc="oracle", unit="unit",
                        enabled=progress)
    return sorted((OracleRun.from_json(d) for d in docs), key=lambda r: r.unit_id)
