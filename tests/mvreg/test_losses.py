"""NCC and the local / cross-view loss on hand-computed cases, with a small differentiable stand-in renderer."""

import math

import pytest
import torch

from mvreg import losses, sampling, se3
from mvreg.losses import LossWeights

H = W = 16
FOCAL = 1000.0
K = torch.tensor([[FOCAL / 4, 0, 7.5], [0, FOCAL / 4, 7.5], [0, 0, 1]], dtype=torch.float64)
POINTS = torch.tensor([[0.0, 0.0, 0.0], [30.0, -10.0, 5.0], [-20.0, 25.0, -15.0]], dtype=torch.float64)
T_WI, T_IC = sampling.pa_reference((1, 1, 1), torch.eye(4, dtype=torch.float64), sod=500.0)


def blob_render(T):
    """Stand-in for a DRR: Gaussian blobs at the projections of 3 world points (differentiable in T)."""
    cam = se3.transform_points(se3.inverse(T), POINTS.to(T))
    uvw = cam @ K.to(T).T
    uv = uvw[..., :2] / uvw[..., 2:3]  # (M, 3, 2)
    rows = torch.arange(H, dtype=T.dtype)[:, None]
    cols = torch.arange(W, dtype=T.dtype)[None, :]
    img = torch.zeros(T.shape[0], H, W, dtype=T.dtype)
    for k in range(POINTS.shape[0]):
        u, v = uv[:, k, 0, None, None], uv[:, k, 1, None, None]
        img = img + (k + 1) * torch.exp(-((cols - u) ** 2 + (rows - v) ** 2) / 8.0)
    return img[:, None]


def poses(eps):
    return sampling.poses_from_twists(eps, T_WI, T_IC)


def test_ncc_hand_computed():
    a = torch.tensor([1.0, 2.0, 3.0, 4.0]).reshape(1, 1, 2, 2)
    b = torch.tensor([1.0, 3.0, 2.0, 4.0]).reshape(1, 1, 2, 2)
    # z-scores (population std √1.25): a → [-3, -1, 1, 3]/√5, b → [-3, 1, -1, 3]/√5; mean product = 16/20
    assert losses.ncc(a, b).item() == pytest.approx(0.8, abs=1e-6)
    assert losses.ncc_loss(a, b).item() == pytest.approx(0.2, abs=1e-6)
    assert losses.ncc(a, a).item() == pytest.approx(1.0, abs=1e-6)
    assert losses.ncc(a, -a).item() == pytest.approx(-1.0, abs=1e-6)
    assert losses.ncc(a, 3 * a + 7).item() == pytest.approx(1.0, abs=1e-6)
    flat = torch.ones(1, 1, 2, 2)
    assert losses.ncc(a, flat).item() == 0.0  # constant image: no NaN
    with pytest.raises(ValueError, match="same shape"):
        losses.ncc(a, torch.ones(1, 1, 4, 1))


def test_geodesic_loss_hand_computed():
    T1 = torch.eye(4, dtype=torch.float64)
    T2 = torch.eye(4, dtype=torch.float64).clone()
    T2[:3, 3] = torch.tensor([0.0, 6.0, 8.0], dtype=torch.float64)
    # pure translation by 10 mm: double geodesic 10, ‖Log‖ 10
    assert losses.geodesic_loss(T1, T2, 1020.0).item() == pytest.approx(20.0, rel=1e-9)
    R = se3.se3_exp(torch.tensor([0.0, 0.02, 0.0, 0, 0, 0], dtype=torch.float64))
    assert losses.geodesic_loss(T1, R, 1020.0).item() == pytest.approx(510 * 0.02 + 0.02, rel=1e-9)


def test_cross_view_twists_match_the_paper_for_two_views():
    g = torch.Generator().manual_seed(0)
    eps = torch.randn(3, 2, 6, generator=g, dtype=torch.float64)
    pred = torch.randn(3, 2, 6, generator=g, dtype=torch.float64)
    twist = eps[:, 1] - eps[:, 0]  # ε of the paper: ε_2 = ε_1 + ε
    c = losses.cross_view_twists(pred, eps)
    assert c.shape == (3, 2, 1, 6)
    torch.testing.assert_close(c[:, 0, 0], pred[:, 1] - twist)  # ΔT̃_1 = Exp(Φ(I_2) − ε)
    torch.testing.assert_close(c[:, 1, 0], pred[:, 0] + twist)  # ΔT̃_2 = Exp(Φ(I_1) + ε)


def test_cross_view_twists_all_pairs_for_three_views():
    eps = torch.randn(2, 3, 6, dtype=torch.float64)
    pred = eps + torch.randn(2, 3, 6, dtype=torch.float64)
    c = losses.cross_view_twists(pred, eps)
    assert c.shape == (2, 3, 2, 6)
    for i in range(3):
        others = [j for j in range(3) if j != i]
        for k, j in enumerate(others):
            torch.testing.assert_close(c[:, i, k], pred[:, j] - (eps[:, j] - eps[:, i]))
    # exact predictions infer every view exactly
    torch.testing.assert_close(losses.cross_view_twists(eps, eps), eps[:, :, None].expand(2, 3, 2, 6))


