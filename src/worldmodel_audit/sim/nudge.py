"""Another machine, emulated: every reset(seed) in this process lands a few ulps away from where it lands here, as
it does on another CPU family (measured: 1 ulp on 6 of the shipped set's 150 bases on an AMD EPYC). What the
portability tests and `benchmarks/bench_portable.py` run the audit under; never used by the audit itself."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import numpy as np

from worldmodel_audit.sim.arrays import flatten_state_dict
from worldmodel_audit.sim.simulator import Simulator
from worldmodel_audit.sim.start import ulp_shift


@contextlib.contextmanager
def nudged_resets(ulps: int = 2, offset: float = 0.0) -> Iterator[None]:
    """Within the block, each reset moves every position, orientation and joint position of env 0 by `ulps` ulps
    (plus `offset`) before the recorded start is compared and reached (one env: the CPU backend)."""
    reach = Simulator._reach

    def nudged(self: Simulator, starts):
        current = flatten_state_dict(self.env.unwrapped.get_state_dict())
        moved = {}
        for key, part in self.perturbable().items():
            value = current[key][0].copy()
            value[part] = ulp_shift(value[part], np.full(value[part].shape, ulps)) + np.float32(offset)
            moved[key] = value
        self._set_entries(current, {0: moved})  # and the controllers derived from the nudged joints, as reset does
        return reach(self, starts)

    Simulator._reach = nudged  # type: ignore[method-assign]
    try:
        yield
    finally:
        Simulator._reach = reach  # type: ignore[method-assign]
