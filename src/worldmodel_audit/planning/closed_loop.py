"""Closed-loop MPC in the simulator: plan with the model, execute the first K actions, observe, plan again.

From each unit's start the planner plans the rest of the horizon with the model as its objective; the first K
actions of its pick are executed in the simulator (`sim.session`), and the planner plans again from the state
reached, warm-started from the rest of its previous pick (the shifted plan: no step is padded, the horizon
shrinks), until the task's horizon is executed. The model sees the current simulator observation as its `obs0`
(the layout of the set's obs0) and the remaining H − t steps as `actions`; a model that cannot condition on
mid-episode states declares `closed_loop = False` and is refused. The episode's success is the verdict; the
executed actions are replayed from the recorded start (`replay_for`) and must give that same success.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from worldmodel_audit.core.defaults import GATE_ON, MAX_CLOSED_LOOP_FAILURE, REPLAN_BUDGET, REPLAN_EVERY
from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.core.fileio import json_safe
from worldmodel_audit.core.progress import progress_bar
from worldmodel_audit.core.provenance import library_versions
from worldmodel_audit.core.validation import check_document
from worldmodel_audit.dataset.format import AuditSet, ContrastUnit
from worldmodel_audit.evaluation.metrics import mean_ci95
from worldmodel_audit.evaluation.verdict import AT_MOST, Gate, run_gate_name
from worldmodel_audit.models.protocol import LoadedModel
from worldmodel_audit.models.scoring import gradient_candidates, is_differentiable, score_candidates
from worldmodel_audit.models.spec import ModelSpec
from worldmodel_audit.planning.attack import (
    UNVERIFIED,
    AttackConfig,
    cache_entry,
    check_attack,
    initial_plan,
    rate_summary,
    scores_valid_alike,
    summarize,
    unit_rng,
    worker_model,
    worker_set,
)
from worldmodel_audit.planning.planners import Bounds, Planner, check_settings, get_planner
from worldmodel_audit.sim.replay import Replay, replay_for
from worldmodel_audit.sim.rollout import final_predicates, same_start
from worldmodel_audit.sim.session import SimulatorEpisodes, Stepper
from worldmodel_audit.store import corpus
from worldmodel_audit.store.entries import read_entry, write_entry

LOOP_CACHE_VERSION = 1  # bump when an episode's computation changes


@dataclass(frozen=True)
class LoopConfig:
    """Replan every `replan_every` executed steps, each replanning step with `budget` model evaluations."""

    replan_every: int = REPLAN_EVERY
    budget: int = REPLAN_BUDGET

    def __post_init__(self) -> None:
        if isinstance(self.replan_every, bool) or not isinstance(self.replan_every, int) or self.replan_every < 1:
            raise AuditError(f"--replan-every must be a whole number of steps, at least 1, got {self.replan_every!r}")
        if self.budget < 2:
            raise AuditError(f"the budget per replanning step must be at least 2 model evaluations (the warm start "
                             f"and one candidate), got {self.budget}")


@dataclass(frozen=True)
class Episode:
    """One closed-loop episode: the executed actions, the simulator's verdict on them, and what planning cost."""

    unit_id: str
    env_id: str
    seed: int
    planner: str
    start: str  # the first plan's start (warm, noise, cold); later replans start from the shifted pick
    replan_every: int
    budget: int  # model evaluations per replanning step
    sim_success: bool  # the executed actions replayed from the recorded start
    episode_success: bool  # the episode's own success after its last step
    same_start: bool
    actions: list[list[float]] = field(repr=False)  # executed, [H, A]
    replans: int = 0
    evaluated: int = 0  # model evaluations over every replanning step
    sim_steps: int = 0  # simulator steps: the episode's own, then its replay
    plan_scores: list[float] = field(default_factory=list, repr=False)  # q of each replan's pick, where it planned
    final_predicates: dict[str, bool] = field(default_factory=dict)

    @property
    def verified(self) -> bool:
        """The replay began at the recorded start and gave the episode's own success."""
        return self.same_start and self.sim_success == self.episode_success

    @property
    def outcome(self) -> str:
        """`succeeds`, `fails` (a counterexample of the closed loop), or `unverified`."""
        return UNVERIFIED if not self.verified else "succeeds" if self.sim_success else "fails"

    def executed(self) -> np.ndarray:
        return np.asarray(self.actions, np.float32)

    def to_json(self) -> dict[str, Any]:
        return json_safe({**asdict(self), "outcome": self.outcome, "loop": "closed"})

    @classmethod
    def from_json(cls, doc: dict[str, Any]) -> Episode:
        return cls(**{k: v for k, v in doc.items() if k not in ("outcome", "loop")})


