"""What the training scripts share (avatar.models.training)."""

import numpy as np
import pytest
import torch

from avatar.models.training import colour_jitter, run_fraction, set_cosine_lr


def test_run_fraction_over_steps_or_time():
    assert run_fraction(0, 0.0, 100, 60.0) == 0.0
    assert run_fraction(50, 1.0, 100, 60.0) == 0.5  # the step budget decides when set
    assert run_fraction(100, 1.0, 100, 60.0) is None
    assert run_fraction(7, 30.0, 0, 60.0) == 0.5  # no step budget: the time decides
    assert run_fraction(7, 61.0, 0, 60.0) is None
    assert run_fraction(7, 61.0, 100, 60.0) is None  # either budget spent stops the run


def test_cosine_lr_runs_from_the_base_rate_to_five_percent():
    opt = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=1.0)
    assert set_cosine_lr(opt, 0.01, 0.0) == pytest.approx(0.01)
    assert opt.param_groups[0]["lr"] == pytest.approx(0.01)
    assert set_cosine_lr(opt, 0.01, 0.5) == pytest.approx(0.01 * 0.525)
    assert set_cosine_lr(opt, 0.01, 1.0) == pytest.approx(0.0005)


def test_colour_jitter_scales_rgb_only_and_copies():
    image = torch.full((2, 5, 4, 4), 0.5)
    out = colour_jitter(image, np.random.default_rng(0))
    assert float(image.max()) == 0.5  # the input is untouched
    np.testing.assert_array_equal(out[:, 3:], image[:, 3:])
    gains = out[:, :3, 0, 0] / 0.5
    assert float(gains.min()) >= 0.75 and float(gains.max()) <= 1.25
    assert torch.all(out[:, :3] == out[:, :3, :1, :1])  # one gain per image and channel
