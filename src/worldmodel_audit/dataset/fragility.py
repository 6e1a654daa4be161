"""Fragile labels: a branch whose label flips when its start moves by a few ulps, as another machine's reset(seed)
may move it, is not a portable label. Admission excludes it (`B_fragile`); `verify` reports it on existing sets.

Each branch is replayed from `FRAGILITY_DRAWS` starts, each of its recorded start's positions, orientations and
joint positions moved by up to `FRAGILITY_ULPS` ulps. The perturbations are seeded by the branch's identity (task,
seed, role, operator, λ, draw), so admission and a later `verify` replay the very same starts.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from worldmodel_audit.core.defaults import FRAGILITY_DRAWS
from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.dataset.format import Branch, canonical_json
from worldmodel_audit.sim.start import DIFFERS, RecordedStart, perturbed


@dataclass(frozen=True)
class Probe:
    """One branch to check: its seed, actions (in the simulator's control mode), recorded start, label and
    identity (role, operator, λ)."""

    seed: int
    actions: np.ndarray = field(repr=False)
    start: RecordedStart = field(repr=False)
    label: bool
    role: str
    operator: str | None = None
    params: Mapping[str, Any] = field(default_factory=dict)

    @classmethod
    def of(cls, branch: Branch) -> Probe:
        start = branch.recorded_start()
        if start is None:
            raise AuditError(f"{branch.unit_id}/{branch.episode_id} holds no env states to perturb")
        return cls(branch.seed, branch.actions, start, branch.success, branch.role, branch.operator, branch.params)


def perturbation_rng(env_id: str, probe: Probe, draw: int) -> np.random.Generator:
    """The rng of one draw: seeded by the branch's identity, the same at admission and in `verify`."""
    key = canonical_json([env_id, int(probe.seed), probe.role, probe.operator, dict(probe.params), int(draw)])
    return np.random.default_rng(int.from_bytes(hashlib.sha256(key).digest()[:8], "little"))


def fragile(sim: Any, probes: Sequence[Probe], draws: int = FRAGILITY_DRAWS) -> list[bool]:
    """Replay each probe from `draws` perturbed starts (in one batch); True where a replay's label differs."""
    if draws < 0:
        raise AuditError(f"fragility draws must be at least 0, got {draws}")
    if draws == 0 or not probes:
        return [False] * len(probes)
    entries = sim.perturbable()
    owners = [i for i in range(len(probes)) for _ in range(draws)]
    starts = [perturbed(probes[i].start, entries, perturbation_rng(sim.task.env_id, probes[i], d))
              for i in range(len(probes)) for d in range(draws)]
    rollouts = sim.replay_many([probes[i].seed for i in owners], [probes[i].actions for i in owners], starts)
    flags = [False] * len(probes)
    for i, rollout in zip(owners, rollouts, strict=True):
        if rollout.start == DIFFERS:  # reset(seed) is not near this start here: no label to compare
            raise AuditError(f"{sim.task.env_id} seed {probes[i].seed}: reset(seed) is "
                             f"{rollout.start_delta:.3g} from the start to perturb")
        flags[i] |= rollout.succeeded != probes[i].label
    return flags
