"""The build's runtime plumbing: the fits' Adam against torch's (the same numbers, step for step),
and no dynamo import."""

import subprocess
import sys

import numpy as np
import torch

from avatar.fitting.optim import ArrayAdam


def test_array_adam_matches_torch_adam_step_for_step():
    """Two parameter groups with their own learning rates (as the body fit's pose and shape),
    a schedule, and float64: the numpy Adam and torch's give the same numbers."""
    rng = np.random.default_rng(0)
    a0, b0, target = rng.normal(size=(7, 3)), rng.normal(size=5), rng.normal(size=(7, 3))
    mine = {"a": a0.copy(), "b": b0.copy()}
    opt_a, opt_b = ArrayAdam({"a": mine["a"]}, lr=0.1), ArrayAdam({"b": mine["b"]}, lr=0.03)
    ta = torch.tensor(a0, requires_grad=True)
    tb = torch.tensor(b0, requires_grad=True)
    theirs = torch.optim.Adam([{"params": [ta]}, {"params": [tb], "lr": 0.03}], lr=0.1)
    steps = 40
    for i in range(steps):
        opt_a.lr = theirs.param_groups[0]["lr"] = 0.1 * (1.0 - 0.5 * i / steps)
        theirs.zero_grad()
        loss = (ta - torch.from_numpy(target)).pow(2).sum() + (tb.sin() * ta[:5, 0]).sum() \
            + tb.pow(4).sum()
        loss.backward()
        theirs.step()
        a, b = mine["a"], mine["b"]
        g_a = 2.0 * (a - target)
        g_a[:5, 0] += np.sin(b)
        g_b = np.cos(b) * a[:5, 0] + 4.0 * b ** 3
        opt_a.step({"a": g_a})
        opt_b.step({"b": g_b})
        np.testing.assert_allclose(mine["a"], ta.detach().numpy(), rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(mine["b"], tb.detach().numpy(), rtol=1e-12, atol=1e-14)


def test_array_adam_first_step():
    x = {"x": np.array([1.0, -2.0])}
    ArrayAdam(x, lr=0.5).step({"x": 2.0 * x["x"]})
    # The first Adam step moves every coordinate by lr against its gradient's sign.
    np.testing.assert_allclose(x["x"], [0.5, -1.5], atol=1e-6)


def test_loading_the_body_model_does_not_import_dynamo():
    code = ("import sys, torch\n"
            "import anny, avatar.stages.fit, avatar.body.model\n"
            "avatar.body.model.load_body_model()\n"
            "print('torch._dynamo' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"

