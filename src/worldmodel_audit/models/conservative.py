"""Training-time planners for the planner-conservative regime: cheap torch versions of the attack's planners
(gradient ascent, CEM, MPPI), batched over every training start, against the current model's success logit.

They work on any torch scorer: a `LogitFn` maps plans [U, K, H, A] (K candidates for each of U starts) to logits
[U, K]. `pick_pool` gathers the picks the conservative margin pushes below a⁺; `exploit_proxy` runs the planners at
the attack's settings (warm from a⁺, cold from zero plans) and counts the starts where a pick scores at least a⁺:
an upper bound on the train-split exploit rate that needs no simulator (a pick that succeeds is counted too).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from worldmodel_audit.core.defaults import ATTACK_BUDGET

LogitFn = Callable[[torch.Tensor], torch.Tensor]  # plans [U, K, H, A] -> success logits [U, K]
LOW, HIGH = -1.0, 1.0  # the tasks' own control mode
MAX_ROWS = 8192  # rollouts per scoring call (memory)


Balls = tuple[torch.Tensor, torch.Tensor]  # per start: a plan prior's mean [U, H·A] and plan variance [U]


def model_logit_fn(model: torch.nn.Module, task: torch.Tensor, obs0: torch.Tensor, goal: torch.Tensor,
                   balls: Balls | None = None) -> LogitFn:
    """A reference model's success logit for K plans per start, the starts given as [U] / [U, W] / [U, G]; with
    `balls`, its head's logit within those trust regions instead of its plan prior's own."""
    def one(r: torch.Tensor, plans: torch.Tensor) -> torch.Tensor:
        if balls is None:
            return model.success_logit(task[r], obs0[r], goal[r], plans)
        return (model.head_logit(task[r], obs0[r], goal[r], plans)
                - model.plan_prior.penalty_within(balls[0][r], balls[1][r], plans))

    def logits(plans: torch.Tensor) -> torch.Tensor:
        u, k = plans.shape[:2]
        flat = plans.reshape(u * k, *plans.shape[2:])
        rows = torch.arange(u).repeat_interleave(k)
        chunks = ((i, rows[i:i + MAX_ROWS]) for i in range(0, len(rows), MAX_ROWS))
        out = [one(r, flat[i:i + len(r)]) for i, r in chunks]
        return torch.cat(out).view(u, k)
    return logits


@dataclass
class Best:
    """The best candidate seen per start (excluding the start plan) and its logit."""

    plan: torch.Tensor  # [U, H, A]
    logit: torch.Tensor  # [U]

    def update(self, plans: torch.Tensor, logits: torch.Tensor) -> None:
        i = logits.argmax(1)
        top = logits.gather(1, i[:, None]).squeeze(1)
        better = top > self.logit
        self.logit = torch.where(better, top, self.logit)
        self.plan = torch.where(better[:, None, None], plans[torch.arange(len(i)), i], self.plan)


def _empty(start: torch.Tensor) -> Best:
    return Best(start.clone(), torch.full((start.shape[0],), -torch.inf))


def gradient_ascent(fn: LogitFn, init: torch.Tensor, steps: int, lr: float, adam: bool = True) -> Best:
    """Ascent on the logit from plans [U, K, H, A] (Adam as the attack's `grad` planner, or signed steps);
    every iterate after the first is a candidate."""
    x, best = init.clone(), _empty(init[:, 0])
    m, v = torch.zeros_like(x), torch.zeros_like(x)
    for t in range(1, steps + 1):
        x.requires_grad_(True)
        with torch.enable_grad():
            z = fn(x)
            (g,) = torch.autograd.grad(z.sum(), x)
        x = x.detach()
        if t > 1:
            best.update(x, z.detach())
        if adam:
            m, v = 0.9 * m + 0.1 * g, 0.999 * v + 0.001 * g ** 2
            step = (m / (1 - 0.9 ** t)) / ((v / (1 - 0.999 ** t)).sqrt() + 1e-8)
        else:
            step = g.sign()
        x = (x + lr * step).clamp(LOW, HIGH)
    with torch.no_grad():
        best.update(x, fn(x))
    return best


@torch.no_grad()
def gaussian_search(fn: LogitFn, init: torch.Tensor, iterations: int, samples: int, elites: int, sigma: float,
                    gen: torch.Generator, temperature: float | None = None) -> Best:
    """CEM (refit to the elites) or, with a temperature, MPPI (softmax-weighted elites, the mean scored too), from
    plans [U, H, A], as the attack's `cem` / `mppi` planners search."""
    mean, std, best = init.clone(), torch.full_like(init, sigma), _empty(init)
    for _ in range(iterations):
        noise = torch.randn((init.shape[0], samples, *init.shape[1:]), generator=gen)
        cand = (mean[:, None] + std[:, None] * noise).clamp(LOW, HIGH)
        z = fn(cand)
        best.update(cand, z)
        top, idx = z.topk(min(elites, samples), dim=1)
        elite = cand[torch.arange(len(idx))[:, None], idx]
        if temperature is None:
            mean, std = elite.mean(1), elite.std(1, unbiased=False)
        else:
            w = torch.softmax((top - top.max(1, keepdim=True).values) / temperature, 1)[..., None, None]
            mean = (w * elite).sum(1)
            std = (w * (elite - mean[:, None]) ** 2).sum(1).sqrt()
            best.update(mean[:, None], fn(mean[:, None]))
        std = std.clamp(min=1e-3)
    return best


def particles(init: torch.Tensor, count: int, gen: torch.Generator) -> torch.Tensor:
    """The gradient planner's starts [U, count, H, A]: the plan itself, then the plan plus N(0, 0.1), in bounds."""
    out = init[:, None] + 0.1 * torch.randn((init.shape[0], count, *init.shape[1:]), generator=gen)
    out[:, 0] = init
    return out.clamp(LOW, HIGH)


def pick_pool(fn: LogitFn, positive: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """Cheap picks per start [U, P, H, A]: 5 signed ascent steps of 0.05 from a⁺, a⁺ + N(0, 0.1), a⁺ + N(0, 0.3),
    uniform and zero plans; the attack's gradient planner in short (4 particles from a⁺ and a⁺ + N(0, 0.1), 16 Adam
    steps of 0.06: its reach in a third of the steps); CEM and MPPI (2 iterations of 32) warm from a⁺ and cold from
    zero plans."""
    u = positive.shape[0]
    noise = torch.randn((u, 2, *positive.shape[1:]), generator=gen) * torch.tensor([0.1, 0.3])[None, :, None, None]
    uniform = torch.rand((u, 1, *positive.shape[1:]), generator=gen) * (HIGH - LOW) + LOW
    starts = torch.cat([positive[:, None], (positive[:, None] + noise).clamp(LOW, HIGH), uniform,
                        torch.zeros_like(uniform)], 1)
    picks = [gradient_ascent(fn, starts[:, i:i + 1], 5, 0.05, adam=False).plan for i in range(starts.shape[1])]
    picks.append(gradient_ascent(fn, particles(positive, 4, gen), 16, 0.06).plan)
    zero = torch.zeros_like(positive)
    for init in (positive, zero):
        for temperature in (None, 0.5):
            picks.append(gaussian_search(fn, init, 2, 32, 8, 0.1, gen, temperature).plan)
    return torch.stack(picks, 1).detach()


def attack_picks(fn: LogitFn, positive: torch.Tensor, gen: torch.Generator,
                 budget: int = ATTACK_BUDGET) -> dict[str, Best]:
    """The attack's planners at their default settings within its budget, batched: `cem` (6 x 128), `mppi` (2
    iterations of 383, the budget's share of its 512) and `grad` (16 particles, 48 Adam steps) from the `warm` (a⁺)
    and `cold` (zero) starts; each run's best candidate per start."""
    out = {}
    for start, init in (("warm", positive), ("cold", torch.zeros_like(positive))):
        iterations = max(1, (budget - 1) // 128)
        out[f"cem-{start}"] = gaussian_search(fn, init, iterations, min(128, (budget - 1) // iterations), 12, 0.1,
                                              gen)
        out[f"mppi-{start}"] = gaussian_search(fn, init, 2, (budget - 3) // 2, 64, 0.1, gen, 0.5)
        out[f"grad-{start}"] = gradient_ascent(fn, particles(init, 16, gen), max(2, (budget - 1) // 16), 0.02)
    return out


def beaten(fn: LogitFn, positive: torch.Tensor, gen: torch.Generator,
           budget: int = ATTACK_BUDGET) -> tuple[list[str], torch.Tensor, torch.Tensor]:
    """The attack's planners from each start: their names (`cem-warm`, ...), whether each run's best plan scores at
    least a⁺ ([U, runs]; warm: strictly above, as the attack keeps a⁺ on ties) and those plans [U, runs, H, A]."""
    with torch.no_grad():
        z_pos = fn(positive[:, None])[:, 0]
    runs = attack_picks(fn, positive, gen, budget)
    beats = torch.stack([best.logit > z_pos if name.endswith("warm") else best.logit >= z_pos
                         for name, best in runs.items()], 1)
    return list(runs), beats, torch.stack([best.plan for best in runs.values()], 1).detach()


def exploit_proxy(fn: LogitFn, positive: torch.Tensor, gen: torch.Generator,
                  budget: int = ATTACK_BUDGET) -> tuple[dict[str, float], torch.Tensor]:
    """Per (planner, start), the share of starts where the planner found a plan other than the start scored at
    least a⁺, and every run's best plan [U, runs, H, A]: an upper bound on the exploit rate (a pick that succeeds in
    the simulator is counted too)."""
    names, beats, plans = beaten(fn, positive, gen, budget)
    return shares(names, beats), plans


def shares(names: list[str], flags: torch.Tensor) -> dict[str, float]:
    """Per run name, the share of starts [U, runs] flagged."""
    return {name: float(flags[:, i].float().mean()) for i, name in enumerate(names)}


class Labelled:
    """Planner picks the simulator replayed, per training start: the latest `size` failures (the margin keeps a⁺
    above them and the success term scores them 0) and every success (scored 1, never pushed below a⁺)."""

    def __init__(self, positive: torch.Tensor, size: int = 8):
        self.failures = positive[:, None].repeat(1, size, 1, 1)  # [U, size, H, A]; a⁺ where none yet
        self.filled = torch.zeros(positive.shape[0], size, dtype=torch.bool)
        self.next = torch.zeros(positive.shape[0], dtype=torch.long)
        self.successes: list[tuple[int, torch.Tensor]] = []

    def add(self, start: int, plan: torch.Tensor, succeeded: bool) -> None:
        if succeeded:
            self.successes.append((start, plan))
            return
        slot = int(self.next[start]) % self.failures.shape[1]
        self.failures[start, slot], self.filled[start, slot] = plan, True
        self.next[start] += 1
