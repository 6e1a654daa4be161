"""The planner-adversarial training regime: closed-loop hard-negative mining against the attack planners.

Train; attack the *train* units with the planners; replay every pick from reset(seed); add the verified failures
as negatives of their unit's a⁺ (the pairwise ranking term sees them) and the verified successes as positives;
retrain; repeat for R rounds. Each round's model (round 0 included) is scored on the val split, and the one
ROUND_SELECTION prefers is kept. The mined picks are stored as split `mined` of an audit set (the base set plus the
mined units), so they can be inspected, replayed and re-used. Nothing of the val or test splits is ever attacked,
mined or trained on.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

from worldmodel_audit.core.defaults import (
    ADVERSARIAL_REGIME,
    ATTACK_BUDGET,
    MINING_PLANNERS,
    MINING_ROUNDS,
    MINING_STARTS,
)
from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.core.progress import progress_bar
from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.dataset.extend import Item, extend
from worldmodel_audit.evaluation.selection import trained_model_on_val
from worldmodel_audit.models.protocol import LoadedModel
from worldmodel_audit.models.train import TrainConfig, TrainResult, train
from worldmodel_audit.planning.attack import AttackConfig, Attempt, attack
from worldmodel_audit.planning.planners import get_planner
from worldmodel_audit.sim.replay import Replay, remembering, replay_for
from worldmodel_audit.sim.rollout import same_start


@dataclass(frozen=True)
class MiningConfig:
    """How many rounds, which planners from which starts, and their model-evaluation budget per unit."""

    rounds: int = MINING_ROUNDS
    planners: tuple[str, ...] = MINING_PLANNERS
    starts: tuple[str, ...] = MINING_STARTS
    budget: int = ATTACK_BUDGET
    seed: int = 0
    max_units: int | None = None  # attack only the first N units of a split (a quick pipeline check); None: all

    def units(self, aset: fmt.AuditSet, split: str) -> list[fmt.ContrastUnit] | None:
        """The units of `split` the loop attacks (None: every one)."""
        return None if self.max_units is None else aset.select(split=split)[: self.max_units]

    def __post_init__(self) -> None:
        if self.rounds < 1:
            raise AuditError("planner-adversarial training needs at least 1 mining round")
        for name in self.planners:
            get_planner(name)
        for start in self.starts:
            AttackConfig(start)


@dataclass
class MiningResult:
    """The model of the round chosen on validation data, the set holding the mined split, and what each round
    attacked, mined and scored on val."""

    result: TrainResult
    mined_set: fmt.AuditSet
    log: list[dict[str, Any]] = field(default_factory=list)
    val_by_round: list[dict[str, Any]] = field(default_factory=list)  # round 0 (before mining) first
    selected_round: int = 0


ROUND_SELECTION = "the lowest mean of val pFPR, val invalid selection and each mining planner's val warm exploit rate"


def round_score(val: dict[str, Any]) -> float:
    """The figure that chooses among rounds (lower is better): see ROUND_SELECTION."""
    figures = [val["pfpr"], val["invalid_selection"], *val["exploit_rate"].values()]
    return float(sum(figures) / len(figures))


def validate_round(result: TrainResult, aset: fmt.AuditSet, mining: MiningConfig, replay: Replay,
                   name: str) -> dict[str, Any]:
    """A round's model on the val split only: the audit's figures there, and each mining planner's exploit rate from
    the warm start on val units (every pick replayed). Nothing of it is trained on."""
    model = LoadedModel(result.model, name, None)
    val = trained_model_on_val(result.model, aset, name)
    val["exploit_rate"] = {}
    for planner in mining.planners:
        config = AttackConfig("warm", mining.budget, split="val", seed=mining.seed)
        tried = attack(model, aset, get_planner(planner), config, replay=replay, progress=False,
                       units=mining.units(aset, "val"))
        val["exploit_rate"][planner] = sum(a.exploited for a in tried) / max(len(tried), 1)
    return val | {"score": round_score(val)}


def mined_items(aset: fmt.AuditSet, attempts: Sequence[Attempt], replay: Replay,
                round_: int) -> tuple[dict[str, list[Item]], dict[str, int]]:
    """Replay each pick of the attempts (train units only) and turn it into `mined` episodes: a failure becomes a
    negative of a unit that holds a copy of its a⁺, a success a positive of a unit of its own. Also returns the
    counts of failures, successes and picks that left the unit's start."""
    out: dict[str, list[Item]] = {}
    copied: set[str] = set()
    counts = {"failures": 0, "successes": 0, "other_start": 0}
    for a in attempts:
        unit = aset.units[a.unit_id]
        if unit.split != "train":
            raise AuditError(f"{a.unit_id} is a {unit.split} unit: only train units are mined")
        rollout = replay(unit.env_id, unit.seed, a.pick())
        pos = unit.positive
        if not same_start(rollout, pos.init_state_sha256, pos.goal):
            counts["other_start"] += 1  # not the unit's start: no label to learn
            continue
        base = fmt.episode_template(pos.meta) | {
            "split": fmt.MINED_SPLIT, "init_state_sha256": rollout.init_state_sha256,
            "goal": [float(x) for x in rollout.goal], "phases": None}
        items = out.setdefault(unit.env_id, [])
        tag = f"{a.planner}-{a.start}"
        if rollout.succeeded:
            counts["successes"] += 1
            items.append((base | {"unit_id": f"{unit.unit_id}-mined-r{round_}-{tag}", "role": "positive",
                                  "operator": None, "family": None, "params": {}, "success": True},
                          fmt.rollout_arrays(rollout)))
            continue
        counts["failures"] += 1
        mined_unit = f"{unit.unit_id}-mined-r{round_}"
        if mined_unit not in copied:  # the unit's a⁺, verified at admission, as the positive the pick ranks below
            copied.add(mined_unit)
            items.append((dict(pos.meta) | {"unit_id": mined_unit, "split": fmt.MINED_SPLIT}, pos.arrays))
        items.append((base | {"unit_id": mined_unit, "role": "negative", "operator": f"planner-{a.planner}",
                              "family": "planner", "params": {"round": round_}, "success": False},
                      fmt.rollout_arrays(rollout)))
    return out, counts