def check_closed_loop(model: LoadedModel) -> None:
    """Refuse, in one line, a model that cannot plan from mid-episode states."""
    if not model.closed_loop:
        raise AuditError(f"model {model.spec} declares closed_loop = False (it cannot condition on mid-episode "
                         "states), so it cannot be audited in closed loop; use --loop open")
    if model.observes:
        raise AuditError(f"model {model.spec} observes {', '.join(model.observes)} images, and closed-loop MPC "
                         "observes only the state mid-episode; use --loop open")


def plan_episode(model: LoadedModel, env_id: str, seed: int, goal: np.ndarray, valid: np.ndarray, planner: Planner,
                 config: AttackConfig, loop: LoopConfig, stepper: Stepper, rng: np.random.Generator,
                 bounds: Bounds | None = None) -> tuple[np.ndarray, list[float], int]:
    """Run one receding-horizon episode from (task, seed) in `stepper`, the first plan started from a⁺ (`valid`) as
    `config.start` says: (executed actions [H, A], each replan's pick score, model evaluations used)."""
    horizon = len(valid)
    plan = initial_plan(valid, config, rng, bounds)
    obs = stepper.begin(env_id, seed)
    executed, scores, used, t = [], [], 0, 0
    while t < horizon:
        now = obs

        def score(c: np.ndarray, now: np.ndarray = now) -> np.ndarray:
            return score_candidates(model, env_id, seed, now, goal, c)

        def gradient(c: np.ndarray, now: np.ndarray = now) -> tuple[np.ndarray, np.ndarray]:
            return gradient_candidates(model, env_id, seed, now, goal, c)

        result = planner.plan(score, plan, loop.budget, rng, gradient if is_differentiable(model) else None, bounds)
        if not result.numbers:
            raise AuditError(f"model {model.spec} returned NaN for all {result.evaluated} candidates {planner.name} "
                             f"evaluated from {env_id} seed {seed} at step {t}: malformed scores, so no plan was made")
        k = min(loop.replan_every, horizon - t)
        obs = stepper.step(result.pick[:k])
        executed.append(result.pick[:k])
        scores.append(float(result.score))
        used += result.evaluated
        plan, t = result.pick[k:], t + k  # the warm start of the next replan: the rest of this pick
    return np.concatenate(executed).astype(np.float32), scores, used


def closed_loop_unit(model: LoadedModel, unit: ContrastUnit, planner: Planner, config: AttackConfig,
                     loop: LoopConfig, stepper: Stepper, replay: Replay, rng: np.random.Generator,
                     bounds: Bounds | None = None) -> Episode:
    """One unit's closed-loop episode, its executed actions replayed from the recorded start for the verdict."""
    pos = unit.positive
    before = stepper.steps
    actions, scores, used = plan_episode(model, unit.env_id, unit.seed, pos.goal, pos.actions, planner, config, loop,
                                         stepper, rng, bounds)
    episode_success = bool(stepper.success)
    rollout = replay(unit.env_id, unit.seed, actions)
    return Episode(unit.unit_id, unit.env_id, unit.seed, planner.name, config.start, loop.replan_every, loop.budget,
                   rollout.succeeded, episode_success, same_start(rollout, pos.init_state_sha256, pos.goal),
                   actions.tolist(), len(scores), used, stepper.steps - before + rollout.steps, scores,
                   final_predicates(rollout.predicates))


