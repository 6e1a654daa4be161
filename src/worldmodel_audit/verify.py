"""Re-verify an audit set: replay every branch from reset(seed) and compare labels and data."""

from __future__ import annotations

from dataclasses import dataclass, field

from worldmodel_audit import audit_set as fmt
from worldmodel_audit.audit_set import AuditSet
from worldmodel_audit.build import simulator_for
from worldmodel_audit.executor import make_executor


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


def _replay_one(item: tuple[str, str, int, int, object]) -> tuple[str, int, bool, str]:
    env_id, backend, episode_id, seed, actions = item
    rollout = simulator_for(env_id, backend).replay(seed, actions)
    return env_id, episode_id, rollout.succeeded, fmt.data_sha256(fmt.rollout_arrays(rollout))


def verify(aset: AuditSet, workers: int = 1, progress: bool | None = None, executor: str = "local",
           address: str | None = None) -> Verification:
    """Replay all branches (on the set's recorded sim backend) and count agreements."""
    from tqdm import tqdm

    backend = aset.manifest.get("build", {}).get("sim_backend", "cpu")
    by_key = {(b.env_id, b.episode_id): b for b in aset.branches}
    items = [(b.env_id, backend, b.episode_id, b.seed, b.actions) for b in aset.branches]
    result = Verification()
    disable = None if progress is None else not progress
    bar = tqdm(total=len(items), desc="verify", unit="branch", disable=disable)
    with make_executor(executor, workers, address) as ex, bar:
        for env_id, episode_id, success, digest in ex.map(_replay_one, items):
            branch = by_key[(env_id, episode_id)]
            result.total += 1
            result.label_agree += success == branch.success
            result.data_agree += digest == branch.meta["data_sha256"]
            if success != branch.success or digest != branch.meta["data_sha256"]:
                result.disagreements.append({"env_id": env_id, "episode_id": episode_id, "unit_id": branch.unit_id,
                                             "role": branch.role, "operator": branch.operator,
                                             "stored_success": branch.success, "replayed_success": success})
            bar.update()
    return result
