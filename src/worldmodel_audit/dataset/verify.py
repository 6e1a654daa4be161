"""Re-verify an audit set: replay every branch from reset(seed) and compare labels and data."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.dataset.format import AuditSet, Branch
from worldmodel_audit.progress import progress_bar
from worldmodel_audit.sim.executor import make_executor
from worldmodel_audit.sim.pool import batch_size, simulator_for


@dataclass
class Verification:
    """Label and bitwise agreement between the stored branches and a fresh replay."""

    total: int = 0
    label_agree: int = 0
    data_agree: int = 0
    disagreements: list[dict] = field(default_factory=list)

    @property
    def label_agreement(self) -> float:
        return self.label_agree / self.total if self.total else 1.0

    @property
    def data_agreement(self) -> float:
        return self.data_agree / self.total if self.total else 1.0

    def add(self, branch: Branch, success: bool, digest: str) -> None:
        """Count one replayed branch against its stored label and data hash."""
        self.total += 1
        self.label_agree += success == branch.success
        self.data_agree += digest == branch.data_sha256
        if success != branch.success or digest != branch.data_sha256:
            self.disagreements.append({"env_id": branch.env_id, "episode_id": branch.episode_id,
                                       "unit_id": branch.unit_id, "role": branch.role, "operator": branch.operator,
                                       "stored_success": branch.success, "replayed_success": success})


def _replay_chunk(item: tuple[str, str, int, list[tuple[int, int, Any, Any]], str | None]
                  ) -> list[tuple[str, int, bool, str]]:
    """Replay one batch of (episode_id, seed, actions, source actions) of one task in `control_mode`; (env_id,
    episode_id, success, data hash). A converted branch's stored source plan is hashed with its replay."""
    env_id, backend, num_envs, branches, control_mode = item
    sim = simulator_for(env_id, backend, num_envs, control_mode=control_mode)
    rollouts = sim.replay_many([b[1] for b in branches], [b[2] for b in branches])
    return [(env_id, b[0], r.succeeded, fmt.data_sha256(fmt.rollout_arrays(replace(r, source_actions=b[3]))))
            for b, r in zip(branches, rollouts, strict=True)]


def verify(aset: AuditSet, workers: int = 1, progress: bool | None = None, executor: str = "local",
           address: str | None = None, num_envs: int | None = None) -> Verification:
    """Replay all branches on the physics backend the set's labels came from, in its control mode, and count
    agreements.

    GPU sets replay `num_envs` branches per batch; a set is never verified on another backend than its own.
    """
    backend = aset.sim_backend
    size = batch_size(backend, num_envs)
    by_key = {(b.env_id, b.episode_id): b for b in aset.branches}
    items = []
    for env_id in aset.env_ids:
        rows = [(b.episode_id, b.seed, b.actions, b.arrays.get(fmt.SOURCE_ACTIONS) if aset.control_mode else None)
                for b in aset.branches if b.env_id == env_id]
        items += [(env_id, backend, size, rows[lo:lo + size], aset.control_mode) for lo in range(0, len(rows), size)]
    result = Verification()
    bar = progress_bar(total=len(by_key), desc="verify", unit="branch", enabled=progress)
    with make_executor(executor, workers, address) as ex, bar:
        for chunk in ex.map(_replay_chunk, items):
            for env_id, episode_id, success, digest in chunk:
                result.add(by_key[(env_id, episode_id)], success, digest)
                bar.update()
    return result