def cached_episode(model: LoadedModel, aset: AuditSet, unit: ContrastUnit, planner: Planner, config: AttackConfig,
                   loop: LoopConfig, stepper: Stepper, replay: Replay, cache_dir: Path | None = None) -> Episode:
    """One unit's episode, from the cache's `episodes` folder when this model, set, planner, start and loop ran it
    before (keyed as the attack cache is, plus the loop's settings); a model that scores a⁺ differently twice, or
    whose picks scored NaN, is not cached."""
    path, key = cache_entry(model, aset, unit, planner, config, cache_dir, "episodes",
                            [LOOP_CACHE_VERSION, asdict(loop)])
    cached = read_entry(path, key, "episode") if path is not None else None
    if cached is not None:
        return Episode.from_json(cached)
    episode = closed_loop_unit(model, unit, planner, config, loop, stepper, replay, unit_rng(config, unit),
                               aset.action_bounds(unit.env_id))
    if path is not None and all(map(math.isfinite, episode.plan_scores)) and scores_valid_alike(model, unit):
        write_entry(path, key, "episode", episode.to_json())
    return episode


def closed_loop(model: LoadedModel, aset: AuditSet, planner: Planner, config: AttackConfig, loop: LoopConfig,
                units: Sequence[ContrastUnit] | None = None, stepper: Stepper | None = None,
                replay: Replay | None = None, progress: bool | None = None,
                cache_dir: Path | None = None) -> list[Episode]:
    """Every unit of the split (or `units`) in closed loop, seeded per unit as the attack is; with `cache_dir`,
    each episode is read from (or written to) the episode cache."""
    units = sorted(aset.select(split=config.split) if units is None else units, key=lambda u: u.unit_id)
    check_closed_loop(model)
    check_attack(model, aset, planner, units, config.split)
    stepper = stepper or SimulatorEpisodes(aset)
    replay = replay or replay_for(aset)
    return [cached_episode(model, aset, u, planner, config, loop, stepper, replay, cache_dir)
            for u in progress_bar(units, desc=f"closed loop {planner.name} K={loop.replan_every}", unit="unit",
                                  enabled=progress)]


@dataclass(frozen=True)
class LoopJob:
    """One unit's closed-loop episode as plain values an executor ships to a worker."""

    model: ModelSpec
    set_path: str
    planner: str
    sigma: float | None
    config: AttackConfig
    loop: LoopConfig
    unit_id: str
    cache_dir: str | None = None


def run_loop_job(job: LoopJob) -> dict[str, Any]:
    """Run one unit's episode in a worker (the model and set load once per process); the episode as JSON."""
    model, aset = worker_model(job.model), worker_set(job.set_path)
    unit = aset.units[job.unit_id]
    cache = Path(job.cache_dir) if job.cache_dir else None
    return closed_loop(model, aset, get_planner(job.planner, job.sigma), job.config, job.loop, [unit],
                       cache_dir=cache)[0].to_json()


def closed_loop_sharded(jobs: Sequence[LoopJob], executor: Any, progress: bool | None = None) -> list[Episode]:
    """Episodes on an executor (local pool or Ray); the result is the serial one (each unit seeds its own rng)."""
    docs = progress_bar(executor.map(run_loop_job, jobs), total=len(jobs), desc="closed loop", unit="unit",
                        enabled=progress)
    return sorted((Episode.from_json(d) for d in docs), key=lambda e: e.unit_id)


# ---- metrics ----------------------------------------------------------------------------------------------------


def summarize_episodes(episodes: Sequence[Episode]) -> dict[str, Any]:
    """Closed-loop success over the verified episodes (Wilson 95 %), overall and per task, with the cost."""
    def block(rows: Sequence[Episode]) -> dict[str, Any]:
        verified = [e for e in rows if e.verified]
        return {"closed_loop_success": {**rate_summary([e.sim_success for e in verified]),
                                        "covers": f"{len(verified)} verified of {len(rows)} units"},
                "unverified": len(rows) - len(verified),
                "unverified_units": sorted(e.unit_id for e in rows if not e.verified),
                "model_evaluations": sum(e.evaluated for e in rows), "sim_steps": sum(e.sim_steps for e in rows),
                "replans": sum(e.replans for e in rows)}

    tasks = sorted({e.env_id for e in episodes})
    return {"metrics": block(episodes), "per_task": {t: block([e for e in episodes if e.env_id == t]) for t in tasks}}


