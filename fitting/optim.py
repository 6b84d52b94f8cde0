"""The fits' optimiser: Adam on named numpy arrays, the same arithmetic as
``torch.optim.Adam`` on a CPU (no weight decay, no AMSGrad; the tests hold it to torch's step
for step), for fits whose gradients are analytic (the body and face fits), and gradient
clipping as ``torch.nn.utils.clip_grad_norm_``.
"""

from __future__ import annotations

import numpy as np


class ArrayAdam:
    """Adam over named numpy arrays, updated in place: ``torch.optim.Adam``'s arithmetic
    (float64; the body and face fits).

    Args:
        params: {name: float array}; the arrays are changed in place by :meth:`step`.
        lr: the learning rate (:attr:`lr` may be changed between steps: a schedule).
        betas: the moments' decay rates. eps: added to the second moment's root.
    """

    def __init__(self, params: dict, lr: float, betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8) -> None:
        self.params, self.lr, self.betas, self.eps = params, float(lr), betas, eps
        self._moments = {n: (np.zeros_like(p), np.zeros_like(p)) for n, p in params.items()}
        self._count = 0

    def step(self, grads: dict) -> None:
        """One update of every parameter from ``grads`` ({name: array of its shape})."""
        beta1, beta2 = self.betas
        self._count += 1
        step_size = self.lr / (1 - beta1 ** self._count)
        root = (1 - beta2 ** self._count) ** 0.5
        for name, p in self.params.items():
            g = grads[name]
            m, v = self._moments[name]
            m += (1 - beta1) * (g - m)
            v *= beta2
            v += (1 - beta2) * g * g
            p -= step_size * m / (np.sqrt(v) / root + self.eps)


def clip_grad_norm(grads: dict, max_norm: float) -> dict:
    """``grads`` ({name: array}) scaled so that their joint L2 norm is at most ``max_norm``,
    as ``torch.nn.utils.clip_grad_norm_`` (the same 1e-6 guard)."""
    total = float(np.sqrt(sum(float((g * g).sum()) for g in grads.values())))
    coef = min(1.0, max_norm / (total + 1e-6))
    return {n: g * coef for n, g in grads.items()}
