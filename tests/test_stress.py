"""Numerical stability of the evaluation: the metrics never emit NaN/Inf on generated people."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from avatar.eval.metrics import evaluate_shapes, normal_consistency
from avatar.synth.people import pose_tensor, sample_person


@pytest.mark.slow
def test_metrics_stay_finite_over_1000_random_people(body_model):
    """1000 seeds (extreme phenotypes and poses included): the posed body against a jittered,
    shifted copy of itself; normal maps on every 50th."""
    for seed in range(1000):
        spec = sample_person(seed)
        phen = torch.tensor([spec.phenotypes], dtype=torch.float32)
        with torch.no_grad():
            v = body_model(phen, pose_tensor(spec, body_model)).vertices[0].numpy().astype(np.float64)
        rng = np.random.default_rng(seed)
        pred = v + rng.normal(0, 0.005, v.shape) + rng.normal(0, 0.02, 3)
        res = evaluate_shapes(pred, body_model.faces, v, body_model.faces, n=1000, seed=seed,
                              icp_iterations=5)
        values = [x for x in res.values() if isinstance(x, float)]
        assert np.isfinite(values).all(), (seed, res)
        if seed % 50 == 0:
            total, per_view = normal_consistency(pred, body_model.faces, v, body_model.faces, size=256)
            assert np.isfinite(total) and np.isfinite(per_view).all(), seed
