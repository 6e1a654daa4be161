"""Training the reference models on an audit set's train split, under the paper's four regimes.

Regimes are cumulative: `success-only` (successful rollouts), `random-fail` (+ train-only random failures as
classification negatives), `action-interv` (+ paired negatives as classification negatives), `pairwise-rank`
(+ the margin ranking loss over verified (positive, paired negative) pairs). Only the train split is used;
thresholds are chosen later, on validation positives only.
"""

from __future__ import annotations

import dataclasses
import random
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from worldmodel_audit.core.defaults import (
    ADVERSARIAL_REGIME,
    ATTACK_BUDGET,
    CONSERVATIVE_CHECK_EVERY,
    CONSERVATIVE_CHECK_STARTS,
    CONSERVATIVE_MARGIN,
    CONSERVATIVE_MAX_STEPS,
    CONSERVATIVE_REFRESH_EVERY,
    CONSERVATIVE_REGIME,
    CONSERVATIVE_TARGET,
    MODELS,
    SOURCE_CONTROL_MODE,
    TRAIN_REGIMES,
)
from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.core.progress import progress_bar
from worldmodel_audit.core.threads import one_torch_thread
from worldmodel_audit.core.validation import check_seed
from worldmodel_audit.dataset.format import MINED_SPLIT, AuditSet, Branch
from worldmodel_audit.models import checkpoint, conservative, losses, plan_prior
from worldmodel_audit.models.layout import TaskLayout
from worldmodel_audit.models.registry import all_architectures

DEFAULTS: dict[str, dict[str, Any]] = {"gru": {"steps": 400}, "rssm-lite": {"steps": 600, "hidden": 64}}

# Model selection on the validation split (`wmaudit select`, evaluation/selection.py), declared before any of its
# figures were seen: every combination below trains RSSM-lite pairwise-rank (the planner-adversarial loop's first
# model) and is scored on val only. The chosen point, with its log in benchmarks/results/selection.md, is what the
# planner-adversarial regime trains with; the paper's four regimes keep DEFAULTS, fixed before any figure.
SELECTION_GRID: dict[str, tuple[Any, ...]] = {"steps": (400, 600), "hidden": (64, 128), "lambda_pair": (1.0, 4.0)}
SELECTION_MODEL, SELECTION_REGIME = "rssm-lite", "pairwise-rank"
SELECTED: dict[str, Any] = {"steps": 600, "hidden": 64, "lambda_pair": 4.0}  # val pFPR 0.153 (shipped settings: 0.374)
REGIME_DEFAULTS: dict[tuple[str, str], dict[str, Any]] = {(SELECTION_MODEL, ADVERSARIAL_REGIME): SELECTED,
                                                           (SELECTION_MODEL, CONSERVATIVE_REGIME): SELECTED}
RANKED = ("pairwise-rank", ADVERSARIAL_REGIME, CONSERVATIVE_REGIME)  # the regimes with the paired ranking term


@dataclass(frozen=True)
class TrainConfig:
    model: str = "rssm-lite"
    regime: str = "pairwise-rank"
    seed: int = 0
    steps: int = 300
    batch_size: int = 64
    lr: float = 1e-3
    hidden: int = 128
    latent: int = 16
    lambda_cls: float = 1.0
    lambda_pair: float = 1.0
    margin: float = 1.0
    kl_scale: float = 0.1
    holdout_operators: tuple[str, ...] = ()
    # planner-conservative: `steps` of the paired terms, then the conservative term until the stopping rule holds
    lambda_cons: float = 1.0
    cons_margin: float = CONSERVATIVE_MARGIN
    check_every: int = CONSERVATIVE_CHECK_EVERY
    refresh_every: int = CONSERVATIVE_REFRESH_EVERY
    max_steps: int = CONSERVATIVE_MAX_STEPS
    target_exploit: float = CONSERVATIVE_TARGET
    cons_batch: int = 16  # starts whose picks each step's conservative term sees (redrawn at every refresh)
    check_starts: int = CONSERVATIVE_CHECK_STARTS  # train starts each check plans from (a fixed random sample)
    check_budget: int = ATTACK_BUDGET  # each check planner's model evaluations per start
    sim_check: bool = True  # each check replays the picks that beat a⁺ (False: every such pick counts)
    plan_prior: bool = True  # the model scores within a GP trust region around the train a⁺
    held_out_prior: bool = True  # the conservative phase plans within each train start's leave-one-out ball

    def __post_init__(self) -> None:
        if self.model not in MODELS:
            raise AuditError(f"unknown model {self.model!r}; choose from {', '.join(MODELS)}")
        if self.regime not in TRAIN_REGIMES:
            raise AuditError(f"unknown regime {self.regime!r}; choose from {', '.join(TRAIN_REGIMES)}")
        check_seed(self.seed)
        counts = (self.check_every, self.refresh_every, self.check_starts, self.cons_batch)
        if self.regime == CONSERVATIVE_REGIME and (min(counts) < 1 or self.check_budget < 20
                                                   or self.max_steps < self.steps):
            raise AuditError(f"the conservative schedule needs check and refresh intervals, check starts and a "
                             f"conservative batch of at least 1, a check budget of at least 20 and max_steps "
                             f"({self.max_steps}) at least steps ({self.steps})")