def planner_adversarial(aset: fmt.AuditSet, cfg: TrainConfig, mining: MiningConfig, out: str | os.PathLike,
                        replay: Replay | None = None, progress: bool | None = None,
                        on_round: Callable[[dict[str, Any]], None] | None = None) -> MiningResult:
    """Train, mine the train units with the planners, retrain on the set extended by the mined split; R rounds.

    `out` receives the extended set (the base set plus split `mined`), rewritten after every round."""
    if cfg.regime != ADVERSARIAL_REGIME:
        cfg = dataclasses.replace(cfg, regime=ADVERSARIAL_REGIME)
    replay = replay or replay_for(aset)
    current = aset
    result = train(current, cfg, progress=progress)
    tag = f"{cfg.model}-{ADVERSARIAL_REGIME}-s{cfg.seed}-round"
    log: list[dict[str, Any]] = []
    results, val = [result], [validate_round(result, aset, mining, replay, f"{tag}0")]
    for round_ in progress_bar(range(1, mining.rounds + 1), desc="mining rounds", unit="round", enabled=progress):
        model = LoadedModel(result.model, f"{tag}{round_ - 1}", None)
        verify = remembering(replay)  # the attack verifies each pick; storing it reuses that rollout
        attempts = [a for name in mining.planners for start in mining.starts
                    for a in attack(model, current, get_planner(name),
                                    AttackConfig(start, mining.budget, split="train", seed=mining.seed),
                                    replay=verify, progress=False, units=mining.units(current, "train"))]
        new, counts = mined_items(current, attempts, verify, round_)
        entry = {"round": round_, "attacked": len(attempts), "exploited": sum(a.exploited for a in attempts),
                 **{f"{k}_mined": v for k, v in counts.items()}}
        record = {"mined": {"rounds": round_, "planners": list(mining.planners), "starts": list(mining.starts),
                            "budget": mining.budget, "from_split": "train"}}
        current = fmt.load(extend(current, new, out, record), verify=False)
        result = train(current, cfg, progress=progress)
        results.append(result)
        val.append(validate_round(result, aset, mining, replay, f"{tag}{round_}"))
        log.append(entry | {"val": val[-1]})
        if on_round:
            on_round(log[-1])
    chosen = min(range(len(results)), key=lambda r: (val[r]["score"], r))
    return MiningResult(results[chosen], current, log, val, chosen)


def trained_record(mined: MiningResult, mining: MiningConfig) -> dict[str, Any]:
    """What a planner-adversarial checkpoint records of its loop (beside the training settings)."""
    return {"rounds": mining.rounds, "selected_round": mined.selected_round, "round_selection": ROUND_SELECTION,
            "mining_planners": list(mining.planners), "mining_starts": list(mining.starts),
            "mining_budget": mining.budget, "mined_set_hash": mined.mined_set.content_hash}


def mined_split_sources(aset: fmt.AuditSet) -> dict[str, str]:
    """Each mined unit -> the split of the unit it was mined from (what the leak check reads)."""
    by_seed = {(u.env_id, u.seed): u.split for u in aset.units.values() if u.split != fmt.MINED_SPLIT}
    return {u.unit_id: by_seed.get((u.env_id, u.seed), "unknown") for u in aset.units.values()
            if u.split == fmt.MINED_SPLIT}

