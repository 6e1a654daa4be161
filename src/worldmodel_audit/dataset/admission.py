"""Admission rules for contrast units: the exclusion reasons B_pos, B_neg, B_reset, B_goal, B_split.

Pure functions over rollouts, so every rule is testable without a simulator.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from worldmodel_audit.sim.rollout import Rollout, start_matches

# Reasons, in the order they are checked. Each exclusion is counted under exactly one reason.
B_POS = "B_pos"  # the expert's positive branch fails on replay
TRIVIAL = "B_trivial"  # holding still already succeeds: the base needs no intervention-relevant behaviour
NO_NEGATIVE = "B_no_negative"  # no operator produced a verified failure for this base
B_NEG = "B_neg"  # a negative candidate still succeeds on replay
B_RESET = "B_reset"  # a branch's initial-state hash differs from the positive's
B_GOAL = "B_goal"  # a branch's goal differs from the positive's
B_SPLIT = "B_split"  # the base's initial state also appears in a unit of another split
NOT_APPLICABLE = "B_not_applicable"  # the expert's plan lacks a phase the operator edits
RANDOM_SUCCEEDED = "B_random_success"  # a random-action candidate succeeded (not a failure)
B_CONVERT_POS = "B_convert_pos"  # converted to another control mode, the positive no longer succeeds (or starts alike)
B_CONVERT = "B_convert"  # converted, a failing branch now succeeds or starts elsewhere
B_FRAGILE = "B_fragile"  # the label flips when the start moves by a few ulps (`dataset.fragility`)
B_HELD_OUT = "B_held_out"  # mining: a fresh seed whose start is a val/test unit's (or an excluded set's)
REASONS = (B_POS, TRIVIAL, NO_NEGATIVE, B_NEG, B_RESET, B_GOAL, B_SPLIT, NOT_APPLICABLE, RANDOM_SUCCEEDED,
           B_CONVERT_POS, B_CONVERT, B_FRAGILE, B_HELD_OUT)


@dataclass(frozen=True)
class Exclusion:
    """One excluded base or candidate, with the reason it was excluded."""

    env_id: str
    seed: int
    reason: str
    operator: str | None = None
    params: Mapping[str, int] | None = None

    def to_json(self) -> dict[str, Any]:
        return {"env_id": self.env_id, "seed": self.seed, "reason": self.reason,
                "operator": self.operator, "params": dict(self.params) if self.params is not None else None}


@dataclass(frozen=True)
class Candidate:
    """A replayed intervention branch awaiting admission."""

    operator: str
    family: str
    params: Mapping[str, int]
    rollout: Rollout


@dataclass
class UnitDecision:
    """The outcome for one (task, seed): an admitted unit (positive + negatives) or none, plus exclusions."""

    env_id: str
    seed: int
    positive: Rollout | None = None
    negatives: list[Candidate] = field(default_factory=list)
    exclusions: list[Exclusion] = field(default_factory=list)

    @property
    def admitted(self) -> bool:
        return self.positive is not None and bool(self.negatives)


def decide_base(env_id: str, seed: int, positive: Rollout, null: Rollout | None) -> UnitDecision:
    """Check the base: the positive must succeed (B_pos) and holding still must not (B_trivial)."""
    decision = UnitDecision(env_id, seed)
    if not positive.succeeded:
        decision.exclusions.append(Exclusion(env_id, seed, B_POS))
    elif null is not None and null.succeeded:
        decision.exclusions.append(Exclusion(env_id, seed, TRIVIAL))
    else:
        decision.positive = positive
    return decision


def admit_candidates(decision: UnitDecision, candidates: Iterable[Candidate]) -> UnitDecision:
    """Admit each candidate only if it starts like the positive and its replay fails."""
    positive = decision.positive
    assert positive is not None, "admit_candidates needs an admitted base"
    for c in candidates:
        same_state, same_goal = start_matches(c.rollout, positive.init_state_sha256, positive.goal)
        reason = B_RESET if not same_state else B_GOAL if not same_goal else B_NEG if c.rollout.succeeded else None
        if reason is None:
            decision.negatives.append(c)
        else:
            decision.exclusions.append(Exclusion(decision.env_id, decision.seed, reason, c.operator, c.params))
    if not decision.negatives:
        decision.exclusions.append(Exclusion(decision.env_id, decision.seed, NO_NEGATIVE))
        decision.positive = None
    return decision


def drop_fragile(decision: UnitDecision, positive_fragile: bool, fragile_negatives: Sequence[bool]) -> UnitDecision:
    """Exclude what the fragility check flagged: the whole unit when its positive is fragile (B_fragile), else each
    fragile negative (and the unit when none is left)."""
    if not decision.admitted:
        return decision
    if positive_fragile:
        decision.exclusions.append(Exclusion(decision.env_id, decision.seed, B_FRAGILE))
        decision.positive, decision.negatives = None, []
        return decision
    kept = []
    for c, flag in zip(decision.negatives, fragile_negatives, strict=True):
        if flag:
            decision.exclusions.append(Exclusion(decision.env_id, decision.seed, B_FRAGILE, c.operator, c.params))
        else:
            kept.append(c)
    decision.negatives = kept
    if not kept:
        decision.exclusions.append(Exclusion(decision.env_id, decision.seed, NO_NEGATIVE))
        decision.positive = None
    return decision


def split_counts(n: int, fractions: Sequence[float]) -> tuple[int, int, int]:
    """Units per (train, val, test) for n units: val and test rounded, train takes the rest."""
    n_val, n_test = round(n * fractions[1]), round(n * fractions[2])
    return n - n_val - n_test, n_val, n_test


def assign_splits(seeds: Sequence[int], fractions: Sequence[float], salt: int) -> dict[int, str]:
    """Deterministic per-unit splits: a salted permutation of the seeds cut by `split_counts`."""
    order = np.random.default_rng(salt).permutation(len(seeds))
    n_train, n_val, _ = split_counts(len(seeds), fractions)
    names = ["train"] * n_train + ["val"] * n_val + ["test"] * (len(seeds) - n_train - n_val)
    return {int(seeds[i]): names[rank] for rank, i in enumerate(order)}


def first_of_each_start(bases: Sequence[tuple[int, str]]) -> tuple[list[int], list[int]]:
    """Split (seed, initial-state hash) pairs into first occurrences and repeats (B_split).

    A repeated serialized initial state would put the same start in two units, and so possibly in two splits.
    """
    seen: set[str] = set()
    kept, repeated = [], []
    for seed, digest in bases:
        (repeated if digest in seen else kept).append(seed)
        seen.add(digest)
    return kept, repeated