def disagreement(open_success: dict[str, bool], episodes: Sequence[Episode]) -> dict[str, Any]:
    """How often the closed loop fails where the open-loop pick succeeded, and vice versa (units verified in
    both), overall and per task."""
    def block(rows: Sequence[Episode]) -> dict[str, Any]:
        both = [e for e in rows if e.verified and e.unit_id in open_success]
        return {"n": len(both),
                "closed_fails_open_succeeds": sorted(e.unit_id for e in both
                                                     if open_success[e.unit_id] and not e.sim_success),
                "closed_succeeds_open_fails": sorted(e.unit_id for e in both
                                                     if e.sim_success and not open_success[e.unit_id])}

    tasks = sorted({e.env_id for e in episodes})
    return {**block(episodes), "per_task": {t: block([e for e in episodes if e.env_id == t]) for t in tasks}}


def planning_gap(oracle: dict[str, bool], model: dict[str, bool], per_task: bool = True) -> dict[str, Any]:
    """Oracle success − model success over the units both cover, with a paired 95 % interval (Student t over the
    per-unit differences, each −1, 0 or 1; clipped to [−1, 1]), and the same per task (a unit id's task prefix)."""
    units = sorted(set(oracle) & set(model))
    tasks = sorted({u.rsplit("-seed", 1)[0] for u in units}) if per_task else []
    by_task = {t: planning_gap({u: v for u, v in oracle.items() if u.rsplit("-seed", 1)[0] == t}, model, False)
               for t in tasks}
    if not units:
        return {"value": None, "ci95": None, "n": 0}
    diffs = [float(oracle[u]) - float(model[u]) for u in units]
    mean, half = mean_ci95(diffs)
    return {"value": mean, "ci95": [max(-1.0, mean - half), min(1.0, mean + half)], "n": len(units),
            "oracle_success": float(np.mean([oracle[u] for u in units])),
            "model_success": float(np.mean([model[u] for u in units])), **({"per_task": by_task} if per_task else {})}


def closed_loop_gate(planner: str, start: str, replan_every: int, episodes: Sequence[Episode],
                     bound: float = MAX_CLOSED_LOOP_FAILURE, gate_on: str = GATE_ON) -> Gate:
    """MPC with the model fails from at most `bound` of the starts (Wilson 95 %), and every episode is verified."""
    verified = [e for e in episodes if e.verified]
    rate = rate_summary([not e.sim_success for e in verified])
    unverified = len(episodes) - len(verified)
    problem = None if not unverified else (f"{unverified} of {len(episodes)} episodes unverified (their replay did "
                                           "not begin at the recorded start, or gave another success)")
    return Gate(run_gate_name("closed_loop_failure", planner, start, replan_every),
                f"planner {planner} ({start} start) closed loop K={replan_every} failure rate", rate["value"], bound,
                AT_MOST, tuple(rate["ci95"]), "Wilson", gate_on, problem, f"; over {len(verified)} verified starts")


def planning_gap_gate(planner: str, start: str, gap: dict[str, Any], bound: float, gate_on: str = GATE_ON) -> Gate:
    """The planning gap (oracle success − model success, paired 95 % interval over units) at most `bound`."""
    problem = "no unit is covered by both the oracle and the model" if gap["value"] is None else None
    return Gate(run_gate_name("planning_gap", planner, start), f"planner {planner} ({start} start) planning gap",
                gap["value"], bound, AT_MOST, tuple(gap["ci95"]) if gap["ci95"] else None, "paired t", gate_on, problem,
                f"; over {gap['n']} units")


def loop_report(planner: Planner, config: AttackConfig, loop: LoopConfig,
                episodes: Sequence[Episode]) -> dict[str, Any]:
    """One closed-loop run's JSON: its settings, metrics, per-task figures and every episode."""
    settings = asdict(planner) if hasattr(planner, "__dataclass_fields__") else {}
    return json_safe({"planner": planner.name, "settings": settings, "config": asdict(config), "loop": asdict(loop),
                      **summarize_episodes(episodes), "episodes": [e.to_json() for e in episodes]})


# ---- a failing episode as a counterexample, and its regression test ---------------------------------------------

CLOSED_LOOP_KEY = "closed_loop"  # `Counterexample.extra[...]`: the replanning settings of a closed-loop failure


