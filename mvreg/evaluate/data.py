"""The evaluation's data: pairs of views sampled from the training distribution, their simulated X-rays and
perturbed starts, and DeepFluoro's real X-rays paired per specimen."""

from __future__ import annotations

import dataclasses
import math

import torch

from ..degrade import Degradation, degrade
from ..register import (
    PoseModel,
)

#: Attenuation (mm⁻¹) given to DiffDRR's density 1 when X-rays are simulated from it (``--sim-intensity diffdrr``).
DIFFDRR_MU_SCALE = 0.05


def sample_pairs(scene, sampling_cfg, n_pairs: int, generator: torch.Generator):
    """Random pairs of views from the training distribution: twists ``(P, 2, 6)`` (rad, mm) and poses
    ``T_world_from_cam (P, 2, 4, 4)`` float64 (temporal views: ``ε_2 = ε_1 + ε``; fixed views: one shared ε)."""
    from ..sampling import sample_twists

    eps = sample_twists(n_pairs, 2, sampling_cfg.distribution(), generator=generator, dtype=torch.float64)
    return eps, scene.poses(eps.to(scene.device)).cpu()


def simulate_images(
    scene,
    T: torch.Tensor,
    degradation: Degradation,
    *,
    generator: torch.Generator,
    intensity: str = "mu",
    bone_multiplier: float = 1.0,
    oversample: int = 1,
    chunk: int = 32,
) -> torch.Tensor:
    """Simulated X-rays ``(P, N, 1, H, W)`` (line-integral domain, float32) at poses ``T (P, N, 4, 4)``.

    ``intensity``: ``"mu"`` — physical attenuation (``warp_drr.hu_to_mu``, bone × ``bone_multiplier``),
    through Beer–Lambert and the degradations; ``"diffdrr"`` — the training density scaled to attenuation by
    :data:`DIFFDRR_MU_SCALE` (the renderer's own model: isolates the degradations from the model mismatch). ``oversample``: render at ``k×`` the
    detector resolution and average down (partial-pixel realism) before degrading.
    """
    import warp_drr

    from ..preprocess import resize_detector
    from ..scene import intensity_volume

    P, N = T.shape[:2]
    det = scene.detector
    if oversample > 1:
        det = resize_detector(det, det.height * oversample, det.width * oversample)
    vol = intensity_volume(scene.hu, intensity, bone_multiplier)
    if intensity == "diffdrr":
        # a unitless density in [0, 1]: give it an attenuation scale (1 ↔ 0.05 mm⁻¹, dense bone) so that the
        # Beer–Lambert and photon-noise steps see realistic optical depths instead of underflowing
        vol = vol * DIFFDRR_MU_SCALE
    drr = warp_drr.DRR(vol, scene.affine, det, method="siddon", check=False)
    flat = T.reshape(P * N, 4, 4).to(scene.device).float()
    out = []
    with torch.no_grad():
        for s in range(0, P * N, chunk):
            img = drr(flat[s : s + chunk])
            if oversample > 1:
                img = torch.nn.functional.avg_pool2d(img, oversample)
            out.append(degrade(img, degradation, generator=generator))
    return torch.cat(out).reshape(P, N, 1, scene.detector.height, scene.detector.width)


def perturb_poses(T: torch.Tensor, center, rot_deg: float, trans_mm: float, generator: torch.Generator):
    """Poses ``(..., 4, 4)`` perturbed about ``center`` (world mm) in their own camera axes: a twist with
    rotation components ``N(0, rot_deg²)`` (degrees) and translation components ``N(0, trans_mm²)`` (mm)."""
    T = torch.as_tensor(T, dtype=torch.float64)
    flat = T.reshape(-1, 4, 4)
    std = torch.tensor([math.radians(rot_deg)] * 3 + [trans_mm] * 3, dtype=torch.float64)
    noise = torch.randn(flat.shape[0], 6, generator=generator, dtype=torch.float64) * std
    pm = PoseModel.independent(flat[None], center)
    return pm.poses(noise[None])[0].reshape(T.shape)


def deepfluoro_pairs(path, specimen, detector_size: int, seed: int, pairs_per_image: int = 1):
    """All X-rays of a DeepFluoro specimen, preprocessed as DiffPose does (crop 1436, blur, log, min-max,
    resize to ``detector_size``), paired at random with other X-rays of the same specimen.

    ``pairs_per_image = K ≥ 1`` (the paper's count, ``K = 1``: 366 pairs for DeepFluoro's 366 X-rays): every X-ray
    is the first view of ``K`` pairs with distinct random partners and is counted in those pairs only (the
    partner, registered with it, counts in its own pairs). ``K = 0``: disjoint random pairs, each X-ray in one
    pair and counted there (with an odd count the last one is paired with a random other and counted once).

    Returns:
        ``(images (P, 2, 1, h, w), T (P, 2, 4, 4), detector, names (P, 2), counted (P, 2) bool)``.
    """
    from ..data.deepfluoro import DeepFluoroFile
    from ..preprocess import DEEPFLUORO

    recipe = dataclasses.replace(DEEPFLUORO, size=detector_size)
    with DeepFluoroFile(path) as f:
        spec_name = f.specimen(specimen).name
        ids = f.specimen(specimen).projections
        imgs, poses, names, det = [], [], [], None
        for i in ids:
            p = f.projection(specimen, i)
            im, d = recipe.apply(torch.from_numpy(p.image), p.detector)
            if det is not None and (d.cx, d.cy) != (det.cx, det.cy):
                raise ValueError(
                    f"{spec_name}: projections with different principal points cannot share a batch"
                )
            det = d
            imgs.append(im)
            poses.append(p.T_world_from_cam)
            names.append(f"{spec_name}/{i:03d}")
    if len(ids) < 2:
        raise ValueError(f"{spec_name}: pairs need at least 2 projections, the file has {len(ids)}")
    n = len(ids)
    if not (isinstance(pairs_per_image, int) and 0 <= pairs_per_image <= n - 1):
        raise ValueError(f"{spec_name}: --pairs-per-image must be in 0..{n - 1} for {n} X-rays, got {pairs_per_image}")
    gen = torch.Generator().manual_seed(seed)
    pairs, counted = [], []
    if pairs_per_image == 0:
        order = torch.randperm(n, generator=gen).tolist()
        for a in range(0, n - 1, 2):
            pairs.append((order[a], order[a + 1]))
            counted.append((True, True))
        if n % 2:
            last = order[-1]
            other = order[int(torch.randint(0, n - 1, (1,), generator=gen))]
            pairs.append((last, other))
            counted.append((True, False))
    else:
        for a in range(n):
            others = [b for b in range(n) if b != a]
            pick = torch.randperm(n - 1, generator=gen)[:pairs_per_image].tolist()
            for k in pick:
                pairs.append((a, others[k]))
                counted.append((True, False))
    images = torch.stack([torch.stack([imgs[a], imgs[b]]) for a, b in pairs])[:, :, None]
    T = torch.stack([torch.stack([poses[a], poses[b]]) for a, b in pairs])
    return images, T, det, [[names[a], names[b]] for a, b in pairs], torch.tensor(counted)
