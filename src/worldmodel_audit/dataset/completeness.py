"""Completeness: the manifest's build plan (tasks, seed range, operators and their grids, random failures per task)
determines which bases and branches a set must hold. Every absence must be an exclusion (`plan_problems`), and
every exclusion that stands in for a planned base or branch is re-derived by replay (`rederive`): a set thinned by
removing branches and listing them as exclusions fails verification, whatever hashes were recomputed.
"""

from __future__ import annotations

import json
from collections import Counter, defaultdict
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from worldmodel_audit.core.defaults import FRAGILITY_DRAWS
from worldmodel_audit.dataset import admission as adm
from worldmodel_audit.dataset.build import RANDOM_ATTEMPTS, random_actions, run_unit, unit_id
from worldmodel_audit.dataset.format import AuditSet
from worldmodel_audit.dataset.fragility import Probe, fragile
from worldmodel_audit.interventions import get_operator
from worldmodel_audit.sim.pool import simulator_for
from worldmodel_audit.sim.replay import replay_for
from worldmodel_audit.tasks import get_task
from worldmodel_audit.tasks.plan import Plan

PLAN_KEYS = ("tasks", "bases_per_task", "first_seed", "operators")  # what a build record needs to be a plan
BUILT_SPLITS = ("train", "val", "test")
BASE_REASONS = (adm.B_POS, adm.TRIVIAL, adm.NO_NEGATIVE, adm.B_FRAGILE, adm.B_SPLIT, adm.B_CONVERT_POS)
BRANCH_REASONS = (adm.B_NEG, adm.B_RESET, adm.B_GOAL, adm.NOT_APPLICABLE, adm.B_FRAGILE, adm.B_CONVERT)
RANDOM_REASONS = (adm.RANDOM_SUCCEEDED, adm.B_FRAGILE)
CONVERSION_REASONS = (adm.B_CONVERT_POS, adm.B_CONVERT)  # what a conversion decided; its source set was verified


@dataclass(frozen=True)
class Claim(adm.Exclusion):
    """An exclusion that stands in for a planned base, branch or random failure: what a replay must re-derive."""

    jobs: int = 0  # random failures: how many jobs the plan gave this seed (each may be the one excluded)


def build_plan(aset: AuditSet) -> dict[str, Any] | None:
    """The build record, when it is a plan (a set built by `wmaudit build`); None for sets without one."""
    build = aset.manifest.get("build")
    return build if isinstance(build, dict) and all(k in build for k in PLAN_KEYS) else None


def _well_formed(plan: Mapping[str, Any]) -> bool:
    """The plan's fields have the types a build writes (a crafted manifest may hold anything)."""
    ints = all(isinstance(plan.get(k), int) for k in ("bases_per_task", "first_seed")) and \
        isinstance(plan.get("random_failures_per_task"), int | None)
    tasks = isinstance(plan["tasks"], list) and all(isinstance(t, str) for t in plan["tasks"])
    grids = isinstance(plan["operators"], dict) and all(
        isinstance(g, list) and all(isinstance(p, dict) for p in g) for g in plan["operators"].values())
    per_task = isinstance(plan.get("task_operators", {}), dict) and all(
        isinstance(v, list) for v in plan.get("task_operators", {}).values())
    return ints and tasks and grids and per_task


def task_operators(plan: Mapping[str, Any], env_id: str) -> list[str]:
    """The operators the build applied to `env_id`: recorded per task, else (older sets) the task's operators that
    the plan's grids name."""
    recorded = plan.get("task_operators", {}).get(env_id)
    if recorded is not None:
        return list(recorded)
    return [name for name in get_task(env_id).operators if name in plan["operators"]]


def _params(params: Any) -> str | None:
    return None if params is None else json.dumps(params, sort_keys=True)


def _problem(env_id: str, seed: int | None, detail: str, operator: str | None = None) -> dict[str, Any]:
    return {"unit_id": unit_id(env_id, seed) if seed is not None else env_id, "env_id": env_id,
            "check": "completeness", "operator": operator, "detail": f"completeness: {detail}"}


