"""`wmaudit render`: captions that fit narrow panels, and a camera close enough to see the cubes."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from conftest import requires_sim
from PIL import Image, ImageDraw

from worldmodel_audit.present import render

LONG = "no-release-stack closed_steps=50, open_steps=12: failure"


def _clip(label: str, success: bool = False) -> render.Clip:
    frames = np.zeros((3, 128, 128, 3), np.uint8)
    return render.Clip(label, frames, (0, 10, 20), success)


def test_wrapped_lines_fit_the_width_and_keep_every_character() -> None:
    font = render._font(10)
    width_of = ImageDraw.Draw(Image.new("RGB", (1, 1))).textlength
    lines = render._wrap(LONG + " " + "x" * 80, lambda text: width_of(text, font=font), 120)
    assert len(lines) > 2 and all(width_of(line, font=font) <= 120 for line in lines)
    assert "".join(lines).replace(" ", "") == (LONG + "x" * 80).replace(" ", "")


def test_side_by_side_at_128_px_pads_captions_of_different_lengths() -> None:
    frames = render.side_by_side([_clip("valid", True), _clip(LONG)], width=128)
    assert frames.shape[0] == 3 and frames.shape[2] == 128 * 2 + 8
    short_band = frames[0, :, :128]
    # the short caption is padded above, so both frames start at the same row
    assert (frames[0, -128:, :128] == 0).all() and (frames[0, -128:, -128:] == 0).all()
    assert (short_band[: frames.shape[1] - 128] != 0).any()


@requires_sim
@pytest.mark.slow
def test_the_render_camera_shows_the_cube_larger_than_maniskills_default(tmp_path: Path) -> None:
    from worldmodel_audit.dataset.format import load
    from worldmodel_audit.sim.simulator import Simulator
    from worldmodel_audit.tasks import get_task

    unit = load(None, verify=False).select(task="PickCube-v1")[0]

    def red_pixels(task: object) -> int:
        with Simulator(task, render=True) as sim:
            frames, _ = sim.frames(unit.seed, unit.positive.actions, (0,))
        f = render._resize(frames, 128)[0].astype(int)
        return int(((f[..., 0] > 120) & (f[..., 1] < 50) & (f[..., 2] < 50)).sum())  # the red cube

    task = get_task("PickCube-v1")
    ours, default = red_pixels(task), red_pixels(dataclasses.replace(task, render_camera=None))
    assert ours >= 1.5 * default > 0
