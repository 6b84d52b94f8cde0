"""fitting.face's analytic objective against torch's autograd of the same terms (the naive
reference), and the numpy optimiser and Rodrigues derivative it uses."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from avatar.config import FaceConfig
from avatar.face.model import load_face_model
from avatar.fitting import face as face_fit
from avatar.fitting.losses import gmof
from avatar.fitting.optim import ArrayAdam, clip_grad_norm
from avatar.geometry.rotations import rodrigues_with_derivative, rotvec_to_matrix


@pytest.fixture(scope="module")
def fm():
    return load_face_model()


def _torch_terms(b, config, target, target_z, r0, s_iod, prior_centre, w_identity, x):
    """The landmark fit's terms written plainly in torch (autograd gives the gradient)."""
    t = {n: torch.as_tensor(v, dtype=torch.float64) for n, v in x.items()}
    for v in t.values():
        v.requires_grad_(True)
    f64 = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float64)  # noqa: E731
    p = f64(b.mean) + torch.einsum("k,klc->lc", t["identity"], f64(b.identity)) \
        + torch.einsum("e,elc->lc", t["expression"], f64(b.expression))
    joints = f64(b.eye_mean) + torch.einsum("k,kjc->jc", t["identity"], f64(b.eye_identity)) \
        + torch.einsum("e,ejc->jc", t["expression"], f64(b.eye_expression))
    r_eye = rotvec_to_matrix(t["eyes"])
    pts = p
    for i, rows in enumerate(b.eye_rows):
        on = torch.zeros(len(p), 1, dtype=torch.bool)
        on[torch.as_tensor(rows)] = True
        pts = torch.where(on, (p - joints[i]) @ r_eye[i].T + joints[i], pts)
    rot = rotvec_to_matrix(t["rotation"][None])[0] @ f64(r0)
    s = s_iod * torch.exp(t["log_scale"][0])
    q = pts @ rot.T * s
    uv = torch.stack((q[:, 0], -q[:, 1]), dim=1) + t["translation"]
    w = f64(b.weights)
    n = float((w > 0).sum())
    sigma2 = config.landmark_sigma ** 2
    data = (w * gmof((uv - f64(target)).pow(2).sum(dim=1), config.robust_rho)).sum() / n / sigma2
    z = q[:, 2] - (w * q[:, 2]).sum() / w.sum()
    depth = (w * gmof((z - f64(target_z)) ** 2, config.robust_rho)).sum() / n / sigma2
    loss = data + config.w_depth * depth \
        + w_identity * (t["identity"] - f64(prior_centre)).pow(2).sum() / n \
        + config.w_expression * t["expression"].pow(2).sum() / n \
        + config.w_eyes * t["eyes"].pow(2).sum() / n
    loss.backward()
    return float(loss.detach()), {name: v.grad.numpy() for name, v in t.items()}


@pytest.mark.parametrize("w_depth", [0.0, 0.3])
def test_objective_matches_autograd(fm, w_depth):
    config = FaceConfig(w_depth=w_depth)
    rng = np.random.default_rng(3)
    b = face_fit.landmark_basis(fm, config.identity_components)
    k, ke = b.identity.shape[0], b.expression.shape[0]
    n_lm = len(b.mean)
    args = dict(target=rng.normal(0, 0.5, (n_lm, 2)), target_z=rng.normal(0, 0.2, n_lm),
                r0=rotvec_to_matrix(np.array([[0.2, -0.4, 0.1]]))[0].astype(np.float64),
                s_iod=15.0, prior_centre=rng.normal(0, 0.3, k), w_identity=20.0)
    objective = face_fit.LandmarkObjective(b, config, **args)
    for rotation in (np.zeros(3), np.array([0.05, -0.1, 0.02]), np.array([1e-6, 0, 0])):
        x = {"rotation": rotation, "log_scale": np.array([0.1]),
             "translation": rng.normal(0, 0.1, 2), "identity": rng.normal(0, 0.5, k),
             "expression": rng.uniform(0, 0.6, ke), "eyes": rng.normal(0, 0.1, (2, 3))}
        parts, _, grad = objective(x)
        loss, ref = _torch_terms(b, config, **args, x=x)
        assert sum(parts.values()) == pytest.approx(loss, rel=1e-10)
        for name in x:
            np.testing.assert_allclose(grad[name], ref[name], rtol=1e-7, atol=1e-10,
                                       err_msg=name)


def test_rodrigues_derivative_against_finite_differences():
    rng = np.random.default_rng(0)
    for v in (rng.normal(0, 1.0, 3), rng.normal(0, 1e-5, 3), np.zeros(3)):
        r, dr = rodrigues_with_derivative(v[None])
        np.testing.assert_allclose(r[0], rotvec_to_matrix(v[None])[0], atol=1e-6)
        assert np.allclose(r[0] @ r[0].T, np.eye(3), atol=1e-12)
        for i in range(3):
            h = np.zeros(3)
            h[i] = 1e-6
            fd = (rodrigues_with_derivative((v + h)[None])[0][0]
                  - rodrigues_with_derivative((v - h)[None])[0][0]) / 2e-6
            np.testing.assert_allclose(dr[0, i], fd, atol=1e-6)


def test_array_adam_is_torch_adam_with_clipping():
    rng = np.random.default_rng(1)
    start = rng.normal(size=(2, 5))
    mine = {"a": start[0].copy(), "b": start[1].copy()}
    theirs = [torch.tensor(start[0], requires_grad=True), torch.tensor(start[1],
                                                                        requires_grad=True)]
    opt_mine, opt_theirs = ArrayAdam(mine, lr=0.05), torch.optim.Adam(theirs, lr=0.05)
    for step in range(20):
        grads = {"a": 3.0 * mine["a"] ** 3, "b": np.sin(mine["b"]) * 4.0}
        opt_mine.lr = opt_theirs.param_groups[0]["lr"] = 0.05 * (1 - step / 40)
        opt_mine.step(clip_grad_norm(grads, 1.0))
        opt_theirs.zero_grad()
        (0.75 * theirs[0].pow(4).sum() - 4.0 * torch.cos(theirs[1]).sum()).backward()
        torch.nn.utils.clip_grad_norm_(theirs, 1.0)
        opt_theirs.step()
        np.testing.assert_allclose(mine["a"], theirs[0].detach().numpy(), rtol=1e-12)
        np.testing.assert_allclose(mine["b"], theirs[1].detach().numpy(), rtol=1e-12)
