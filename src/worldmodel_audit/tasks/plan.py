"""Phase-annotated action sequences: what experts emit and what operators edit."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# pd_ee_delta_pos: one action unit moves the end effector target by this many metres.
METRES_PER_ACTION_UNIT = 0.1
GRIPPER_OPEN = 1.0
GRIPPER_CLOSED = -1.0


@dataclass(frozen=True)
class Phase:
    """A named half-open step interval [start, stop) of a plan."""

    name: str
    start: int
    stop: int

    @property
    def steps(self) -> range:
        return range(self.start, self.stop)

    def __len__(self) -> int:
        return self.stop - self.start


@dataclass(frozen=True)
class Plan:
    """An action sequence of shape [H, A] with its phase boundaries."""

    actions: np.ndarray
    phases: tuple[Phase, ...]

    @classmethod
    def from_labels(cls, actions: np.ndarray, labels: list[str]) -> Plan:
        """Build a plan from one phase label per step (consecutive runs become phases)."""
        phases: list[Phase] = []
        for t, name in enumerate(labels):
            if phases and phases[-1].name == name:
                phases[-1] = Phase(name, phases[-1].start, t + 1)
            else:
                phases.append(Phase(name, t, t + 1))
        return cls(np.asarray(actions, dtype=np.float32), tuple(phases))

    @property
    def horizon(self) -> int:
        return int(self.actions.shape[0])

    def has(self, name: str) -> bool:
        return any(p.name == name for p in self.phases)

    def phase(self, name: str) -> Phase:
        """The first phase called `name` (KeyError when the plan never reached it)."""
        for p in self.phases:
            if p.name == name:
                return p
        raise KeyError(f"plan has no phase {name!r} (phases: {[p.name for p in self.phases]})")

    def to_json(self) -> list[dict]:
        return [{"name": p.name, "start": p.start, "stop": p.stop} for p in self.phases]

    @classmethod
    def from_json(cls, actions: np.ndarray, phases: list[dict]) -> Plan:
        return cls(np.asarray(actions, dtype=np.float32),
                   tuple(Phase(str(p["name"]), int(p["start"]), int(p["stop"])) for p in phases))