def plan_problems(aset: AuditSet) -> tuple[list[dict[str, Any]], list[Claim]]:
    """What the build plan needs and the set lacks (problems), and the exclusions that stand in for planned bases
    and branches (claims to re-derive). A set without a plan gives neither."""
    plan = build_plan(aset)
    if plan is None:
        return [], []
    if not _well_formed(plan):
        return [_problem("manifest", None, "the manifest's build plan is malformed")], []
    excluded, problems = _exclusions(aset.manifest.get("excluded", []))
    problems += [_problem(t, None, f"the build plan's task {t} is not in the set") for t in plan["tasks"]
                 if t not in aset.manifest["files"]]
    claims: list[Claim] = []
    for env_id in aset.env_ids:
        if env_id not in plan["tasks"]:
            problems.append(_problem(env_id, None, f"the set holds {env_id}, which the build plan does not"))
            continue
        for part in (_base_problems, _branch_problems, _random_problems):
            found, claimed = part(aset, plan, env_id, excluded)
            problems += found
            claims += claimed
    return problems, claims


def _exclusions(entries: Any) -> tuple[dict[tuple, list[str]], list[dict[str, Any]]]:
    """The manifest's exclusions by (task, seed, operator, λ), and a problem for each malformed entry."""
    excluded: dict[tuple, list[str]] = defaultdict(list)
    problems = []
    for e in entries if isinstance(entries, list) else [entries]:
        try:
            if not (isinstance(e["env_id"], str) and isinstance(e["seed"], int) and isinstance(e["reason"], str)
                    and isinstance(e.get("operator"), str | None) and isinstance(e.get("params"), dict | None)):
                raise TypeError
            excluded[(e["env_id"], e["seed"], e.get("operator"), _params(e.get("params")))].append(e["reason"])
        except (TypeError, KeyError):
            problems.append({"unit_id": "manifest", "env_id": None, "check": "completeness", "operator": None,
                             "detail": f"completeness: a malformed exclusion {str(e)[:80]}"})
    return excluded, problems


def _bases(aset: AuditSet, env_id: str, split: str | None = None) -> list[int]:
    return sorted(u.seed for u in aset.units.values()
                  if u.env_id == env_id and u.split in BUILT_SPLITS and split in (None, u.split))


def _first(reasons: list[str], allowed: tuple[str, ...]) -> str | None:
    return next((r for r in reasons if r in allowed), None)


def _base_problems(aset: AuditSet, plan: Mapping[str, Any], env_id: str,
                   excluded: Mapping[tuple, list[str]]) -> tuple[list[dict], list[Claim]]:
    """Every seed from the plan's first to its last base is a base or an excluded base; the plan's base count."""
    bases = set(_bases(aset, env_id))
    reasons = {seed: r for (t, seed, op, params), rs in excluded.items()
               if t == env_id and op is None and params is None and (r := _first(rs, BASE_REASONS))}
    dropped = {s for s, r in reasons.items() if r == adm.B_CONVERT_POS}
    problems = []
    if len(bases | dropped) != int(plan["bases_per_task"]):
        problems.append(_problem(env_id, None, f"{env_id} holds {len(bases | dropped)} bases; the build plan makes "
                                 f"{plan['bases_per_task']}"))
    first = int(plan["first_seed"])
    last = max(bases | dropped, default=first - 1)
    accounted = bases | {s for s in reasons if first <= s <= last}
    if last - first + 1 > len(accounted):  # counted before any seed is listed: a crafted range may be vast
        problems.append(_problem(env_id, None, f"{last - first + 1 - len(accounted)} seed(s) of the build plan's "
                                 f"{first}..{last} are neither a base nor an excluded base"))
    claims = [Claim(env_id, s, r) for s, r in sorted(reasons.items())
              if first <= s <= last and s not in bases and r not in CONVERSION_REASONS]
    return problems, claims


def _branch_problems(aset: AuditSet, plan: Mapping[str, Any], env_id: str,
                     excluded: Mapping[tuple, list[str]]) -> tuple[list[dict], list[Claim]]:
    """Every base holds a negative for each (operator, λ) of the plan's grids, or an exclusion of it."""
    problems, claims = [], []
    converted = aset.manifest.get("conversion") is not None
    for seed in _bases(aset, env_id):
        unit = aset.units[unit_id(env_id, seed)]
        held = {(b.operator, _params(dict(b.params))) for b in unit.negatives}
        for name in task_operators(plan, env_id):
            for params in plan["operators"].get(name, []):
                if (name, _params(params)) in held:
                    continue
                reason = _first(excluded.get((env_id, seed, name, _params(params)), []), BRANCH_REASONS)
                if reason is None or (reason in CONVERSION_REASONS and not converted):
                    problems.append(_problem(env_id, seed, f"no {name} {params} branch, and no exclusion of it",
                                             name))
                elif reason not in CONVERSION_REASONS:
                    claims.append(Claim(env_id, seed, reason, name, params))
    return problems, claims


