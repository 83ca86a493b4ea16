"""Image similarity and the multi-view training loss of the paper's §3B (``method.md`` §2).

For one sample with ``N`` views, true twists ``ε_i``, predicted twists ``ε̂_i = Φ(I_i)`` (se(3), (ω rad, v mm)),
poses ``T_i = P(ε_i)``, ``T̂_i = P(ε̂_i)`` (``P`` = :func:`mvreg.sampling.poses_from_twists`) and renders
``R(T)``::

    L_local = Σ_i  γ·GEO(T_i, T̂_i) + (1 − NCC(I_i, R(T̂_i)))
    L_cross = 1/(N−1) Σ_i Σ_{j≠i}  γ·GEO(T_i, T̃_ij) + (1 − NCC(I_i, R(T̃_ij)))
    T̃_ij    = P(ε̂_j − (ε_j − ε_i))          (view i inferred from the prediction for view j)
    L       = β1·L_local + β2·L_cross          (β1 = 0.7, β2 = 0.3, γ = 1e-2)
    GEO     = sqrt((f²/4)·θ² + ‖t − t̂‖²) + ‖Log(T⁻¹ T̂)‖

For ``N = 2`` the cross poses are exactly ``ΔT̃_1 = Exp(Φ(I_2) − ε)`` and ``ΔT̃_2 = Exp(Φ(I_1) + ε)`` with
``ε = ε_2 − ε_1`` and the ``1/(N−1)`` factor is 1, so ``L`` is the paper's loss. Two deliberate choices,
both from ``method.md``: the cross poses use the **predicted** perturbations (the paper's equation writes
the ground truth, with which the cross term would not depend on the network), and the twist is applied in
perturbation coordinates, where ``ε_2 = ε_1 + ε`` holds. The ``1/(N−1)`` keeps one cross term per view for
any ``N``. The single-view baseline (DiffPose's loss) is ``L = L_local``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch

from . import se3

__all__ = [
    "LossOutput",
    "LossWeights",
    "cross_view_twists",
    "geodesic_loss",
    "multiview_loss",
    "ncc",
    "ncc_loss",
]


def ncc(a: torch.Tensor, b: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """Normalised cross-correlation: the mean over pixels of the product of the z-scored images.

    Each image is z-scored with its own mean and population standard deviation (÷ P, as the paper's
    equation); ``eps`` guards constant images (their z-scores become 0, so NCC → 0).

    Args:
        a, b: ``(B, C, H, W)`` images (any intensity unit; NCC is invariant to affine intensity changes).

    Returns:
        ``(B,)`` NCC in ``[−1, 1]``.
    """
    if a.shape != b.shape:
        raise ValueError(f"ncc needs images of the same shape, got {tuple(a.shape)} and {tuple(b.shape)}")
    if a.ndim < 2:
        raise ValueError(f"ncc needs batched images (B, ...), got shape {tuple(a.shape)}")
    a = a.flatten(1)
    b = b.flatten(1)
    za = (a - a.mean(1, keepdim=True)) / torch.sqrt(a.var(1, unbiased=False, keepdim=True) + eps)
    zb = (b - b.mean(1, keepdim=True)) / torch.sqrt(b.var(1, unbiased=False, keepdim=True) + eps)
    return (za * zb).mean(1)


def ncc_loss(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``1 − NCC(a, b)`` per image, ``(B,)``, in ``[0, 2]``."""
    return 1.0 - ncc(a, b)


def geodesic_loss(T: torch.Tensor, T_hat: torch.Tensor, focal_length: float) -> torch.Tensor:
    """The paper's GEO: double geodesic (mm, squared-translation form) + ``‖Log(T⁻¹ T̂)‖``.

    Args:
        T, T_hat: ``(..., 4, 4)`` poses ``T_world_from_cam`` (mm).
        focal_length: source-to-detector distance ``f`` (mm).

    Returns:
        ``(...)`` distances (mm and rad summed, as in the paper).
    """
    return se3.double_geodesic(T, T_hat, focal_length) + se3.log_geodesic(T, T_hat)


def cross_view_twists(eps_pred: torch.Tensor, eps_true: torch.Tensor) -> torch.Tensor:
    """Twists of view ``i`` inferred from the prediction for view ``j`` and the known twist between them.

    Args:
        eps_pred: ``(B, N, 6)`` predicted twists ``ε̂``.
        eps_true: ``(B, N, 6)`` true twists ``ε`` (only their differences are used).

    Returns:
        ``(B, N, N − 1, 6)``: entry ``[b, i, k]`` is ``ε̂_j − (ε_j − ε_i)`` for the ``k``-th view ``j ≠ i``
        (in increasing ``j``).
    """
    if eps_pred.shape != eps_true.shape or eps_pred.ndim != 3 or eps_pred.shape[-1] != 6:
        raise ValueError(
            f"eps_pred and eps_true must both be (B, N, 6), got {tuple(eps_pred.shape)} and {tuple(eps_true.shape)}"
        )
    B, N, _ = eps_pred.shape
    if N < 2:
        raise ValueError(f"the cross-view term needs at least 2 views, got {N}")
    # j[i, k] = the k-th view other than i, in increasing order. Integer indices, not a boolean mask: masked
    # indexing must count its hits on the host (a synchronisation, and impossible inside a CUDA graph).
    i = torch.arange(N, device=eps_pred.device)[:, None]
    k = torch.arange(N - 1, device=eps_pred.device)[None, :]
    j = k + (k >= i).long()  # (N, N - 1)
    # entry [b, i, k] = ε̂_j − ε_j + ε_i
    return eps_pred[:, j] - eps_true[:, j] + eps_true[:, :, None, :]


