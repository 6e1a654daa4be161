"""Plugin overhead and scoring throughput, measured side by side in one run.

  python benchmarks/bench_plugin.py [--repeats 3]

* wall time of `pytest --world-model=<small MLP checkpoint>` on the shipped set ÷ bare pytest running the same
  number of trivial parametrised tests, with the set verified on every run: first run (the whole set hashed and
  stamped, then scored), stamped but cold scores, and warm (stamp and scores cached);
* the same checkpoint behind a `factory.py:make` spec, which runs in a scoring child process (user code): stamped
  with cold scores, and warm;
* batched scoring throughput of the same small torch model (candidates/s).
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

from worldmodel_audit.dataset.format import REFERENCE_SET, load
from worldmodel_audit.models import checkpoint
from worldmodel_audit.models.mlp import MLPScorer
from worldmodel_audit.models.protocol import LoadedModel
from worldmodel_audit.models.scoring import score_branches

DIMS = {"PickCube-v1": 42, "StackCube-v1": 48, "PushCube-v1": 35}


def small_checkpoint(folder: Path) -> Path:
    torch.manual_seed(0)
    config = {"hidden": 64, "tasks": {t: {"obs_dim": d, "goal_dim": 3, "horizon": 50, "action_dim": 4}
                                      for t, d in DIMS.items()}}
    return checkpoint.save(folder / "mlp.safetensors", "mlp", config, MLPScorer(config).state_dict())


def factory_file(folder: Path, ckpt: Path) -> Path:
    """A `file.py:make` spec that loads `ckpt` (user code: it runs in a scoring child), cached by the file's hash."""
    path = folder / "factory.py"
    path.write_text("from worldmodel_audit.core.fileio import sha256_file\n"
                    "from worldmodel_audit.models import checkpoint\n\n\n"
                    f"def make():\n    model = checkpoint.load({str(ckpt)!r})\n"
                    f"    model.content_hash = 'bench-' + sha256_file({str(ckpt)!r})\n    return model\n")
    return path


def timed(cmd: list[str], cwd: Path) -> float:
    start = time.perf_counter()
    subprocess.run(cmd, cwd=cwd, capture_output=True, check=False)
    return time.perf_counter() - start


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="wmaudit-bench-"))
    ckpt = small_checkpoint(tmp)
    n_tests = len(load(REFERENCE_SET, verify=False).select(split="test")) + 5
    (tmp / "test_trivial.py").write_text(
        f"import pytest\n\n@pytest.mark.parametrize('i', range({n_tests}))\ndef test_trivial(i):\n    assert i >= 0\n")
    pytest = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider"]
    code = f"{factory_file(tmp, ckpt)}:make"
    bare, first, stamped, warm, child_cold, child_warm = [], [], [], [], [], []
    for r in range(args.repeats):
        cache = tmp / f"cache{r}"
        bare.append(timed([*pytest, "test_trivial.py"], tmp))
        first.append(timed([*pytest, f"--world-model={ckpt}", f"--audit-cache-dir={cache}"], tmp))
        warm.append(timed([*pytest, f"--world-model={ckpt}", f"--audit-cache-dir={cache}"], tmp))
        for scores in cache.glob("*.npz"):
            scores.unlink()
        stamped.append(timed([*pytest, f"--world-model={ckpt}", f"--audit-cache-dir={cache}"], tmp))
        child_cold.append(timed([*pytest, f"--world-model={code}", f"--audit-cache-dir={cache}"], tmp))
        child_warm.append(timed([*pytest, f"--world-model={code}", f"--audit-cache-dir={cache}"], tmp))
    b, f, s, w, cc, cw = (statistics.median(x) for x in (bare, first, stamped, warm, child_cold, child_warm))
    print(f"bare pytest, {n_tests} trivial tests            : {b:6.2f} s")
    print(f"pytest --world-model, first run (stamping) : {f:6.2f} s   ratio {f / b:.2f}")
    print(f"pytest --world-model, stamped, cold scores : {s:6.2f} s   ratio {s / b:.2f}  (target <= 5)")
    print(f"pytest --world-model, warm                 : {w:6.2f} s   ratio {w / b:.2f}")
    print(f"factory.py:make (child), stamped, cold     : {cc:6.2f} s   ratio {cc / b:.2f}  (target <= 5)")
    print(f"factory.py:make (child), warm              : {cw:6.2f} s   ratio {cw / b:.2f}")

    aset = load(REFERENCE_SET, verify=False)
    model = LoadedModel(checkpoint.load(ckpt), str(ckpt), "bench")
    for batch_size in (64, 256, 1024):
        start = time.perf_counter()
        score_branches(model, aset.branches, batch_size=batch_size)
        dt = time.perf_counter() - start
        print(f"scoring throughput, batch {batch_size:4d}     : {len(aset.branches) / dt:8.0f} candidates/s "
              f"({len(aset.branches)} candidates, torch threads {torch.get_num_threads()})")


if __name__ == "__main__":
    main()