def _attempt(params: str | None) -> int | None:
    """The attempt a random failure's exclusion names (None: not a random failure's)."""
    doc = None if params is None else json.loads(params)
    return doc.get("attempt") if isinstance(doc, dict) else None


def _random_problems(aset: AuditSet, plan: Mapping[str, Any], env_id: str,
                     excluded: Mapping[tuple, list[str]]) -> tuple[list[dict], list[Claim]]:
    """The plan's random failures, round robin over the train bases: each job is a failing branch or an exclusion
    of every attempt up to its failure (a converted set's are not checked: the conversion may drop them)."""
    train, n = _bases(aset, env_id, "train"), plan.get("random_failures_per_task")
    if n is None or aset.manifest.get("conversion") is not None:
        return [], []
    held = Counter((b.seed, b.params.get("attempt")) for b in aset.branches
                   if b.env_id == env_id and b.role == "random_failure")
    outs = {(s, a): rs for (t, s, op, params), rs in excluded.items()
            if t == env_id and op is None and (a := _attempt(params)) is not None}
    if not train or int(n) > sum(held.values()) + sum(map(len, outs.values())):
        want = int(n) if train else 0
        if want != sum(held.values()):
            return [_problem(env_id, None, f"{sum(held.values())} random failures; the build plan makes {want}")], []
        return [], []
    jobs = Counter(train[i % len(train)] for i in range(int(n)))
    problems, claims = [], []
    for seed in sorted({s for s, _ in held} - set(jobs)):
        problems.append(_problem(env_id, seed, "random failures of a seed the plan gives none"))
    for seed, count in sorted(jobs.items()):
        reaching = count
        for attempt in range(RANDOM_ATTEMPTS):
            reasons = [r for r in outs.get((seed, attempt), []) if r in RANDOM_REASONS]
            if held[(seed, attempt)] + len(reasons) != reaching:
                problems.append(_problem(env_id, seed, f"{reaching} random job(s) reach attempt {attempt}; the set "
                                         f"holds {held[(seed, attempt)]} failures and {len(reasons)} exclusions"))
                break
            claims += [Claim(env_id, seed, r, None, {"attempt": attempt}, count) for r in reasons]
            reaching = len(reasons)
    return problems, claims


def rederive(aset: AuditSet, claims: list[Claim], draws: int) -> list[dict[str, Any]]:
    """Replay what each claim rests on (on the set's physics, from its recorded starts); a problem for each claim
    the replay does not bear out. `draws`: the build's fragility draws, for claims of fragile labels."""
    if aset.control_mode is not None:  # the claims are the source set's, in another control mode
        return []
    replay = replay_for(aset)
    problems = []
    randoms: dict[tuple[str, int, int], list[Claim]] = defaultdict(list)
    for c in claims:
        if c.params is not None and c.operator is None:
            randoms[(c.env_id, c.seed, int(c.params["attempt"]))].append(c)
        elif c.operator is None:
            problems += _rederive_base(aset, c, draws)
        else:
            problems += _rederive_branch(aset, replay, c, draws)
    for (env_id, seed, attempt), group in sorted(randoms.items()):
        problems += _rederive_random(aset, replay, env_id, seed, attempt, group, draws)
    return problems


def _disagrees(c: Claim, found: str) -> list[dict[str, Any]]:
    what = f"{c.operator} {dict(c.params or {})} " if c.operator else ""
    return [_problem(c.env_id, c.seed, f"excluded {what}as {c.reason}, but the replay {found}", c.operator)]


