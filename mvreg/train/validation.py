"""Validation: a fixed set of poses rendered once, and the regressor's pose errors on it."""

from __future__ import annotations

from typing import Any

import torch

from .. import training_config as C
from .. import metrics as M
from ..losses import ncc
from ..sampling import sample_twists
from .dist import Dist, unwrap


def validation_set(cfg: C.Config, scene, dist_: Dist):
    """The fixed held-out samples (same on every process, independent of the training seed) and this
    process's shard of them, with its target images rendered once at the validation contrast."""
    dist_cfg = cfg.sampling.distribution()
    gen = torch.Generator().manual_seed(cfg.train.val_seed)
    eps = sample_twists(
        cfg.train.val_samples, cfg.sampling.views, dist_cfg, generator=gen, dtype=torch.float32
    )
    idx = list(range(dist_.rank, cfg.train.val_samples, dist_.world))
    eps_shard = eps[idx].to(scene.device)
    scene.set_contrast(cfg.data.val_bone_multiplier)
    B, N, H = eps_shard.shape[0], cfg.sampling.views, cfg.detector.size
    images = torch.empty(B, N, 1, H, H, device=scene.device)
    with torch.no_grad():
        for start in range(0, B, 16):
            chunk = eps_shard[start : start + 16]
            rendered = scene.render(scene.poses(chunk).reshape(-1, 4, 4))
            images[start : start + chunk.shape[0]] = rendered.reshape(chunk.shape[0], N, 1, H, H)
    return idx, eps_shard, images


@torch.no_grad()
def validate(model: torch.nn.Module, scene, cfg: C.Config, val, dist_: Dist) -> dict[str, float]:
    """Single-inference errors on the held-out samples: 3D mTRE (mean and median, mm), rotation (deg) and
    translation (mm) errors, mRPE on the detector (mm), and NCC between each target image and the render at
    its predicted pose. Every view counts once. Gathered over processes."""
    idx, eps, images = val
    # The plain module, not the DDP wrapper: shards may differ in size, and a DDP forward can hold a collective.
    model = unwrap(model)
    was_training = model.training
    model.eval()
    scene.set_contrast(cfg.data.val_bone_multiplier)
    K = scene.detector.K.to(scene.device)
    spacing = (scene.detector.row_spacing, scene.detector.col_spacing)
    pts = scene.points.to(scene.device)
    rows = []
    for start in range(0, len(idx), 16):
        e = eps[start : start + 16]
        im = images[start : start + 16]
        B, N = e.shape[:2]
        pred = model(im.reshape(B * N, *im.shape[2:])).reshape(B, N, 6)
        T = scene.poses(e.double())
        T_hat = scene.poses(pred.double())
        rendered = scene.render(T_hat.reshape(-1, 4, 4))
        n = ncc(im.reshape(B * N, *im.shape[2:]), rendered).reshape(B, N)
        per = torch.stack(
            [
                M.mtre_3d(T, T_hat, pts),
                M.rotation_error_deg(T, T_hat),
                M.translation_error_mm(T, T_hat),
                M.reprojection_error_mm(T, T_hat, pts, K, spacing),
                n.double(),
            ],
            dim=-1,
        )  # (B, N, 5)
        rows.append(per.reshape(B * N, 5).cpu())
    local = torch.cat(rows) if rows else torch.empty(0, 5, dtype=torch.float64)
    if dist_.enabled:
        import torch.distributed as dist

        gathered: list[Any] = [None] * dist_.world
        dist.all_gather_object(gathered, local)
        local = torch.cat(gathered)
    if was_training:
        model.train()
    mtre = local[:, 0]
    return {
        "mtre_mm": float(mtre.mean()),
        "mtre_median_mm": float(mtre.median()),
        "rot_deg": float(local[:, 1].mean()),
        "trans_mm": float(local[:, 2].mean()),
        "mrpe_mm": float(local[:, 3].mean()),
        "ncc": float(local[:, 4].mean()),
    }