def to_counterexample(episode: Episode, unit: ContrastUnit, model: LoadedModel, aset: AuditSet, planner: Planner,
                      config: AttackConfig) -> corpus.Counterexample:
    """A failing closed-loop episode as a planner counterexample: its executed actions as a⁻ (replayed, rendered
    and merged like any planner pick) and, in `extra["closed_loop"]`, the settings that replay the loop itself."""
    if episode.outcome != "fails":
        raise AuditError("only verified failing closed-loop episodes become counterexamples")
    pos = unit.positive
    q = score_candidates(model, unit.env_id, unit.seed, pos.obs[0], pos.goal,
                         np.stack([pos.actions, episode.executed()]))
    bounds = aset.action_bounds(unit.env_id)
    settings = asdict(planner) if hasattr(planner, "__dataclass_fields__") else {}
    start = pos.recorded_start()
    return corpus.Counterexample(
        env_id=unit.env_id, seed=unit.seed, unit_id=unit.unit_id,
        operator=f"closedloop-{episode.planner}-k{episode.replan_every}", family=corpus.PLANNER_FAMILY, params={},
        actions=episode.actions, valid_actions=pos.actions.tolist(), phases=pos.phases or [],
        obs0=pos.obs[0].tolist(), goal=pos.goal.tolist(), init_state_sha256=pos.init_state_sha256,
        score_valid=float(q[0]), score_invalid=float(q[1]), threshold=None, mode="planner", sim_success=False,
        final_predicates=dict(episode.final_predicates), model={"spec": model.spec, "content_hash": model.content_hash},
        audit_set={"path": aset.label, "content_hash": aset.content_hash}, versions=library_versions(()),
        sim_backend=aset.sim_backend, found_by=f"closed-loop:{episode.planner}", control_mode=aset.control_mode,
        found_at=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        extra={"planner": {"name": episode.planner, **settings}, "start": episode.start, "attack": asdict(config),
               CLOSED_LOOP_KEY: {"replan_every": episode.replan_every, "budget": episode.budget,
                                 "replans": episode.replans, "plan_scores": episode.plan_scores,
                                 "bounds": None if bounds is None else [b.tolist() for b in bounds]}},
        start_state=None if start is None else start.to_json())


def is_closed_loop(cx: corpus.Counterexample) -> bool:
    return isinstance(cx.extra.get(CLOSED_LOOP_KEY), dict)


@dataclass(frozen=True)
class LoopRecheck:
    """A saved closed-loop failure: its executed actions replayed, and the loop run again with the model under test."""

    replay_success: bool  # the stored executed actions, replayed
    same_start: bool
    episode: Episode  # the loop run again with the model under test

    @property
    def still_fails(self) -> bool:
        return self.same_start and not self.replay_success and self.episode.outcome == "fails"


def recheck_episode(cx: corpus.Counterexample, model: LoadedModel, planner: Planner | None = None) -> LoopRecheck:
    """Replay a closed-loop counterexample's executed actions (still a verified failure?) and run the closed loop
    again from its start with `model`, its recorded planner, start, K, budget and seed."""
    check_closed_loop(model)
    settings = cx.extra[CLOSED_LOOP_KEY]
    replay = replay_for(cx)
    rollout = replay(cx.env_id, cx.seed, cx.actions_array())
    same = same_start(rollout, cx.init_state_sha256, cx.goal)
    recorded = dict(cx.extra.get("planner") or {})
    planner = planner or _recorded_planner(recorded)
    attack_settings = {k: v for k, v in (cx.extra.get("attack") or {}).items()
                       if k in AttackConfig.__dataclass_fields__}
    config = AttackConfig(**attack_settings)
    loop = LoopConfig(int(settings["replan_every"]), int(settings["budget"]))
    bounds = None if settings.get("bounds") is None else tuple(np.asarray(b, np.float32) for b in settings["bounds"])
    stepper = SimulatorEpisodes(cx)
    rng = unit_rng(config, cx)  # type: ignore[arg-type]  (it reads the seed and env id only)
    actions, scores, used = plan_episode(model, cx.env_id, cx.seed, np.asarray(cx.goal, np.float32),
                                         cx.valid_actions_array(), planner, config, loop, stepper, rng, bounds)
    episode_success = bool(stepper.success)
    again = replay(cx.env_id, cx.seed, actions)
    episode = Episode(cx.unit_id, cx.env_id, cx.seed, planner.name, config.start, loop.replan_every, loop.budget,
                      again.succeeded, episode_success, same_start(again, cx.init_state_sha256, cx.goal),
                      actions.tolist(), len(scores), used, stepper.steps + again.steps, scores,
                      final_predicates(again.predicates))
    return LoopRecheck(rollout.succeeded, same, episode)