def default_config(model: str, regime: str) -> TrainConfig:
    """The settings the shipped checkpoints were trained with: DEFAULTS (fixed before any figure), and for the
    planner-adversarial regime the point model selection chose on validation data."""
    settings = DEFAULTS.get(model, {}) | REGIME_DEFAULTS.get((model, regime), {})
    return TrainConfig(model=model, regime=regime, **settings)


def layout_of(aset: AuditSet) -> TaskLayout:
    first = {}
    for b in aset.branches:
        first.setdefault(b.env_id, b)
    tasks = tuple(first)
    widths = {first[t].actions.shape[-1] for t in tasks}
    if len(widths) != 1:
        raise AuditError(f"{aset.label}: its tasks' actions differ in width ({sorted(widths)}); train on one mode")
    return TaskLayout(tasks, tuple(first[t].obs.shape[-1] for t in tasks),
                      tuple(tuple(sorted(first[t].predicates)) for t in tasks), action_dim=widths.pop())


def check_mined(mined: AuditSet, layout: TaskLayout, held: Sequence[AuditSet] = (),
                excluded: Sequence[AuditSet] = ()) -> None:
    """A mined set trains a model of `layout` only with tasks and actions it knows, and none of its mined branches
    shares a seed or a start with a val/test unit of a `held` set (data the model is audited on) or with any unit
    of an `excluded` set."""
    other = sorted(set(mined.env_ids) - set(layout.tasks))
    if other:
        raise AuditError(f"{mined.label} holds tasks the training set lacks: {', '.join(other)}")
    widths = {b.actions.shape[-1] for b in mined.branches}
    if widths - {layout.action_dim}:
        raise AuditError(f"{mined.label}: its actions are {sorted(widths)} wide, the model's {layout.action_dim}")
    audited: dict[Any, str] = {}  # (task, seed) and start hash -> the val/test unit that holds it
    for aset, splits in [*((a, ("val", "test")) for a in held), *((a, None) for a in excluded)]:
        for u in aset.units.values():
            if splits is None or u.split in splits:
                audited[(u.env_id, u.seed)] = audited[u.positive.init_state_sha256] = \
                    f"{u.split} unit {u.unit_id} of {aset.label}"
    clash = [b for b in mined.branches if b.split == MINED_SPLIT
             and ((b.env_id, b.seed) in audited or b.init_state_sha256 in audited)]  # found/mined units too
    if clash:
        first = clash[0]
        where = audited.get((first.env_id, first.seed)) or audited[first.init_state_sha256]
        raise AuditError(f"{mined.label}: {len(clash)} mined branch(es) share a seed or start with data the model "
                         f"is audited on (first: {first.unit_id}, seed {first.seed}: {where}); mine fresh starts "
                         "(wmaudit mine skips val/test seeds)")


@dataclass
class Tensors:
    """Padded training tensors for a list of branches."""

    task: torch.Tensor
    obs: torch.Tensor  # [N, H+1, W] raw, padded
    goal: torch.Tensor
    actions: torch.Tensor
    predicates: torch.Tensor  # [N, H, P] union layout
    success: torch.Tensor  # [N] final label
    obs_mask: torch.Tensor  # [N, W]
    pred_mask: torch.Tensor  # [N, P]
    pairs: torch.Tensor = field(default_factory=lambda: torch.zeros(0, 2, dtype=torch.long))

    def __len__(self) -> int:
        return int(self.task.shape[0])


