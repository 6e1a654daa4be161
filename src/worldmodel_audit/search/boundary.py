"""The simulator's success/failure boundary along λ's ray, bisected with every step replayed."""

from __future__ import annotations

from dataclasses import dataclass

from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.search.intervention import Intervention
from worldmodel_audit.sim.replay import Replay
from worldmodel_audit.sim.rollout import same_start


@dataclass(frozen=True)
class Boundary:
    """The success/failure boundary on the ray from λ = 0 to a failing λ, each step verified by replay."""

    operator: str
    start: dict[str, int]
    minimal: dict[str, int]  # the smallest failing λ found on the ray
    succeeding: dict[str, int]  # the largest λ below it that still succeeds: the bracket is (succeeding, minimal]
    replays: list[tuple[dict[str, int], bool]]  # every λ replayed, with its simulated success

    @property
    def steps(self) -> int:
        return len(self.replays)


def ray_point(params: dict[str, int], k: int, n: int) -> dict[str, int]:
    """λ·k/n rounded to the grid (k = 0 is the identity, k = n is λ itself)."""
    return {name: round(v * k / n) for name, v in params.items()}


def bisect_boundary(iv: Intervention, replay: Replay) -> Boundary:
    """Bisect λ toward the boundary between simulated success (at λ = 0) and failure (at λ).

    Assumes one crossing on the ray; with several it still returns a verified bracket, just not the first one.
    """
    n = max(abs(v) for v in iv.params.values())
    if n == 0:
        raise AuditError("λ = 0 is the identity: there is no boundary to bisect")
    replays: list[tuple[dict[str, int], bool]] = []

    pos = iv.unit.positive

    def succeeds(k: int) -> bool:
        point = ray_point(iv.params, k, n)
        rollout = replay(iv.unit.env_id, iv.unit.seed, Intervention(iv.unit, iv.operator, point).actions)
        if not same_start(rollout, pos.init_state_sha256, pos.goal):
            raise AuditError(f"unverified: the replay of {iv.unit.unit_id} did not begin at its recorded start on this "
                             "machine (beyond the start tolerance); its boundary cannot be bisected here")
        replays.append((point, rollout.succeeded))
        return rollout.succeeded

    if succeeds(n):
        raise AuditError(f"{iv.operator.name} {iv.params} succeeds on replay: it is not a failure")
    if not succeeds(0):
        raise AuditError(f"the valid branch of {iv.unit.unit_id} fails on replay: the set and simulator disagree")
    lo, hi = 0, n
    while hi - lo > 1:
        mid = (lo + hi) // 2
        lo, hi = (mid, hi) if succeeds(mid) else (lo, mid)
    return Boundary(iv.operator.name, dict(iv.params), ray_point(iv.params, hi, n), ray_point(iv.params, lo, n),
                    replays)
