"""The offscreen display on real capture: frames of both shared skeleton families, checked by
pixels and saved as PNG (the screenshot a person looks at)."""

from __future__ import annotations

import os

import numpy as np
import pytest

from appliance.display import Scene, open_display, write_png
from appliance.motion import figure_height, load_bvh
from display_helpers import decode_png, figure_mask

pytestmark = pytest.mark.hil

WIDTH, HEIGHT = 1280, 720


def _dance(display, motion, first: int, last: int, status: str) -> np.ndarray:
    positions = motion.world_positions()
    height = figure_height(motion)
    for frame in range(first, last):
        display.draw(Scene(positions[frame], motion.parents, height, status=status,
                           user_intensity=0.7, motion_intensity=0.4, joint_names=motion.joint_names,
                           time=frame * motion.frame_time))
    return display.snapshot()


@pytest.mark.parametrize("which", ["modern_bvh", "salsa_bvh"])
def test_real_capture_frame_shows_the_dancer(which, request, tmp_path):
    motion = load_bvh(request.getfixturevalue(which)).slice(0, 90)
    display = open_display("offscreen", WIDTH, HEIGHT)
    try:
        first = _dance(display, motion, 0, 30, f"{motion.name}  sensor: replay  60 fps")
        later = _dance(display, motion, 30, 90, f"{motion.name}  sensor: replay  60 fps")
    finally:
        display.close()
    for image in (first, later):
        mask = figure_mask(image)
        rows, cols = np.nonzero(mask)
        assert mask.sum() > 0.015 * mask.size, "too few figure pixels"
        assert 0.25 * WIDTH < cols.mean() < 0.75 * WIDTH
        assert rows.min() > 0.05 * HEIGHT and rows.max() - rows.min() > 0.35 * HEIGHT
    assert (figure_mask(first) ^ figure_mask(later)).sum() > 2000, "the dancer did not move"
    out = tmp_path / f"{motion.name}.png"
    write_png(out, later)
    assert np.array_equal(decode_png(out.read_bytes()), later)
    keep = os.environ.get("DANCEBOX_SCREENSHOT_DIR")
    if keep:
        write_png(os.path.join(keep, f"display_{motion.name}.png"), later)