def tensors(branches: Sequence[Branch], layout: TaskLayout, with_predicates: bool = True) -> Tensors:
    names = layout.predicate_names
    width = layout.obs_width
    n = len(branches)
    obs = np.zeros((n, layout.horizon + 1, width), np.float32)
    preds = np.zeros((n, layout.horizon, len(names)), np.float32)
    for i, b in enumerate(branches):
        obs[i, :, : b.obs.shape[-1]] = b.obs
        if with_predicates:
            for name, values in b.predicates.items():
                preds[i, :, names.index(name)] = values
    task = np.array([layout.task_index(b.env_id) for b in branches])
    return Tensors(task=torch.from_numpy(task), obs=torch.from_numpy(obs),
                   goal=torch.from_numpy(np.stack([b.goal for b in branches])),
                   actions=torch.from_numpy(np.stack([b.actions for b in branches])),
                   predicates=torch.from_numpy(preds),
                   success=torch.tensor([float(b.success) for b in branches]),
                   obs_mask=torch.from_numpy(layout.obs_mask()[task]).float(),
                   pred_mask=torch.from_numpy(layout.predicate_mask()[task]).float())


def regime_branches(aset: AuditSet, regime: str, holdout: Sequence[str] = (),
                    mined: Sequence[AuditSet] = ()) -> list[Branch]:
    """The branches a regime learns from: the train split's, for planner-adversarial also the `mined` split
    (planner picks on train units, replayed: failures as negatives of a⁺, successes as positives), and every
    branch of the `mined` sets (`wmaudit mine`: fresh starts, labelled where the planners go)."""
    roles = {"success-only": {"positive"}, "random-fail": {"positive", "random_failure"}}.get(
        regime, {"positive", "random_failure", "negative"})
    splits = {"train", MINED_SPLIT} if regime == ADVERSARIAL_REGIME else {"train"}
    own = [b for b in aset.branches if b.split in splits and b.role in roles and b.operator not in holdout]
    return own + [b for m in mined for b in m.branches if b.split == MINED_SPLIT and b.role in roles]


def pair_indices(branches: Sequence[Branch]) -> torch.Tensor:
    """(positive, paired negative) index pairs within the same unit."""
    pos = {b.unit_id: i for i, b in enumerate(branches) if b.role == "positive"}
    pairs = [(pos[b.unit_id], i) for i, b in enumerate(branches) if b.role == "negative" and b.unit_id in pos]
    return torch.tensor(pairs, dtype=torch.long).reshape(-1, 2)


def _obs_statistics(data: Tensors, layout: TaskLayout) -> tuple[np.ndarray, np.ndarray]:
    mean = np.zeros((len(layout.tasks), layout.obs_width), np.float32)
    std = np.ones_like(mean)
    for t in range(len(layout.tasks)):
        rows = data.obs[data.task == t].reshape(-1, layout.obs_width).numpy()
        if len(rows):
            mean[t], std[t] = rows.mean(0), rows.std(0)
    return mean, std


def _cat(parts: Sequence[Tensors]) -> Tensors:
    return Tensors(*(torch.cat([getattr(p, f) for p in parts]) for f in
                     ("task", "obs", "goal", "actions", "predicates", "success", "obs_mask", "pred_mask")))


