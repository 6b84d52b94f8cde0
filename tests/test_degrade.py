"""avatar.synth.degrade: what real photos do to a render, drawn from a seeded generator."""

from __future__ import annotations

import numpy as np
import pytest

from avatar.synth.degrade import KINDS, Degradation, degrade


def _photo(size: int = 96) -> np.ndarray:
    yy, xx = np.mgrid[0:size, 0:size]
    return np.stack((xx * 2 % 256, yy * 2 % 256, (xx + yy) % 256), axis=-1).astype(np.uint8)


def test_the_same_seed_gives_the_same_photo_and_the_input_is_untouched():
    photo = _photo()
    before = photo.copy()
    a, kinds_a = degrade(photo, np.random.default_rng(3))
    b, kinds_b = degrade(photo, np.random.default_rng(3))
    np.testing.assert_array_equal(a, b)
    assert kinds_a == kinds_b
    np.testing.assert_array_equal(photo, before)


def test_no_chance_changes_nothing_and_every_chance_applies_every_kind():
    photo = _photo()
    none = Degradation(**{kind: 0.0 for kind in KINDS})
    out, kinds = degrade(photo, np.random.default_rng(0), none)
    assert kinds == () and np.array_equal(out, photo)
    every = Degradation(**{kind: 1.0 for kind in KINDS})
    for seed in range(5):
        out, kinds = degrade(photo, np.random.default_rng(seed), every)
        assert kinds == KINDS
        assert out.shape == photo.shape and out.dtype == np.uint8
        assert np.abs(out.astype(int) - photo).mean() > 5


def test_only_rgb_images():
    with pytest.raises(ValueError, match="degrade takes an"):
        degrade(np.zeros((8, 8), np.uint8), np.random.default_rng(0))
