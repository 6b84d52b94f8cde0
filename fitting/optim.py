"""The fits' optimiser: Adam, the same arithmetic as ``torch.optim.Adam`` on a CPU.

``torch.optim.Optimizer`` imports ``torch._dynamo`` the first time a parameter group is added
(about 1.3 s on 2 cores, a quarter of a build's budget), although the fits never compile
anything. This Adam is the single-tensor update that ``torch.optim.Adam`` runs on CPU tensors
(no weight decay, no AMSGrad), so a fit gives the same numbers with either; the tests check
that step for step, bit for bit. :class:`ArrayAdam` is the same update for fits whose
gradients are analytic numpy arrays. torch is imported when an :class:`Adam` steps, not at
import: the numpy fits run without it.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import torch


class Adam:
    """Adam over parameter groups, as ``torch.optim.Adam(groups, lr=lr)``.

    Args:
        params: tensors (one group) or dicts ``{"params": [...], "lr": ...}`` (groups; a group
            without ``"lr"`` uses ``lr``).
        lr: the default learning rate.
        betas: the moments' decay rates.
        eps: added to the second moment's root.

    Attributes:
        param_groups: list of dicts with ``"params"`` and ``"lr"``; the ``"lr"`` entries may be
            changed between steps (a schedule), as with torch's optimisers.
    """

    def __init__(self, params: Iterable[torch.Tensor] | Iterable[dict], lr: float,
                 betas: tuple[float, float] = (0.9, 0.999), eps: float = 1e-8) -> None:
        params = list(params)
        groups = params if params and isinstance(params[0], dict) else [{"params": params}]
        self.param_groups = [{"params": list(g["params"]), "lr": float(g.get("lr", lr))}
                             for g in groups]
        self.betas = betas
        self.eps = eps
        self._state: dict[int, tuple[torch.Tensor, torch.Tensor, list[int]]] = {}

    def zero_grad(self) -> None:
        """Drop the gradients (set to ``None``, as torch's default)."""
        for group in self.param_groups:
            for p in group["params"]:
                p.grad = None

    def step(self) -> None:
        """One Adam update of every parameter that has a gradient (under ``torch.no_grad()``)."""
        import torch

        beta1, beta2 = self.betas
        with torch.no_grad():
            for group in self.param_groups:
                lr = group["lr"]
                for p in group["params"]:
                    if p.grad is None:
                        continue
                    state = self._state.get(id(p))
                    if state is None:
                        state = (torch.zeros_like(p), torch.zeros_like(p), [0])
                        self._state[id(p)] = state
                    exp_avg, exp_avg_sq, count = state
                    count[0] += 1
                    step = count[0]
                    grad = p.grad
                    exp_avg.lerp_(grad, 1 - beta1)
                    exp_avg_sq.mul_(beta2).addcmul_(grad, grad, value=1 - beta2)
                    step_size = lr / (1 - beta1 ** step)
                    denom = (exp_avg_sq.sqrt() / (1 - beta2 ** step) ** 0.5).add_(self.eps)
                    p.addcdiv_(exp_avg, denom, value=-step_size)


class ArrayAdam:
    """Adam over named numpy arrays, updated in place: :class:`Adam`'s arithmetic for fits
    whose gradients are analytic (float64; the face's landmark fit).

    Args:
        params: {name: float array}; the arrays are changed in place by :meth:`step`.
        lr: the learning rate (:attr:`lr` may be changed between steps: a schedule).
        betas, eps: as :class:`Adam`.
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