def loss_terms(model: Any, cfg: TrainConfig, batch: Tensors, pair_batch: tuple[Tensors, Tensors] | None
               ) -> dict[str, torch.Tensor]:
    """Each term of L for one minibatch (the pair term only in the pairwise-rank regime).

    Open-loop rollouts of the batch and of the pair members run as one batched call.
    """
    n = len(batch)
    target = model.adapter.normalise(batch.obs[:, 1:], batch.task)
    terms: dict[str, torch.Tensor] = {}
    if cfg.model == "gru":
        both = _cat([batch, *pair_batch]) if pair_batch is not None else batch
        out = model(both.task, both.obs[:, 0], both.goal, both.actions)
        terms["dyn"] = losses.masked_mse(out["obs_pred"][:n], target, batch.obs_mask)
        terms["cls"] = losses.success_bce(out["success_logit"][:n], batch.success)
    else:
        # Rows: the batch open-loop, the pair members open-loop, then the batch again filtered on posteriors.
        both = _cat([batch, *(pair_batch or ()), batch])
        filtered = torch.arange(len(both)) >= len(both) - n
        out = model.rollout(both.task, both.obs[:, 0], both.goal, both.actions, obs=both.obs, filtered=filtered)
        post = {k: out[k][-n:] for k in ("obs_pred", "predicate_logits", "success_logit")}
        terms["dyn"] = (losses.masked_mse(post["obs_pred"], target, batch.obs_mask)
                        + cfg.kl_scale * losses.balanced_kl(out["posteriors"], out["priors"])
                        + losses.masked_bce(post["predicate_logits"], batch.predicates, batch.pred_mask)
                        + losses.masked_bce(out["predicate_logits"][:n], batch.predicates, batch.pred_mask))
        terms["cls"] = 0.5 * (losses.success_bce(out["success_logit"][:n], batch.success)
                              + losses.success_bce(post["success_logit"], batch.success))
    if pair_batch is not None:
        k = len(pair_batch[0])
        z = out["success_logit"][n:n + 2 * k]
        terms["pair"] = losses.pair_margin(z[:k], z[k:], cfg.margin)
    return terms


def _take(data: Tensors, idx: torch.Tensor) -> Tensors:
    return Tensors(*(getattr(data, f)[idx] for f in ("task", "obs", "goal", "actions", "predicates", "success",
                                                     "obs_mask", "pred_mask")))


def seed_everything(seed: int) -> torch.Generator:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    return torch.Generator().manual_seed(seed)


@dataclass
class TrainResult:
    model: Any
    config: TrainConfig
    history: list[dict[str, float]]
    seconds: float
    stopping: dict[str, Any] | None = None  # planner-conservative: steps taken, converged, the last proxy check

    @property
    def steps(self) -> int:
        """Optimiser steps taken (the conservative regime's are set by its stopping rule)."""
        return int(self.stopping["steps"]) if self.stopping else self.config.steps


def train(aset: AuditSet, cfg: TrainConfig, progress: bool | None = None,
          mined: Sequence[AuditSet] = ()) -> TrainResult:
    """Train one model deterministically (for a seed, on this machine) on the set's train split (and the `mined`
    sets' labels).

    Runs on one torch thread: these models are small enough that extra threads only add overhead (and two
    training processes on two cores slowed each other down tenfold with the default thread count).
    """
    with one_torch_thread():
        return _train(aset, cfg, progress, mined)


@dataclass
class Run:
    """One training run's state: the model, its optimiser, the data and pairs, the rng and the history."""

    model: Any
    opt: torch.optim.Optimizer
    cfg: TrainConfig
    data: Tensors
    pairs: torch.Tensor
    gen: torch.Generator
    history: list[dict[str, Any]] = field(default_factory=list)

    def step(self, extra: dict[str, torch.Tensor] | None = None) -> None:
        """One Adam step on a minibatch's terms (plus `extra` terms, weighted λ_cons)."""
        cfg, data, pairs, gen = self.cfg, self.data, self.pairs, self.gen
        idx = torch.randint(len(data), (min(cfg.batch_size, len(data)),), generator=gen)
        pair_batch = None
        if len(pairs):
            p = pairs[torch.randint(len(pairs), (min(cfg.batch_size, len(pairs)),), generator=gen)]
            pair_batch = (_take(data, p[:, 0]), _take(data, p[:, 1]))
        terms = loss_terms(self.model, cfg, _take(data, idx), pair_batch) | (extra or {})
        loss = terms["dyn"] + cfg.lambda_cls * terms["cls"] + cfg.lambda_pair * terms.get("pair", torch.zeros(()))
        loss = loss + cfg.lambda_cons * terms.get("cons", torch.zeros(()))
        self.opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), 10.0)
        self.opt.step()
        self.history.append({k: float(v.detach()) for k, v in terms.items()} | {"loss": float(loss.detach())})


