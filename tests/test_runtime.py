"""The build's runtime plumbing: the fits' Adam against torch's (the same numbers, step for step),
and no dynamo import."""

import subprocess
import sys

import torch

from avatar.fitting.optim import Adam


def _run(make, steps=40):
    torch.manual_seed(0)
    a = torch.randn(7, 3, requires_grad=True)
    b = torch.randn(5, requires_grad=True)
    target = torch.randn(7, 3)
    opt = make([{"params": [a]}, {"params": [b], "lr": 0.03}])
    trace = []
    for i in range(steps):
        opt.param_groups[0]["lr"] = 0.1 * (1.0 - 0.5 * i / steps)  # a schedule, as the face fit's
        opt.zero_grad()
        loss = (a - target).pow(2).sum() + (b.sin() * a[:5, 0]).sum() + b.pow(4).sum()
        loss.backward()
        if i % 7 == 3:
            b.grad = None  # a parameter without a gradient is left alone, its moments kept
        opt.step()
        trace.append((a.detach().clone(), b.detach().clone()))
    return trace


def test_adam_matches_torch_bit_for_bit():
    ours = _run(lambda groups: Adam(groups, lr=0.1))
    theirs = _run(lambda groups: torch.optim.Adam(groups, lr=0.1))
    for (a1, b1), (a2, b2) in zip(ours, theirs):
        assert torch.equal(a1, a2) and torch.equal(b1, b2)


def test_adam_single_group_of_tensors():
    x = torch.tensor([1.0, -2.0], requires_grad=True)
    opt = Adam([x], lr=0.5)
    opt.zero_grad()
    x.pow(2).sum().backward()
    opt.step()
    # The first Adam step moves every coordinate by lr against its gradient's sign.
    assert torch.allclose(x.detach(), torch.tensor([0.5, -1.5]), atol=1e-6)


def test_the_fits_do_not_import_dynamo():
    code = ("import sys, torch\n"
            "from avatar.fitting.optim import Adam\n"
            "x = torch.zeros(3, requires_grad=True); o = Adam([x], lr=0.1)\n"
            "x.sum().backward(); torch.nn.utils.clip_grad_norm_([x], 1.0); o.step()\n"
            "import anny, avatar.stages.fit, avatar.body.model\n"
            "print('torch._dynamo' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"

