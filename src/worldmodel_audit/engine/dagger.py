"""The data engine in rounds (data aggregation for the scorer): train, mine fresh starts where the planners go
against the current model, retrain on everything mined so far, repeat; choose the round on the val split.

Every round mines *new* seeds (never a val/test seed or start, of the shipped set or of the set the rounds train
on), so the labels cover new starts instead of overfitting the train units' (the planner-adversarial loop's
limit). The schedule below was declared before any test figure was seen; rounds are chosen on val only.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from worldmodel_audit.core.defaults import ADVERSARIAL_REGIME, ATTACK_BUDGET, MINE_FIRST_SEED, MINE_LABELS
from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.core.fileio import write_text
from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.dataset.outputs import is_audit_set
from worldmodel_audit.engine.labeling import MineConfig, Miner, label_branches
from worldmodel_audit.evaluation.selection import trained_model_on_val
from worldmodel_audit.models.protocol import LoadedModel
from worldmodel_audit.models.spec import ModelSpec
from worldmodel_audit.models.train import TrainConfig, default_config, save, train
from worldmodel_audit.planning.attack import AttackConfig, attack, summarize
from worldmodel_audit.planning.planners import get_planner

ENGINE_SCHEDULE = (4, 8, 16, 32)  # fresh bases per task mined in each round: the cumulative labels double each round
ENGINE_PLANNERS = ("cem", "mppi", "grad")
ENGINE_STARTS = ("warm", "cold")
ROUND_CHOICE = "the lowest mean over val pFPR, val invalid selection and every (planner, start) val exploit rate"


@dataclass(frozen=True)
class EngineConfig:
    """The rounds: fresh bases per task in each, the planners and starts that mine and validate, labels per run."""

    schedule: tuple[int, ...] = ENGINE_SCHEDULE
    planners: tuple[str, ...] = ENGINE_PLANNERS
    starts: tuple[str, ...] = ENGINE_STARTS
    labels: int = MINE_LABELS
    budget: int = ATTACK_BUDGET
    first_seed: int = MINE_FIRST_SEED
    seed: int = 0

    def __post_init__(self) -> None:
        if not self.schedule or min(self.schedule) < 1:
            raise AuditError("the engine needs at least one round of at least one base per task")
        for name in self.planners:
            get_planner(name)

    def mining(self, round_: int, first_seed: int, tasks: Sequence[str]) -> MineConfig:
        return MineConfig(tuple(tasks), self.planners, self.starts, first_seed, self.schedule[round_ - 1],
                          self.labels, self.budget, seed=self.seed + round_)


@dataclass
class EngineRun:
    """Each round's checkpoint, mined set and val figures, and the round chosen on val."""

    checkpoints: list[Path] = field(default_factory=list)
    mined: list[fmt.AuditSet] = field(default_factory=list)
    val: list[dict[str, Any]] = field(default_factory=list)
    log: list[dict[str, Any]] = field(default_factory=list)
    chosen: int = 0


def val_figures(model: LoadedModel, aset: fmt.AuditSet, cfg: EngineConfig) -> dict[str, Any]:
    """A round's model on the val split only: the audit's figures and each (planner, start)'s exploit rate."""
    val = trained_model_on_val(model.model, aset, model.spec)
    rates = {}
    for name in cfg.planners:
        for start in cfg.starts:
            tried = attack(model, aset, get_planner(name), AttackConfig(start, cfg.budget, split="val", seed=cfg.seed),
                           progress=False)
            rates[f"{name}-{start}"] = summarize(tried)["metrics"]["exploit_rate"]["value"]
    val["exploit_rate"] = rates
    figures = [val["pfpr"], val["invalid_selection"], *rates.values()]
    return val | {"score": float(sum(figures) / len(figures))}


def engine_rounds(aset: fmt.AuditSet, train_cfg: TrainConfig, cfg: EngineConfig, out: str | Path,
                  workers: int = 1, progress: bool | None = None,
                  on_round: Callable[[dict[str, Any]], None] | None = None) -> EngineRun:
    """Round 0 trains on the set's train split; round r mines `schedule[r-1]` fresh bases per task against round
    r-1's model and retrains on the train split plus every mined set so far. Each round's checkpoint
    (`round<r>.safetensors`) and mined set (`mined-r<r>/`) land in `out`; resumable round by round."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    run, first_seed = EngineRun(), cfg.first_seed
    for r in range(len(cfg.schedule) + 1):
        if r:
            mined_path = out / f"mined-r{r}"
            if not is_audit_set(mined_path):
                Miner(ModelSpec(str(run.checkpoints[-1])), cfg.mining(r, first_seed, aset.env_ids), mined_path,
                      workers, progress=progress, audit_set=aset).run()  # never its own val/test units
            run.mined.append(fmt.load(mined_path))
            first_seed = 1 + max(b.seed for b in run.mined[-1].branches)
        ckpt = out / f"round{r}.safetensors"
        if not ckpt.is_file():
            result = train(aset, train_cfg, progress=progress, mined=run.mined)
            save(result, ckpt, {"engine": {"round": r, **asdict(cfg), "schedule": list(cfg.schedule),
                                           "mined_sets": [m.content_hash for m in run.mined]}})
        run.checkpoints.append(ckpt)
        run.val.append(_val(out, r, ckpt, aset, cfg))
        entry = {"round": r, "labels": sum(len(label_branches(m)) for m in run.mined), "val": run.val[-1]}
        run.log.append(entry)
        if on_round:
            on_round(entry)
    run.chosen = min(range(len(run.val)), key=lambda i: (run.val[i]["score"], i))
    return run


def _val(out: Path, r: int, ckpt: Path, aset: fmt.AuditSet, cfg: EngineConfig) -> dict[str, Any]:
    """The round's val figures, computed once (kept beside its checkpoint)."""
    path = out / f"round{r}.val.json"
    if path.is_file():
        return json.loads(path.read_text())
    val = val_figures(ModelSpec(str(ckpt)).load(), aset, cfg)
    write_text(path, json.dumps(val, indent=1))
    return val


def engine_train_config(seed: int = 0) -> TrainConfig:
    """What every round trains: RSSM-lite with the pairwise ranking loss at the settings model selection chose on
    val (`models.train.SELECTED`), on the train split plus the mined sets."""
    return replace(default_config("rssm-lite", ADVERSARIAL_REGIME), regime="pairwise-rank", seed=seed)