def _train(aset: AuditSet, cfg: TrainConfig, progress: bool | None, mined: Sequence[AuditSet] = ()) -> TrainResult:
    gen = seed_everything(cfg.seed)
    layout = layout_of(aset)
    for m in mined:
        check_mined(m, layout, (aset,))
    if cfg.regime == CONSERVATIVE_REGIME and (aset.control_mode or SOURCE_CONTROL_MODE) != SOURCE_CONTROL_MODE:
        raise AuditError(f"{aset.label}: the {CONSERVATIVE_REGIME} regime plans in the tasks' own control mode "
                         f"({SOURCE_CONTROL_MODE}), not {aset.control_mode}")
    branches = regime_branches(aset, cfg.regime, cfg.holdout_operators, mined)
    data = tensors(branches, layout)
    pairs = pair_indices(branches) if cfg.regime in RANKED else torch.zeros(0, 2, dtype=torch.long)
    model_config = {"layout": layout.to_json(), "hidden": cfg.hidden, "latent": cfg.latent,
                    **({"control_mode": aset.control_mode} if aset.control_mode else {})}
    model = all_architectures()[cfg.model](model_config)
    model.adapter.set_statistics(*_obs_statistics(data, layout))
    return _fit(model, aset, cfg, branches, data, pairs, gen, progress)


def continue_conservative(model: Any, aset: AuditSet, cfg: TrainConfig, progress: bool | None = None) -> TrainResult:
    """The planner-conservative phase alone, on an already trained reference `model` (e.g. a checkpoint of this
    regime that stopped at its cap): up to `cfg.max_steps` steps of the conservative term and its checks, with a
    fresh optimiser (`cfg.steps` is not used)."""
    gen = seed_everything(cfg.seed)
    branches = regime_branches(aset, CONSERVATIVE_REGIME, cfg.holdout_operators)
    data = tensors(branches, model.adapter.layout)
    model.train()
    return _fit(model, aset, dataclasses.replace(cfg, regime=CONSERVATIVE_REGIME, steps=0), branches, data,
                pair_indices(branches), gen, progress)


def _fit(model: Any, aset: AuditSet, cfg: TrainConfig, branches: Sequence[Branch], data: Tensors,
         pairs: torch.Tensor, gen: torch.Generator, progress: bool | None) -> TrainResult:
    """`cfg.steps` of the regime's terms, then for planner-conservative its conservative phase."""
    run, start = Run(model, torch.optim.Adam(model.parameters(), lr=cfg.lr), cfg, data, pairs, gen), time.perf_counter()
    for _ in progress_bar(range(cfg.steps), desc=f"train {cfg.model} {cfg.regime} s{cfg.seed}", unit="step",
                          enabled=progress):
        run.step()
    stopping = None
    if cfg.regime == CONSERVATIVE_REGIME:
        positives = [i for i, b in enumerate(branches) if b.role == "positive"]
        starts = _take(data, torch.tensor(positives, dtype=torch.long))
        if cfg.plan_prior and getattr(model, "plan_prior", None) is None:
            model.attach_plan_prior(fit_plan_prior(starts, model.adapter.layout))
        verify = simulator_check(aset, [branches[i] for i in positives]) if cfg.sim_check else None
        stopping = _conservative(run, starts, progress, verify)
    model.eval()
    return TrainResult(model, cfg, run.history, time.perf_counter() - start, stopping)


def _logit_fn(model: Any, starts: Tensors, rows: torch.Tensor,
              balls: conservative.Balls | None) -> conservative.LogitFn:
    """The model's logit from the starts `rows` (within their `balls`, when given)."""
    picked = None if balls is None else (balls[0][rows], balls[1][rows])
    return conservative.model_logit_fn(model, starts.task[rows], starts.obs[rows, 0], starts.goal[rows], picked)


def held_out_balls(model: Any, starts: Tensors) -> conservative.Balls | None:
    """Each training start's leave-one-out trust region under the model's plan prior (None: it has none), which
    must have been fitted on exactly these starts."""
    prior = getattr(model, "plan_prior", None)
    if prior is None:
        return None
    features = plan_prior.start_features(starts.obs[:, 0], starts.goal)
    for i, task_prior in enumerate(prior.tasks):
        mine = features[starts.task == i]
        if task_prior.x.shape[0] and (len(mine) != task_prior.x.shape[0] or not torch.allclose(
                (mine - task_prior.mean) * task_prior.inv_scale, task_prior.x)):
            raise AuditError("the model's plan prior was fitted on other training starts than these; train it "
                             "afresh on this set (or pass the same --mined sets)")
    return prior.held_out(starts.task)


