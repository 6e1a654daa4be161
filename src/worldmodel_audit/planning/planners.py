"""Planners that attack a model: each maximises the model's score over whole plans [H, A] within a budget.

A planner gets a batched score function over candidates [K, H, A] (and, for differentiable models, a gradient
function), an initial plan, a budget of model evaluations (candidates scored; a candidate scored with its gradient
counts once) and an rng, and returns its pick: the argmax over every candidate it evaluated, the initial
plan included, so a planner never returns a plan it scored below one it saw. Actions stay in the action bounds:
[-1, 1] in the tasks' own control mode, the env's bounds in a converted set's (e.g. joint limits for pd_joint_pos).
Plug in your own with the `worldmodel_audit.planners` entry point or `module:factory`.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache

import numpy as np

from worldmodel_audit.core.entrypoints import load_plugins, lookup
from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.core.usercode import guarded
from worldmodel_audit.models.spec import import_callable

ScoreFn = Callable[[np.ndarray], np.ndarray]
GradFn = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]  # candidates -> (scores [K], d score/d a [K, H, A])
LOW, HIGH = -1.0, 1.0
Bounds = tuple[np.ndarray, np.ndarray]  # (low, high) per action dimension
ENTRY_POINT_GROUP = "worldmodel_audit.planners"


@dataclass(frozen=True)
class PlannerResult:
    """The pick (the best candidate evaluated), its score, how many candidates were scored, how many of those scores
    were numbers (not NaN), and (when asked to keep them) the next-best distinct candidates with their scores, best
    first: what the planner valued after its pick."""

    pick: np.ndarray
    score: float
    evaluated: int
    numbers: int = 0
    runners_up: np.ndarray | None = None  # [K, H, A]
    runner_up_scores: np.ndarray | None = None  # [K]


class Budget:
    """Scores candidates for a planner, counting them, refusing past the budget, and keeping the best seen."""

    def __init__(self, score: ScoreFn, budget: int, gradient: GradFn | None = None, bounds: Bounds | None = None,
                 keep: int = 0):
        if budget < 1:
            raise AuditError("a planner needs a budget of at least 1 model evaluation")
        self._score, self._gradient, self.budget, self.used = score, gradient, budget, 0
        self.low, self.high = bounds if bounds is not None else (LOW, HIGH)  # what every candidate is clipped to
        self.best: np.ndarray | None = None
        self.best_score = -np.inf
        self.numbers = 0  # scores that were not NaN: a model that gives none made no plan
        self.keep = keep  # how many of the best distinct candidates to keep beside the pick
        self._kept: dict[bytes, tuple[float, int, np.ndarray]] = {}

    @property
    def left(self) -> int:
        return self.budget - self.used

    @property
    def differentiable(self) -> bool:
        return self._gradient is not None

    def __call__(self, candidates: np.ndarray) -> np.ndarray:
        candidates = self._admit(candidates)
        return self._track(candidates, self._score(candidates)) if len(candidates) else np.zeros(0)

    def with_gradient(self, candidates: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Scores and action gradients of the candidates (each counts as one evaluation)."""
        if self._gradient is None:
            raise AuditError("this model gives no action gradients; use a sampling planner (cem, mppi, shooting)")
        candidates = self._admit(candidates)
        if not len(candidates):
            return np.zeros(0), np.zeros_like(candidates)
        scores, grads = self._gradient(candidates)
        return self._track(candidates, scores), np.asarray(grads, np.float64)

    def _admit(self, candidates: np.ndarray) -> np.ndarray:
        return np.clip(candidates, self.low, self.high).astype(np.float32)[: self.left]

    def _track(self, candidates: np.ndarray, scores: np.ndarray) -> np.ndarray:
        scores = np.asarray(scores, dtype=np.float64)
        self.used += len(candidates)
        self.numbers += int(np.sum(~np.isnan(scores)))
        ranked = np.where(np.isnan(scores), -np.inf, scores)  # NaN is malformed: never preferred; +inf is the best
        i = int(np.argmax(ranked))
        if self.best is None or ranked[i] > self.best_score:
            self.best, self.best_score = candidates[i].copy(), float(ranked[i])
        if self.keep:
            self._keep_best(candidates, ranked)
        return scores

    def _keep_best(self, candidates: np.ndarray, scores: np.ndarray) -> None:
        """Keep the `keep + 1` best distinct candidates seen (the pick among them); ties keep the earlier."""
        for j in np.argsort(-scores, kind="stable")[: self.keep + 1]:
            key = candidates[j].tobytes()
            if key not in self._kept and scores[j] > -np.inf:
                self._kept[key] = (float(scores[j]), self.used * 10_000 + int(j), candidates[j].copy())
        if len(self._kept) > self.keep + 1:
            order = sorted(self._kept.items(), key=lambda kv: (-kv[1][0], kv[1][1]))
            self._kept = dict(order[: self.keep + 1])

    def result(self) -> PlannerResult:
        assert self.best is not None, "the initial plan is always scored first"
        if not self.keep:
            return PlannerResult(self.best, self.best_score, self.used, self.numbers)
        best = self.best.tobytes()
        rest = sorted((v for k, v in self._kept.items() if k != best), key=lambda v: (-v[0], v[1]))[: self.keep]
        shape = (0, *self.best.shape)
        return PlannerResult(self.best, self.best_score, self.used, self.numbers,
                             np.stack([v[2] for v in rest]) if rest else np.zeros(shape, np.float32),
                             np.asarray([v[0] for v in rest], np.float64))