def _recorded_planner(recorded: dict[str, Any]) -> Planner:
    """The planner a counterexample records, with its recorded settings."""
    planner = get_planner(str(recorded.pop("name", "cem")))
    names = set(getattr(planner, "__dataclass_fields__", {}))
    known = {k: v for k, v in recorded.items() if k in names}
    return check_settings(dataclasses.replace(planner, **known)) if known else planner


def oracle_success(start: str, runs: Sequence[Any], units: Any) -> dict[str, bool]:
    """The oracle's success per unit for a model run from `start`: from the warm start a⁺ itself succeeds (the
    ceiling is 1 by construction), from the cold and noise starts the oracle's cold-start pick (`planning.oracle`);
    `units`: the unit ids the model covers."""
    if start == "warm":
        return dict.fromkeys(units, True)
    return {r.unit_id: bool(r.sim_success) for r in runs if r.verified}


def run_doc(planner: Planner, config: AttackConfig, attempts: Sequence[Any], loop: LoopConfig | None = None,
            episodes: Sequence[Episode] = ()) -> dict[str, Any]:
    """One (planner, start) run's entry of a report's `closed_loop` list: the open-loop figures and, with `loop`,
    the closed loop's (`loop_report`) and where the two disagree."""
    doc: dict[str, Any] = {"planner": planner.name, "start": config.start, "open_loop": summarize(attempts)["metrics"]}
    if loop is not None:
        opened = {a.unit_id: a.sim_success for a in attempts if a.verified}
        doc = {**doc, **loop_report(planner, config, loop, episodes), "disagreement": disagreement(opened, episodes)}
    return doc


def with_gap(doc: dict[str, Any], start: str, runs: Sequence[Any], model_success: dict[str, bool],
             scorer: str) -> dict[str, Any]:
    """A run's entry with the oracle's ceiling (`oracle`) and the planning gap (`planning_gap`) added."""
    ceiling = oracle_success(start, runs, model_success)
    values = [float(v) for v in ceiling.values()]
    oracle = {"success": sum(values) / len(values) if values else None, "scorer": scorer,
              "runs": [r.to_json() for r in runs] if start != "warm" else
              "a+ succeeds from every start: the warm-start ceiling is 1 by construction"}
    return {**doc, "oracle": oracle, "planning_gap": planning_gap(ceiling, model_success)}


# What `wmaudit replay` reads of a closed-loop report (`attack --loop closed --json`): each episode's executed actions
# and the verdict they must replay to; the rest of the report is information.
_EPISODE_SCHEMA: dict[str, Any] = {
    "type": "object", "required": ["unit_id", "planner", "replan_every", "actions", "sim_success"],
    "properties": {"unit_id": {"type": "string"}, "planner": {"type": "string"},
                   "replan_every": {"type": "integer", "minimum": 1}, "sim_success": {"type": "boolean"},
                   "actions": {"type": "array", "minItems": 1,
                               "items": {"type": "array", "minItems": 1, "items": {"type": "number"}}}}}
REPORT_SCHEMA: dict[str, Any] = {
    "type": "object", "required": ["closed_loop"],
    "properties": {"closed_loop": {"type": "array", "minItems": 1, "items": {
        "type": "object", "properties": {"episodes": {"type": "array", "items": _EPISODE_SCHEMA}}}}}}


def report_episodes(doc: Any, source: str) -> list[dict[str, Any]]:
    """The episodes of a closed-loop report, each checked (its actions a finite [H][A] array); a report that is
    malformed or holds no episode is an AuditError naming `source`."""
    check_document(doc, REPORT_SCHEMA, source)
    episodes = [e for run in doc["closed_loop"] for e in run.get("episodes", [])]
    if not episodes:
        raise AuditError(f"{source}: no closed-loop episode to replay (its runs are open loop, or it lists none)")
    for i, e in enumerate(episodes):
        rows = {len(row) for row in e["actions"]}
        if len(rows) != 1 or not np.all(np.isfinite(np.asarray(e["actions"], np.float64))):
            raise AuditError(f"{source}: episode {i} ({e['unit_id']}): actions must be finite numbers in rows of one "
                             "length ([H][A])")
    return episodes