def fit_plan_prior(starts: Tensors, layout: TaskLayout) -> plan_prior.PlanPrior:
    """The GP trust region over the verified-successful plans of the training starts, one per task."""
    features = plan_prior.start_features(starts.obs[:, 0], starts.goal)
    per_task = [plan_prior.Starts(features[starts.task == i], starts.actions[starts.task == i])
                for i in range(len(layout.tasks))]
    return plan_prior.fit(per_task, features.shape[1], layout.horizon * layout.action_dim)


Verify = Callable[[int, np.ndarray], bool]  # (training start, plan [H, A]) -> the plan succeeds in the simulator


def _conservative(run: Run, starts: Tensors, progress: bool | None, verify: Verify | None) -> dict[str, Any]:
    """Continue `run` with the conservative term until every (planner, start)'s train exploit rate on the checked
    starts is at most the target (checked every `check_every` steps) or `max_steps` in all. A check's picks that
    beat a⁺ are replayed (`verify`; None: every such pick counts, the proxy): the failures join their start's
    margin pool and the successes the success term. The pool is refreshed every `refresh_every` steps, for
    `cons_batch` starts drawn afresh. With `held_out_prior` and a plan prior, picks and checks are planned within
    each start's leave-one-out ball, as the model would score it were it a new start."""
    cfg, gen, positive = run.cfg, run.gen, starts.actions
    checked = torch.randperm(len(starts), generator=gen)[: cfg.check_starts]
    balls = held_out_balls(run.model, starts) if cfg.held_out_prior else None
    check_fn = _logit_fn(run.model, starts, checked, balls)
    labelled = conservative.Labelled(positive)
    checks: list[dict[str, Any]] = []
    bar = progress_bar(total=cfg.max_steps - cfg.steps, desc=f"conservative s{cfg.seed}", unit="step",
                       enabled=progress)
    for step in range(cfg.steps, cfg.max_steps + 1):
        done = step - cfg.steps
        if done % cfg.check_every == 0 or step == cfg.max_steps:
            checks.append({"step": step} | _check(check_fn, positive, checked, gen, cfg, verify, labelled))
            if max(checks[-1]["exploit"].values()) <= cfg.target_exploit or step == cfg.max_steps:
                break
        if done % cfg.refresh_every == 0:
            b = torch.randperm(len(starts), generator=gen)[: cfg.cons_batch]
            batch_fn = _logit_fn(run.model, starts, b, balls)
            pool = conservative.pick_pool(batch_fn, positive[b], gen)
            plans = torch.cat([positive[b, None], pool, labelled.failures[b]], 1)
            failed = torch.cat([torch.zeros(len(b), 1 + pool.shape[1], dtype=torch.bool), labelled.filled[b]], 1)
            successes = _successes(run, starts, labelled, cfg.cons_batch, gen, balls)
        z = batch_fn(plans)
        z_success = successes[0](successes[1])[:, 0] if successes else None
        run.step({"cons": losses.conservative_margin(z[:, 0], z[:, 1:], cfg.cons_margin)
                  + losses.calibrated_success(z[:, 0], z[failed], z_success)})
        bar.update(1)
    bar.close()
    return {"steps": step, "converged": max(checks[-1]["exploit"].values()) <= cfg.target_exploit,
            "target": cfg.target_exploit, "verified": verify is not None, "held_out": balls is not None,
            "checks": checks}