def _setup(B=2, N=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    dist = sampling.PoseDistribution(
        rot_std=(0.05, 0.05, 0.05), trans_std=(5.0, 5.0, 5.0), trans_mean=(0, 0, 0)
    )
    eps = sampling.sample_twists(B, N, dist, generator=g, dtype=torch.float64)
    images = blob_render(poses(eps.reshape(-1, 6))).reshape(B, N, 1, H, W)
    return eps, images


def test_loss_is_zero_for_exact_predictions():
    eps, images = _setup()
    out = losses.multiview_loss(images, eps, eps.clone(), poses=poses, render=blob_render, focal_length=FOCAL)
    assert out.total.item() == pytest.approx(0.0, abs=1e-6)
    assert out.parts["ncc_local"].item() == pytest.approx(1.0, abs=1e-6)
    assert out.parts["ncc_cross"].item() == pytest.approx(1.0, abs=1e-6)


def test_loss_matches_hand_assembly_and_uses_the_predictions():
    eps, images = _setup(B=1, N=2, seed=1)
    delta = torch.tensor([0.02, -0.01, 0.03, 2.0, -1.0, 3.0], dtype=torch.float64)
    pred = eps.clone()
    pred[0, 0] += delta  # view 1 wrong by δ, view 2 exact
    pred.requires_grad_()
    w = LossWeights(beta_local=0.7, beta_cross=0.3, gamma=1e-2)
    out = losses.multiview_loss(
        images, eps, pred, poses=poses, render=blob_render, focal_length=FOCAL, weights=w
    )

    def term(i, eps_hat):
        T, T_hat = poses(eps[0, i]), poses(eps_hat)
        geo = losses.geodesic_loss(T, T_hat, FOCAL)
        return w.gamma * geo + losses.ncc_loss(images[0, i][None], blob_render(T_hat[None]))[0]

    local = term(0, eps[0, 0] + delta) + term(1, eps[0, 1])  # second term is exactly 0
    # cross: view 1 from view 2's exact prediction is exact; view 2 from view 1's prediction inherits δ
    cross = term(0, eps[0, 1] - (eps[0, 1] - eps[0, 0])) + term(
        1, eps[0, 0] + delta + (eps[0, 1] - eps[0, 0])
    )
    expected = 0.7 * local + 0.3 * cross
    assert out.total.item() == pytest.approx(expected.item(), rel=1e-9)
    assert out.parts["loss_local"].item() == pytest.approx(local.item(), rel=1e-9)
    assert cross.item() > 0.1 * local.item() > 0
    out.total.backward()
    assert pred.grad[0, 0].abs().sum() > 0
    # view 2's prediction is exact, but the cross term still pulls on it (through view 1's inferred pose)
    assert pred.grad[0, 1].abs().sum() > 0


def test_single_view_baseline_has_no_cross_term():
    eps, images = _setup(B=2, N=2, seed=2)
    pred = (eps + 0.01).requires_grad_()
    out = losses.multiview_loss(
        images,
        eps,
        pred,
        poses=poses,
        render=blob_render,
        focal_length=FOCAL,
        weights=LossWeights(single_view=True),
    )
    assert "loss_cross" not in out.parts
    assert out.total.item() == pytest.approx(out.parts["loss_local"].item())
    out.total.backward()
    # without the cross term a view's gradient only depends on its own prediction
    pred2 = pred.detach().clone()
    pred2[:, 1] += 0.05
    pred2.requires_grad_()
    out2 = losses.multiview_loss(
        images,
        eps,
        pred2,
        poses=poses,
        render=blob_render,
        focal_length=FOCAL,
        weights=LossWeights(single_view=True),
    )
    out2.total.backward()
    torch.testing.assert_close(pred2.grad[:, 0], pred.grad[:, 0])


def test_three_view_cross_term_is_normalised_per_view():
    eps, images = _setup(B=1, N=3, seed=3)
    pred = eps + 0.01
    out = losses.multiview_loss(images, eps, pred, poses=poses, render=blob_render, focal_length=FOCAL)
    c = losses.cross_view_twists(pred, eps)
    T = poses(eps)
    tot = 0.0
    for i in range(3):
        for k in range(2):
            T_c = poses(c[0, i, k])
            tot += 1e-2 * losses.geodesic_loss(T[0, i], T_c, FOCAL).item()
            tot += losses.ncc_loss(images[0, i][None], blob_render(T_c[None])).item()
    assert out.parts["loss_cross"].item() == pytest.approx(tot / 2, rel=1e-9)


def test_bad_input():
    eps, images = _setup(B=2, N=2)
    with pytest.raises(ValueError, match="eps_true and eps_pred"):
        losses.multiview_loss(images, eps, eps[:, :1], poses=poses, render=blob_render, focal_length=FOCAL)
    with pytest.raises(ValueError, match="at least 2 views"):
        losses.multiview_loss(
            images[:, :1], eps[:, :1], eps[:, :1], poses=poses, render=blob_render, focal_length=FOCAL
        )
    with pytest.raises(ValueError, match=r"\(B, N, 1, H, W\)"):
        losses.multiview_loss(images[:, 0], eps, eps, poses=poses, render=blob_render, focal_length=FOCAL)
    with pytest.raises(ValueError, match="gamma"):
        LossWeights(gamma=-1.0)
    with pytest.raises(ValueError, match="at least 2 views"):
        losses.cross_view_twists(eps[:, :1], eps[:, :1])
    assert math.isfinite(losses.ncc(images[:, 0], images[:, 1]).sum().item())
