"""Rendering branches side by side: replay each from reset(seed) with RGB rendering, label it, and write a GIF,
an MP4 or a PNG filmstrip. Used by `wmaudit render` and by the HTML report.

Rendering runs on the CPU with the Vulkan software driver: the first frame of a process takes seconds, then
≈ 55–90 ms per 512×512 frame.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from worldmodel_audit.core.defaults import MAX_RENDER_WIDTH
from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.core.fileio import atomic_path
from worldmodel_audit.core.progress import progress_bar
from worldmodel_audit.sim.pool import simulator_for
from worldmodel_audit.sim.replay import ReplaySource, Starts

FORMATS = (".gif", ".mp4", ".png")
FILMSTRIP_STEPS = 6


@dataclass(frozen=True)
class Clip:
    """One branch's rendered frames, with a label and the simulator's verdict."""

    label: str
    frames: np.ndarray  # [K, H, W, 3] uint8
    steps: tuple[int, ...]
    success: bool


def render_clips(env_id: str, seed: int, branches: Sequence[tuple[str, np.ndarray]], at: Sequence[int] | None = None,
                 source: ReplaySource | None = None, progress: bool | None = None) -> list[Clip]:
    """Replay each (label, actions) from `source`'s recorded start of (task, seed), on its physics and in its
    control mode (default: the CPU backend, tasks' own mode, no recorded start), and render it after the steps `at`
    (default: every step)."""
    source = source or Starts()
    sim = simulator_for(env_id, source.sim_backend, render=True, control_mode=source.control_mode)
    start = source.recorded_start(env_id, seed)
    clips = []
    for label, actions in progress_bar(branches, desc=f"render {env_id} seed {seed}", unit="branch",
                                       enabled=progress):
        steps = tuple(range(len(actions) + 1)) if at is None else tuple(sorted(set(at)))
        frames, success = sim.frames(seed, actions, steps, start)
        clips.append(Clip(label, frames, steps, success))
    return clips


def filmstrip_steps(horizon: int, count: int = FILMSTRIP_STEPS) -> tuple[int, ...]:
    """`count` evenly spaced steps from 0 to the horizon, both ends included."""
    return tuple(round(float(x)) for x in np.linspace(0, horizon, count))


def _font(size: int) -> Any:
    from PIL import ImageFont

    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # pragma: no cover - Pillow < 10.1
        return ImageFont.load_default()


def _caption(frame: np.ndarray, lines: Sequence[str], color: tuple[int, int, int]) -> np.ndarray:
    """The frame with a caption band above it; lines wider than the frame wrap (a long word breaks)."""
    from PIL import Image, ImageDraw

    size, margin = max(10, min(frame.shape[1] // 24, 16)), 4
    font = _font(size)
    measure = ImageDraw.Draw(Image.new("RGB", (1, 1)))
    wrapped = [(part, i == 0) for i, line in enumerate(lines)
               for part in _wrap(line, lambda text: measure.textlength(text, font=font), frame.shape[1] - 2 * margin)]
    band = Image.new("RGB", (frame.shape[1], (size + 4) * len(wrapped) + 6), (255, 255, 255))
    draw = ImageDraw.Draw(band)
    for i, (text, first) in enumerate(wrapped):
        draw.text((margin, 3 + i * (size + 4)), text, fill=color if first else (60, 60, 60), font=font)
    return np.concatenate([np.asarray(band), frame], axis=0)


def _wrap(text: str, width_of: Any, width: float) -> list[str]:
    """Greedy word wrap to `width` pixels; a word wider than a line is broken between characters."""
    lines: list[str] = []
    for word in text.split():
        candidate = f"{lines[-1]} {word}" if lines else word
        if lines and width_of(candidate) <= width:
            lines[-1] = candidate
            continue
        lines.append("")
        for char in word:
            if lines[-1] and width_of(lines[-1] + char) > width:
                lines.append("")
            lines[-1] += char
    return lines or [""]


def _verdict(clip: Clip) -> tuple[str, tuple[int, int, int]]:
    return ("success" if clip.success else "failure"), ((20, 130, 40) if clip.success else (190, 30, 30))


def _resize(frames: np.ndarray, width: int | None) -> np.ndarray:
    if width is None or frames.shape[2] == width:
        return frames
    from PIL import Image

    height = round(frames.shape[1] * width / frames.shape[2])
    return np.stack([np.asarray(Image.fromarray(f).resize((width, height), Image.LANCZOS)) for f in frames])


def side_by_side(clips: Sequence[Clip], width: int | None = None, gap: int = 8) -> np.ndarray:
    """[K, H', W', 3]: the clips' frames next to each other, each captioned with its label, step and verdict."""
    n = min(len(c.frames) for c in clips)
    panels = []
    for c in clips:
        frames = _resize(c.frames[:n], width)
        verdict, color = _verdict(c)
        panels.append(np.stack([_caption(f, [f"{c.label}: {verdict}", f"step {c.steps[k]}"], color)
                                for k, f in enumerate(frames)]))
    height = max(panel.shape[1] for panel in panels)  # captions wrapped to different line counts
    panels = [np.pad(panel, ((0, 0), (height - panel.shape[1], 0), (0, 0), (0, 0)), constant_values=255)
              for panel in panels]
    spacer = np.full((n, height, gap, 3), 255, np.uint8)
    parts = [p for panel in panels for p in (panel, spacer)][:-1]
    return np.concatenate(parts, axis=2)


def filmstrip(clips: Sequence[Clip], width: int | None = 192, gap: int = 4) -> np.ndarray:
    """One image: a row of frames per clip (valid branch above the invalid one) under a label-and-verdict band."""
    rows = []
    for c in clips:
        verdict, color = _verdict(c)
        cells = [_caption(f, [f"step {c.steps[k]}"], (60, 60, 60)) for k, f in enumerate(_resize(c.frames, width))]
        spacer = np.full((cells[0].shape[0], gap, 3), 255, np.uint8)
        row = np.concatenate([p for cell in cells for p in (cell, spacer)][:-1], axis=1)
        rows.append(_caption(row, [f"{c.label}: {verdict}"], color))
    spacer = np.full((gap * 2, rows[0].shape[1], 3), 255, np.uint8)
    return np.concatenate([p for row in rows for p in (row, spacer)][:-1], axis=0)


def write(frames: np.ndarray, path: str | os.PathLike, fps: int = 10) -> Path:
    """Write frames [K, H, W, 3] (or one image [H, W, 3]) as GIF, MP4 or PNG, atomically."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in FORMATS:
        raise AuditError(f"{path}: output must end in {', '.join(FORMATS)}")
    from PIL import Image

    with atomic_path(path) as tmp:
        if suffix == ".png":
            Image.fromarray(frames if frames.ndim == 3 else frames[-1]).save(tmp, optimize=True)
        elif suffix == ".gif":
            images = [Image.fromarray(f).quantize(colors=128, method=Image.Quantize.MEDIANCUT) for f in frames]
            images[0].save(tmp, save_all=True, append_images=images[1:], duration=int(1000 / fps), loop=0,
                           optimize=True)
        else:
            import imageio.v2 as imageio

            even = frames[:, : frames.shape[1] // 2 * 2, : frames.shape[2] // 2 * 2]  # yuv420p needs even sizes
            imageio.mimwrite(tmp, list(even), fps=fps, codec="libx264", macro_block_size=1)
    return path


def branch_choices(unit: Any, branch: str) -> list[tuple[str, np.ndarray]]:
    """(label, actions) for `positive`, an operator name (with the valid branch beside it) or `all`."""
    valid = ("valid", unit.positive.actions)
    negatives = [(f"{b.operator} {params_text(b.params)}", b.actions) for b in unit.negatives]
    if branch == "positive":
        return [valid]
    if branch == "all":
        return [valid, *negatives]
    picked = [(f"{b.operator} {params_text(b.params)}", b.actions) for b in unit.negatives if b.operator == branch]
    if not picked:
        names = ", ".join(sorted({b.operator for b in unit.negatives}))
        raise AuditError(f"unit {unit.unit_id} has no {branch!r} branch; choose positive, all or one of: {names}")
    return [valid, *picked]


def params_text(params: dict[str, int]) -> str:
    return ", ".join(f"{k}={v}" for k, v in params.items())


def render_to(path: str | os.PathLike, env_id: str, seed: int, branches: Sequence[tuple[str, np.ndarray]],
              source: ReplaySource | None = None, width: int | None = None, stride: int = 1, fps: int = 10) -> Path:
    """Render branches side by side to `path` (.gif/.mp4: every `stride`-th step; .png: a filmstrip), replayed as
    `source` (a set or counterexample) replays them."""
    suffix = Path(path).suffix.lower()
    if suffix not in FORMATS:
        raise AuditError(f"{path}: output must end in {', '.join(FORMATS)}")
    if width is not None and not 16 <= width <= MAX_RENDER_WIDTH:
        raise AuditError(f"--width must be from 16 to {MAX_RENDER_WIDTH} pixels, got {width}")
    horizon = len(branches[0][1])
    at = filmstrip_steps(horizon) if suffix == ".png" else tuple(range(0, horizon + 1, max(1, stride)))
    clips = render_clips(env_id, seed, branches, at, source)
    image = filmstrip(clips, width or 192) if suffix == ".png" else side_by_side(clips, width)
    return write(image, path, fps=fps)
