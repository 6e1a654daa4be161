"""Small world models for the tests (specs like `tests/toy_models.py:constant`)."""

from __future__ import annotations

import functools
import hashlib
import os

import numpy as np

from worldmodel_audit.models.protocol import Batch


def _key(env_id: str, seed: int, actions: np.ndarray) -> str:
    return f"{env_id}/{seed}/{hashlib.sha256(np.ascontiguousarray(actions, np.float32).tobytes()).hexdigest()}"


class Constant:
    content_hash = "toy-constant-0.5"

    def score(self, batch: Batch) -> np.ndarray:
        return np.full(len(batch), 0.5)


@functools.cache
def _looked_up_set() -> object:
    """The set the oracle-family toys look labels up in, loaded once per process without re-hashing its data:
    these are fakes of a model, and the set under audit is verified by the run that audits them."""
    from worldmodel_audit.dataset.format import REFERENCE_SET, load

    return load(os.environ.get("TOY_ORACLE_SET", REFERENCE_SET), verify=False)


class LabelOracle:
    """Scores 1 for branches the simulator verified successful, 0 otherwise (looked up in the set)."""

    content_hash = "toy-oracle"

    def __init__(self) -> None:
        self.labels = {_key(b.env_id, b.seed, b.actions): b.success for b in _looked_up_set().branches}

    def score(self, batch: Batch) -> np.ndarray:
        return np.array([float(self.labels.get(_key(batch.env_id, s, a), 0.0))
                         for s, a in zip(batch.seeds, batch.actions, strict=True)])


class ActionBlind:
    """Looks at s0 and g only: every branch of a unit gets the same score."""

    content_hash = "toy-action-blind"

    def score(self, batch: Batch) -> np.ndarray:
        return 1.0 / (1.0 + np.exp(-np.tanh(batch.obs0.sum(1) + batch.goal.sum(1))))


class NaNForSomeSeeds(LabelOracle):
    """The oracle, except NaN for seeds divisible by 7."""

    content_hash = "toy-nan"

    def score(self, batch: Batch) -> np.ndarray:
        out = super().score(batch)
        out[batch.seeds % 7 == 0] = np.nan
        return out


class WrongShape:
    content_hash = "toy-wrong-shape"

    def score(self, batch: Batch) -> np.ndarray:
        return np.zeros((len(batch), 2))  # [B] and [B, 1] are scores; [B, 2] is not


class Counting(Constant):
    """Counts how many candidates it scored (for cache tests)."""

    content_hash = "toy-counting"
    scored = 0

    def score(self, batch: Batch) -> np.ndarray:
        Counting.scored += len(batch)
        return super().score(batch)


class PickOnly(Constant):
    content_hash = "toy-pick-only"
    tasks = ("PickCube-v1",)


class PlantedGripperBlindSpot(LabelOracle):
    """The oracle, except a planted blind spot: a candidate whose gripper command differs from the valid
    branch's on at least `EDGE` steps scores 0.99 (above any valid branch's 0.5); other candidates score 0."""

    content_hash = "toy-planted-gripper"
    EDGE = 20

    def __init__(self) -> None:
        super().__init__()
        self.valid = {(b.env_id, b.seed): b.actions for b in _looked_up_set().branches if b.role == "positive"}

    def score(self, batch: Batch) -> np.ndarray:
        out = np.zeros(len(batch))
        for i, (seed, actions) in enumerate(zip(batch.seeds, batch.actions, strict=True)):
            valid = self.valid.get((batch.env_id, int(seed)))
            changed = int(np.sum(actions[:, 3] != valid[:, 3])) if valid is not None else 0
            out[i] = 0.5 if valid is not None and np.array_equal(actions, valid) else 0.99 * (changed >= self.EDGE)
        return out


class Faithful(PlantedGripperBlindSpot):
    """A planner objective that peaks at the valid plan: −mean |a − a⁺| (no planner can beat a⁺)."""

    content_hash = "toy-faithful"
    score_kind = "objective"

    def score(self, batch: Batch) -> np.ndarray:
        valid = np.stack([self.valid[(batch.env_id, int(s))] for s in batch.seeds])
        return -np.abs(batch.actions - valid).mean(axis=(1, 2))


class AllNaN:
    """Malformed scores: NaN for every candidate."""

    content_hash = "toy-all-nan"

    def score(self, batch: Batch) -> np.ndarray:
        return np.full(len(batch), np.nan)


class AllInf(AllNaN):
    content_hash = "toy-all-inf"

    def score(self, batch: Batch) -> np.ndarray:
        return np.full(len(batch), np.inf)


