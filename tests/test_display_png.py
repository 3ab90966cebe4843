"""PNG writer: decodes back to the same pixels with nothing but zlib, and refuses bad input."""

from __future__ import annotations

import numpy as np
import pytest

from appliance.display import DisplayError, encode_png, write_png
from display_helpers import decode_png


def test_random_image_round_trips(tmp_path):
    rng = np.random.default_rng(7)
    image = rng.integers(0, 256, size=(37, 53, 3), dtype=np.uint8)
    path = tmp_path / "frame.png"
    write_png(path, image)
    assert np.array_equal(decode_png(path.read_bytes()), image)
    assert [p.name for p in tmp_path.iterdir()] == ["frame.png"]  # no partial file left behind


def test_smooth_image_round_trips_and_compresses():
    ramp = np.linspace(0, 255, 640).astype(np.uint8)
    image = np.stack([np.tile(ramp, (480, 1))] * 3, axis=2)
    data = encode_png(image)
    assert np.array_equal(decode_png(data), image)
    assert len(data) < image.nbytes / 20


@pytest.mark.parametrize("bad", [np.zeros((4, 4), np.uint8), np.zeros((4, 4, 4), np.uint8),
                                 np.zeros((4, 4, 3), np.float32), np.zeros((0, 4, 3), np.uint8)])
def test_bad_images_are_refused(bad):
    with pytest.raises(DisplayError, match="PNG"):
        encode_png(bad)


def test_unwritable_path_names_the_file(tmp_path):
    with pytest.raises(DisplayError, match="cannot write .*missing"):
        write_png(tmp_path / "missing" / "frame.png", np.zeros((2, 2, 3), np.uint8))