def _rederive_branch(aset: AuditSet, replay: Any, c: Claim, draws: int) -> list[dict[str, Any]]:
    """The operator's candidate from the base's expert plan: inapplicable, or replayed to its claimed outcome."""
    pos = aset.units[unit_id(c.env_id, c.seed)].positive
    phases = pos.meta.get("phases")
    if not phases:
        return _disagrees(c, "cannot be made: the positive records no expert phases")
    plan, op = Plan.from_json(pos.actions, phases), get_operator(c.operator)
    if c.reason == adm.NOT_APPLICABLE:
        return [] if not op.applies_to(plan) else _disagrees(c, "applies the operator to the expert plan")
    if not op.applies_to(plan):
        return _disagrees(c, "finds the operator inapplicable")
    actions = op.apply(plan, dict(c.params or {}), pos.obs[0], pos.goal)
    rollout = replay(c.env_id, c.seed, actions)
    state, goal = adm.start_matches(rollout, pos.init_state_sha256, pos.goal)
    found = "starts elsewhere" if not state else "reaches another goal" if not goal else \
        "succeeds" if rollout.succeeded else "fails"
    if c.reason == adm.B_FRAGILE and found == "fails":
        start = aset.recorded_start(c.env_id, c.seed)
        probe = Probe(c.seed, actions, start, False, "negative", c.operator, dict(c.params or {}))
        found = "fails, fragile" if fragile(replay.simulator(c.env_id), [probe], draws)[0] else "fails, not fragile"
    wanted = {adm.B_NEG: "succeeds", adm.B_RESET: "starts elsewhere", adm.B_GOAL: "reaches another goal",
              adm.B_FRAGILE: "fails, fragile"}[c.reason]
    if found == wanted or (c.reason == adm.B_NEG and found == "fails" and _borderline(aset, replay, c, actions)):
        return []
    return _disagrees(c, found)


def _borderline(aset: AuditSet, replay: Any, c: Claim, actions: Any) -> bool:
    """Whether a candidate's label flips when its start moves by a few ulps (`FRAGILITY_DRAWS` draws): an excluded
    candidate was never checked for fragility at build, so its label may differ on another machine; a negative
    the build admitted was checked, and fails robustly."""
    probe = Probe(c.seed, actions, aset.recorded_start(c.env_id, c.seed), False, "negative", c.operator,
                  dict(c.params or {}))
    return fragile(replay.simulator(c.env_id), [probe], FRAGILITY_DRAWS)[0]


def _rederive_base(aset: AuditSet, c: Claim, draws: int) -> list[dict[str, Any]]:
    """The seed built again as the builder builds it: not admitted for the claimed reason, or (B_split) admitted
    with the start of an earlier base."""
    decision, _ = run_unit(simulator_for(c.env_id, aset.sim_backend), get_task(c.env_id), c.seed, draws)
    if c.reason == adm.B_SPLIT:
        earlier = {aset.units[unit_id(c.env_id, s)].positive.init_state_sha256 for s in _bases(aset, c.env_id)
                   if s < c.seed}
        if decision.admitted and decision.positive.init_state_sha256 in earlier:
            return []
        return _disagrees(c, "gives a start no earlier base has" if decision.admitted else "admits no base")
    reasons = {e.reason for e in decision.exclusions if e.operator is None and e.params is None}
    if not decision.admitted and c.reason in reasons:
        return []
    return _disagrees(c, "admits the base" if decision.admitted else f"excludes it as {', '.join(sorted(reasons))}")


def _rederive_random(aset: AuditSet, replay: Any, env_id: str, seed: int, attempt: int, claims: list[Claim],
                     draws: int) -> list[dict[str, Any]]:
    """Each of the seed's random jobs replayed at `attempt`: at least as many succeed (or fail fragile) as the
    exclusions claim."""
    task, start = get_task(env_id), aset.recorded_start(env_id, seed)
    plans = [random_actions(task, seed, k, attempt) for k in range(claims[0].jobs)]
    rollouts = replay.many(env_id, [seed] * len(plans), plans)
    succeeded = sum(r.succeeded for r in rollouts)
    failing = [Probe(seed, p, start, False, "random_failure", None, {"attempt": attempt})
               for p, r in zip(plans, rollouts, strict=True) if not r.succeeded]
    flaky = sum(fragile(replay.simulator(env_id), failing, draws)) if start is not None else 0
    claimed = Counter(c.reason for c in claims)
    if claimed[adm.RANDOM_SUCCEEDED] <= succeeded and claimed[adm.B_FRAGILE] <= flaky:
        return []
    return [_problem(env_id, seed, f"{dict(claimed)} random attempt(s) {attempt} excluded, but the replay gives "
                     f"{succeeded} success(es) and {flaky} fragile failure(s)")]