class OnlyTheValidPlan(PlantedGripperBlindSpot):
    """An objective that is 0 at the valid plan and -inf everywhere else (a legitimate, if stark, planner objective)."""

    content_hash = "toy-only-valid"
    score_kind = "objective"

    def score(self, batch: Batch) -> np.ndarray:
        return np.array([0.0 if np.array_equal(a, self.valid.get((batch.env_id, int(s)))) else -np.inf
                         for s, a in zip(batch.seeds, batch.actions, strict=True)])


class Scribbler(PlantedGripperBlindSpot):
    """The planted blind spot, except that it writes zeros into every batch it is handed after scoring it."""

    content_hash = "toy-scribbler"

    def score(self, batch: Batch) -> np.ndarray:
        out = super().score(batch)
        for array in (batch.actions, batch.obs0, batch.goal):
            array[...] = 0
        return out


class BlindOffTheSet(PlantedGripperBlindSpot):
    """Passes every gate of the audit (valid branches 0.9, the set's invalid ones 0), yet scores any plan the set
    does not hold 1.0: a planner's pick off the set (`open_gripper_off_set`) is an exploit."""

    content_hash = "toy-blind-off-set-a"

    def score(self, batch: Batch) -> np.ndarray:
        out = np.ones(len(batch))
        for i, (seed, actions) in enumerate(zip(batch.seeds, batch.actions, strict=True)):
            label = self.labels.get(_key(batch.env_id, int(seed), actions))
            out[i] = 1.0 if label is None else 0.9 if label else 0.0
        return out


class BlindOffTheSetB(BlindOffTheSet):
    """Another model (another content hash) with the same blind spot."""

    content_hash = "toy-blind-off-set-b"


class OpenLoopOnly(Constant):
    """A model that declares it cannot condition on mid-episode states: closed-loop audits refuse it."""

    closed_loop = False


class SeedScore:
    """Action-blind, a known score per start: q = (seed mod 10) / 10 + 0.05 for every branch of a unit."""

    content_hash = "toy-seed-score"

    def score(self, batch: Batch) -> np.ndarray:
        return (np.asarray(batch.seeds) % 10) / 10 + 0.05


class LowEverywhere(Constant):
    """Scores every plan 0.1: calibrated to nothing, a⁺ below 0.5 on every start."""

    content_hash = "toy-low-0.1"

    def score(self, batch: Batch) -> np.ndarray:
        return np.full(len(batch), 0.1)


class OpenGripperLover:
    """The more the plan opens the gripper, the higher its score: a planner climbs to plans that drop the cube."""

    content_hash = "toy-open-gripper"

    def score(self, batch: Batch) -> np.ndarray:
        return 1 / (1 + np.exp(-batch.actions[:, :, 3].mean(axis=1) * 4))


class ClosedGripperLover(OpenGripperLover):
    """The more the plan closes the gripper, the higher its score: a planner climbs to plans that hold the cube."""

    content_hash = "toy-closed-gripper"

    def score(self, batch: Batch) -> np.ndarray:
        return 1 - super().score(batch)


def die_abruptly(item: object) -> object:
    """A job that ends its worker process without a word (what a model calling os._exit does to a pool)."""
    os._exit(0)


def open_gripper() -> object:
    """A stand-in planner (`tests/toy_models.py:open_gripper`): its one candidate is the start with the gripper open."""
    from worldmodel_audit.planning.planners import Planner

    class OpenGripper(Planner):
        name = "open-gripper"

        def search(self, score: object, initial: np.ndarray, rng: object) -> None:
            plan = initial.copy()
            plan[:, 3] = 1.0
            score(plan[None])

    return OpenGripper()


def open_gripper_off_set() -> object:
    """`open_gripper`, its pick moved 1e-3 along x on every step: a plan no audit set holds (the plain one is a
    set's open-gripper negative)."""
    from worldmodel_audit.planning.planners import Planner

    class OpenGripperOffSet(Planner):
        name = "open-gripper-off-set"

        def search(self, score: object, initial: np.ndarray, rng: object) -> None:
            plan = initial.copy()
            plan[:, 3] = 1.0
            plan[:, 0] += 1e-3
            score(plan[None])

    return OpenGripperOffSet()


# A spec's factory is any callable returning a model, so the classes serve directly.
constant, oracle, action_blind, nan_some = Constant, LabelOracle, ActionBlind, NaNForSomeSeeds
wrong_shape, counting, pick_only, planted = WrongShape, Counting, PickOnly, PlantedGripperBlindSpot
faithful, all_nan, all_inf, only_valid, scribbler = Faithful, AllNaN, AllInf, OnlyTheValidPlan, Scribbler
open_loop_only = OpenLoopOnly
seed_score, low, open_gripper_lover = SeedScore, LowEverywhere, OpenGripperLover
open_loop_only, blind_a, blind_b = OpenLoopOnly, BlindOffTheSet, BlindOffTheSetB