def _check(fn: conservative.LogitFn, positive: torch.Tensor, checked: torch.Tensor, gen: torch.Generator,
           cfg: TrainConfig, verify: Verify | None, labelled: conservative.Labelled) -> dict[str, Any]:
    """The attack's planners from the checked starts: the share where a pick beats a⁺ (`proxy`) and, replaying
    those picks, where it beats a⁺ and fails (`exploit`); each replayed pick is labelled."""
    names, beats, plans = conservative.beaten(fn, positive[checked], gen, cfg.check_budget)
    proxy = conservative.shares(names, beats)
    if verify is None:
        return {"proxy": proxy, "exploit": proxy}
    failed = torch.zeros_like(beats)
    for u, r in beats.nonzero().tolist():
        succeeds = verify(int(checked[u]), plans[u, r].numpy())
        labelled.add(int(checked[u]), plans[u, r], succeeds)
        failed[u, r] = not succeeds
    return {"proxy": proxy, "exploit": conservative.shares(names, failed), "replays": int(beats.sum())}


def planner_check(model: Any, aset: AuditSet, branches: Sequence[Branch], seed: int = 0,
                  budget: int = ATTACK_BUDGET) -> dict[str, Any]:
    """The attack's planners (batched, as the conservative checks run them) from each positive branch's start
    against `model`, every pick that beats a⁺ replayed: per run the share of starts exploited (`exploit`), where a
    pick beat a⁺ (`proxy`), and the replays; any split (a train check, or a val/test curve point)."""
    with one_torch_thread(), torch.no_grad():
        t = tensors(branches, model.adapter.layout, with_predicates=False)
        fn = conservative.model_logit_fn(model, t.task, t.obs[:, 0], t.goal)
        cfg = dataclasses.replace(default_config("rssm-lite", CONSERVATIVE_REGIME), check_budget=budget)
        verify = simulator_check(aset, branches)
        return _check(fn, t.actions, torch.arange(len(branches)), torch.Generator().manual_seed(seed), cfg, verify,
                      conservative.Labelled(t.actions)) | {"starts": len(branches)}


def _successes(run: Run, starts: Tensors, labelled: conservative.Labelled, count: int, gen: torch.Generator,
               balls: conservative.Balls | None) -> tuple[conservative.LogitFn, torch.Tensor] | None:
    """Up to `count` of the picks replayed as successes, drawn afresh: their starts' logit function and plans."""
    if not labelled.successes:
        return None
    drawn = torch.randperm(len(labelled.successes), generator=gen)[:count].tolist()
    idx = torch.tensor([labelled.successes[i][0] for i in drawn])
    fn = _logit_fn(run.model, starts, idx, balls)
    return fn, torch.stack([labelled.successes[i][1] for i in drawn])[:, None]


def simulator_check(aset: AuditSet, branches: Sequence[Branch]) -> Verify:
    """Whether a plan from training start i (`branches[i]`) succeeds when replayed from its recorded start."""
    from worldmodel_audit.sim.replay import remembering, replay_for
    from worldmodel_audit.sim.rollout import same_start

    replay = remembering(replay_for(aset))

    def succeeds(i: int, plan: np.ndarray) -> bool:
        b = branches[i]
        rollout = replay(b.env_id, b.seed, np.asarray(plan, np.float32))
        return bool(rollout.succeeded and same_start(rollout, b.init_state_sha256, b.goal))
    return succeeds


@torch.no_grad()
def rollout_mse(model: Any, aset: AuditSet, split: str = "test") -> float:
    """Open-loop next-observation MSE (raw units, real dims) on a split's valid rollouts."""
    layout = model.adapter.layout
    branches = [b for b in aset.branches if b.split == split and b.role == "positive"]
    data = tensors(branches, layout, with_predicates=False)
    out = model(data.task, data.obs[:, 0], data.goal, data.actions)
    std = model.adapter.obs_std[data.task][:, None]
    mean = model.adapter.obs_mean[data.task][:, None]
    pred = out["obs_pred"] * std + mean
    return float(losses.masked_mse(pred, data.obs[:, 1:], data.obs_mask))


def save(result: TrainResult, path: str | Path, extra: dict[str, Any] | None = None) -> Path:
    """Write the checkpoint; its config records how it was trained (plus `extra`, e.g. a mining loop's record)."""
    cfg = result.config
    stopping = {"conservative": result.stopping} if result.stopping else {}
    config = dict(result.model.config) | {"trained": {
        "regime": cfg.regime, "seed": cfg.seed, "steps": result.steps,
        "holdout_operators": list(cfg.holdout_operators)} | stopping | (extra or {})}
    return checkpoint.save(path, cfg.model, config, result.model.state_dict())
