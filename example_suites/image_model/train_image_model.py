"""An image world-model scorer, trained for a minute and audited like any other model file.

    python example_suites/image_model/train_image_model.py --out image_model.pt     # ≈ 60 s on 2 CPU cores
    pytest --world-model=image_model.pt --audit-report-only

A small CNN encodes the sensor camera images at s0 (`Batch.rgb0`, every camera of the task, averaged), the code
sets the initial state of a GRU over the actions, and a head gives the success probability. It is trained on the
train split's start images and actions only (positives, paired negatives and random failures; a logistic loss
plus a pairwise term per unit), and saved as TorchScript whose `forward(rgb0, actions)` takes the images by name,
which is what declares that it observes images. It need not be good: it shows the whole path.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

import worldmodel_audit as wma
from worldmodel_audit.core.fileio import atomic_path

HIDDEN = 64


class ImageScorer(nn.Module):
    """q(rgb0, a_{0:H}): CNN over each camera's image at s0 (mean over cameras) -> GRU over actions -> P(success)."""

    def __init__(self, hidden: int = HIDDEN, action_dim: int = 4):
        super().__init__()
        self.encoder = nn.Sequential(
            nn.Conv2d(3, 16, 5, stride=2, padding=2), nn.ReLU(),
            nn.Conv2d(16, 32, 3, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(32, 32, 3, stride=2, padding=1), nn.ReLU(),
            nn.AdaptiveAvgPool2d(4), nn.Flatten(), nn.Linear(32 * 16, hidden), nn.Tanh())
        self.gru = nn.GRU(action_dim, hidden, batch_first=True)
        self.head = nn.Linear(hidden, 1)

    def logits(self, rgb0: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        b, cams, h, w, c = rgb0.shape
        images = rgb0.reshape(b * cams, h, w, c).permute(0, 3, 1, 2).float() / 255.0
        code = self.encoder(F.avg_pool2d(images, 2)).reshape(b, cams, -1).mean(dim=1)
        _, last = self.gru(actions, code.unsqueeze(0).contiguous())
        return self.head(last[0]).squeeze(1)

    def forward(self, rgb0: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.logits(rgb0, actions))


def training_data(aset: wma.AuditSet) -> dict[str, dict[str, np.ndarray]]:
    """Per task: the train split's start images, actions, labels and unit index (a unit's branches share a start)."""
    units = aset.select(split="train")
    index = {u.unit_id: i for i, u in enumerate(units)}
    out: dict[str, dict[str, list]] = {}
    for branch in [b for u in units for b in (u.positive, *u.negatives)] + aset.random_failures:
        rows = out.setdefault(branch.env_id, {"rgb0": [], "actions": [], "label": [], "unit": []})
        rows["rgb0"].append(branch.start_images(("rgb",))["rgb"])
        rows["actions"].append(branch.actions)
        rows["label"].append(float(branch.success))
        rows["unit"].append(index[branch.unit_id])
    return {env_id: {k: np.stack(v) for k, v in rows.items()} for env_id, rows in out.items()}


def loss_on(model: ImageScorer, data: dict[str, np.ndarray], pick: np.ndarray) -> torch.Tensor:
    """Logistic loss, plus a pairwise term: each positive above the other branches of its unit in the batch."""
    logits = model.logits(torch.from_numpy(data["rgb0"][pick]), torch.from_numpy(data["actions"][pick]))
    label = torch.from_numpy(data["label"][pick]).float()
    loss = F.binary_cross_entropy_with_logits(logits, label, pos_weight=torch.tensor(4.0))
    unit = torch.from_numpy(data["unit"][pick])
    pairs = (unit[:, None] == unit[None, :]) & (label[:, None] > label[None, :])
    if pairs.any():
        loss = loss + F.softplus(-(logits[:, None] - logits[None, :])[pairs]).mean()
    return loss


def train(aset: wma.AuditSet, seconds: float, steps: int | None, batch: int = 32, seed: int = 0) -> ImageScorer:
    """Adam on batches of one task at a time (tasks differ in their number of cameras), for `seconds` or `steps`."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    data = training_data(aset)
    tasks = sorted(data)
    model = ImageScorer(action_dim=next(iter(data.values()))["actions"].shape[-1])  # a converted set's width too
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    start, step = time.perf_counter(), 0
    while time.perf_counter() - start < seconds and (steps is None or step < steps):
        task = data[tasks[step % len(tasks)]]
        pick = _batch_of_units(task["unit"], batch, rng)
        loss = loss_on(model, task, pick)
        opt.zero_grad()
        loss.backward()
        opt.step()
        step += 1
        if step % 25 == 0:
            print(f"step {step}: loss {loss.item():.4f} ({time.perf_counter() - start:.0f} s)", flush=True)
    print(f"trained {step} steps in {time.perf_counter() - start:.1f} s")
    return model.eval()


def _batch_of_units(units: np.ndarray, size: int, rng: np.random.Generator) -> np.ndarray:
    """Every branch of a few random units: positives and their negatives land in the same batch."""
    order = rng.permutation(np.unique(units))
    picked: list[int] = []
    for u in order:
        picked += np.flatnonzero(units == u).tolist()
        if len(picked) >= size:
            break
    return np.asarray(picked)


def save(model: ImageScorer, out: Path, tasks: list[str], control_mode: str | None = None) -> Path:
    """TorchScript with the record the loader reads (`tasks`, `score_kind`, and a converted set's `control_mode`,
    so it is audited only on sets in that mode), written atomically."""
    record = json.dumps({"tasks": tasks, "score_kind": "probability",
                         **({"control_mode": control_mode} if control_mode else {})})
    with atomic_path(out) as tmp:
        torch.jit.save(torch.jit.script(model), str(tmp), _extra_files={"worldmodel_audit.json": record})
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("image_model.pt"))
    p.add_argument("--set", default="reference", help="an audit set with rgb observations (default: the shipped one)")
    p.add_argument("--seconds", type=float, default=60.0, help="training time (default: %(default)s)")
    p.add_argument("--steps", type=int, default=None, help="stop after this many steps (default: no limit)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1: small convolutions gain "
                                                           "little from more, and lose much on a busy machine)")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    aset = wma.load_audit_set(args.set)
    if aset.observations is None:
        raise SystemExit(f"{aset.label} has no camera observations; add them first: "
                         f"wmaudit add-observations --set {aset.label} --obs rgb")
    model = train(aset, args.seconds, args.steps)
    print(f"wrote {save(model, args.out, aset.env_ids, aset.control_mode)}; audit it: pytest --world-model={args.out}")


if __name__ == "__main__":
    main()