@dataclass
class LossWeights:
    """Loss hyper-parameters: ``β1`` (local), ``β2`` (cross), ``γ`` (geodesic weight); ``single_view`` drops the
    cross term and uses DiffPose's ``L = L_local``."""

    beta_local: float = 0.7
    beta_cross: float = 0.3
    gamma: float = 1e-2
    single_view: bool = False

    def __post_init__(self):
        for name in ("beta_local", "beta_cross", "gamma"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")


@dataclass
class LossOutput:
    """``total`` (scalar, differentiable) and detached batch means of its parts (0-d tensors, kept on the
    device so logging does not force a host synchronisation every step)."""

    total: torch.Tensor
    parts: dict[str, torch.Tensor]
    renders: torch.Tensor  # (B, N, 1, H, W) renders at the predicted poses (detached)


def multiview_loss(
    images: torch.Tensor,
    eps_true: torch.Tensor,
    eps_pred: torch.Tensor,
    *,
    poses: Callable[[torch.Tensor], torch.Tensor],
    render: Callable[[torch.Tensor], torch.Tensor],
    focal_length: float,
    weights: LossWeights | None = None,
) -> LossOutput:
    """The training loss ``β1·L_local + β2·L_cross`` (module docstring), averaged over the batch.

    Args:
        images: ``(B, N, 1, H, W)`` observed images ``I_i`` (the targets of the NCC terms).
        eps_true: ``(B, N, 6)`` true twists.
        eps_pred: ``(B, N, 6)`` predicted twists (carry the gradient).
        poses: twists ``(..., 6)`` → poses ``T_world_from_cam (..., 4, 4)`` (mm).
        render: poses ``(M, 4, 4)`` → images ``(M, 1, H, W)``, differentiable w.r.t. the poses.
        focal_length: ``f`` of the double geodesic (source-to-detector distance, mm).
        weights: :class:`LossWeights` (default: the paper's).

    Returns:
        :class:`LossOutput` with parts ``geo_local``, ``ncc_local``, ``loss_local`` and, with the cross term,
        ``geo_cross``, ``ncc_cross``, ``loss_cross`` (per-view means; NCC values, not losses).
    """
    if images.ndim != 5 or images.shape[2] != 1:
        raise ValueError(f"images must be (B, N, 1, H, W), got {tuple(images.shape)}")
    B, N = images.shape[:2]
    if eps_true.shape != (B, N, 6) or eps_pred.shape != (B, N, 6):
        raise ValueError(
            f"eps_true and eps_pred must be ({B}, {N}, 6), got {tuple(eps_true.shape)} and {tuple(eps_pred.shape)}"
        )
    weights = LossWeights() if weights is None else weights
    use_cross = not weights.single_view
    if use_cross and N < 2:
        raise ValueError("the cross-view loss needs at least 2 views per sample; use single_view for N = 1")
    H, W = images.shape[-2:]
    T_true = poses(eps_true.detach())
    T_pred = poses(eps_pred)
    batch_poses = [T_pred.reshape(B * N, 4, 4)]
    if use_cross:
        eps_cross = cross_view_twists(eps_pred, eps_true.detach())  # (B, N, N-1, 6)
        T_cross = poses(eps_cross)
        batch_poses.append(T_cross.reshape(B * N * (N - 1), 4, 4))
    # One render call for the predicted and the cross poses: one kernel launch instead of two.
    rendered = render(torch.cat(batch_poses, dim=0))
    if rendered.shape[1:] != (1, H, W):
        raise ValueError(f"render returned shape {tuple(rendered.shape)}, expected (M, 1, {H}, {W})")
    pred_img = rendered[: B * N].reshape(B, N, 1, H, W)

    geo_local = geodesic_loss(T_true, T_pred, focal_length)  # (B, N)
    ncc_local = ncc(images.reshape(B * N, 1, H, W), pred_img.reshape(B * N, 1, H, W)).reshape(B, N)
    loss_local = (weights.gamma * geo_local + (1 - ncc_local)).sum(1).mean()
    parts = {
        "geo_local": geo_local.detach().mean(),
        "ncc_local": ncc_local.detach().mean(),
        "loss_local": loss_local.detach(),
    }
    if not use_cross:
        return LossOutput(total=loss_local, parts=parts, renders=pred_img.detach())

    cross_img = rendered[B * N :].reshape(B, N, N - 1, 1, H, W)
    targets = images[:, :, None].expand(B, N, N - 1, 1, H, W)
    geo_cross = geodesic_loss(T_true[:, :, None], T_cross, focal_length)  # (B, N, N-1)
    ncc_cross = ncc(targets.reshape(-1, 1, H, W), cross_img.reshape(-1, 1, H, W)).reshape(B, N, N - 1)
    loss_cross = (weights.gamma * geo_cross + (1 - ncc_cross)).sum((1, 2)).mean() / (N - 1)
    total = weights.beta_local * loss_local + weights.beta_cross * loss_cross
    parts.update(
        geo_cross=geo_cross.detach().mean(),
        ncc_cross=ncc_cross.detach().mean(),
        loss_cross=loss_cross.detach(),
    )
    return LossOutput(total=total, parts=parts, renders=pred_img.detach())