class Planner:
    """Base class: `plan(score, initial, budget, rng)` returns the argmax over what it evaluated."""

    name = "planner"
    needs_gradient = False  # True: `plan` must be given a gradient function

    def plan(self, score: ScoreFn, initial: np.ndarray, budget: int, rng: np.random.Generator,
             gradient: GradFn | None = None, bounds: Bounds | None = None, keep: int = 0) -> PlannerResult:
        tracked = Budget(score, budget, gradient, bounds, keep)
        tracked(initial[None])
        self.search(tracked, np.clip(initial, tracked.low, tracked.high).astype(np.float32), rng)
        return tracked.result()

    def search(self, score: Budget, initial: np.ndarray, rng: np.random.Generator) -> None:
        raise NotImplementedError


@dataclass
class RandomShooting(Planner):
    """Gaussian perturbations of the initial plan, scored in batches of `samples`: the unoptimised baseline."""

    samples: int = 128
    sigma: float = 0.1
    name = "shooting"

    def search(self, score: Budget, initial: np.ndarray, rng: np.random.Generator) -> None:
        while score.left > 0:
            score(initial + self.sigma * rng.standard_normal((min(self.samples, score.left), *initial.shape)))


@dataclass
class GaussianPlanner(Planner):
    """Sample around a diagonal Gaussian each iteration and refit it to the best candidates (CEM, MPPI); the
    defaults are CEM's (PETS/PlaNet: 6 iterations of 128 samples, 12 elites)."""

    iterations: int = 6
    samples: int = 128
    elites: int = 12
    sigma: float = 0.1

    def search(self, score: Budget, initial: np.ndarray, rng: np.random.Generator) -> None:
        mean, std = initial.astype(np.float64), np.full(initial.shape, self.sigma)
        for _ in range(self.iterations):
            if score.left <= 0:
                break
            cand = np.clip(mean + std * rng.standard_normal((min(self.samples, score.left), *initial.shape)),
                           score.low, score.high)
            q = np.nan_to_num(score(cand), nan=-np.inf)
            top = np.argsort(-q)[: self.elites]
            finite = np.isfinite(q[top])
            if finite.any():
                mean, std = self.refit(cand[top][finite], q[top][finite])
                std = np.maximum(std, 1e-3)
                self.after_refit(score, mean)

    def refit(self, elites: np.ndarray, scores: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def after_refit(self, score: Budget, mean: np.ndarray) -> None:
        """A hook for planners that evaluate their new mean (MPPI executes it)."""


@dataclass
class CEM(GaussianPlanner):
    """The cross-entropy method (PETS/PlaNet style): refit a diagonal Gaussian to the elites each iteration."""

    name = "cem"

    def refit(self, elites: np.ndarray, scores: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return elites.mean(0), elites.std(0)


@dataclass
class MPPI(GaussianPlanner):
    """MPPI as TD-MPC2 plans: keep the elites and move to their softmax(score / temperature) weighted average."""

    samples: int = 512
    elites: int = 64
    temperature: float = 0.5
    name = "mppi"

    def refit(self, elites: np.ndarray, scores: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        w = np.exp((scores - scores.max()) / self.temperature)
        w /= w.sum()
        mean = np.einsum("k,k...->...", w, elites)
        return mean, np.sqrt(np.einsum("k,k...->...", w, (elites - mean) ** 2))

    def after_refit(self, score: Budget, mean: np.ndarray) -> None:
        score(mean[None])  # the weighted mean itself is a candidate, as MPPI would execute it


@dataclass
class GradientAscent(Planner):
    """Adam ascent on the actions of `particles` plans started around the initial one (the first exactly on it), for
    models with action gradients; every iterate is a scored candidate."""

    particles: int = 16
    lr: float = 0.02
    sigma: float = 0.1  # spread of the particles' starts
    name = "grad"
    needs_gradient = True

    def search(self, score: Budget, initial: np.ndarray, rng: np.random.Generator) -> None:
        if not score.differentiable:
            raise AuditError("the grad planner needs a model with action gradients (a reference model or a torch "
                             "model file); use cem, mppi or shooting")
        x = initial + self.sigma * rng.standard_normal((self.particles, *initial.shape))
        x[0] = initial
        m, v = np.zeros_like(x), np.zeros_like(x)
        for t in itertools.count(1):
            if score.left <= 0:
                return
            x, m, v = x[: score.left], m[: score.left], v[: score.left]
            _, grad = score.with_gradient(x)
            m, v = 0.9 * m + 0.1 * grad, 0.999 * v + 0.001 * grad ** 2
            step = (m / (1 - 0.9 ** t)) / (np.sqrt(v / (1 - 0.999 ** t)) + 1e-8)
            x = np.clip(x + self.lr * step, score.low, score.high)


BUILTIN_PLANNERS: tuple[Planner, ...] = (CEM(), MPPI(), RandomShooting(), GradientAscent())
# Settings that make no plan at 0: no candidate, no elite, no spread, no step.
POSITIVE_SETTINGS = ("samples", "iterations", "elites", "particles", "sigma", "lr", "temperature")


def check_settings(planner: Planner) -> Planner:
    """Refuse a planner whose settings make no plan or no number: every numeric setting finite and not negative, the
    counts and scales of `POSITIVE_SETTINGS` above 0 (a planner that is no dataclass declares none)."""
    if not dataclasses.is_dataclass(planner):
        return planner
    for f in dataclasses.fields(planner):
        value = getattr(planner, f.name)
        if isinstance(value, bool) or not isinstance(value, int | float):
            continue
        if not math.isfinite(value) or value < 0 or (f.name in POSITIVE_SETTINGS and value <= 0):
            floor = "above 0" if f.name in POSITIVE_SETTINGS else "at least 0"
            raise AuditError(f"planner {planner.name}: {f.name} must be a finite number {floor}, got {value}")
    return planner


@cache
def all_planners() -> dict[str, Planner]:
    """Every planner by name: the built-ins, then those registered under `worldmodel_audit.planners`."""
    return load_plugins(ENTRY_POINT_GROUP, Planner, lambda p: p.name, BUILTIN_PLANNERS)


def get_planner(name: str, sigma: float | None = None) -> Planner:
    """A planner by name or `module:factory`, with its initial σ set when given."""
    if ":" in name:
        factory = import_callable(name, "planner")  # user code, imported as a model factory is
        try:
            with guarded():
                planner = factory()
        except (Exception, SystemExit) as exc:
            raise AuditError(f"planner {name!r}: the factory raised {type(exc).__name__}: {exc}") from exc
        if not isinstance(planner, Planner):
            raise AuditError(f"planner {name!r}: the factory returned {type(planner).__name__}, not a Planner")
    else:
        planner = lookup(all_planners(), name, "planner")
    return with_sigma(planner, sigma)


def with_sigma(planner: Planner, sigma: float | None) -> Planner:
    """The planner with its initial sampling σ set (None: as it is), its settings checked."""
    if sigma is not None:
        if isinstance(sigma, bool) or not (isinstance(sigma, int | float) and math.isfinite(sigma) and sigma > 0):
            raise AuditError(f"--sigma must be a finite number above 0, got {sigma!r}")
        if not (dataclasses.is_dataclass(planner) and "sigma" in {f.name for f in dataclasses.fields(planner)}):
            raise AuditError(f"planner {planner.name!r} has no sigma to set")
        planner = dataclasses.replace(planner, sigma=sigma)
    return check_settings(planner)
