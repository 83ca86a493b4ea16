"""Simulated X-rays: views sampled from the training distribution and their X-rays through the degradations of
:mod:`mvreg.degrade` (Beer–Lambert, collimation, quantum noise, blur, contrast / gamma). The engine of
``python -m mvreg.simulate`` and of ``mvreg.evaluate``'s simulated pairs."""

from __future__ import annotations

import torch

from ..degrade import Degradation, degrade
from ..sampling import sample_twists

#: Attenuation (mm⁻¹) given to DiffDRR's density 1 when X-rays are simulated from it (``--sim-intensity diffdrr``).
DIFFDRR_MU_SCALE = 0.05


def sample_views(scene, sampling_cfg, groups: int, views: int, generator: torch.Generator):
    """Random groups of views from the training distribution: twists ``(G, N, 6)`` (rad, mm) and poses
    ``T_world_from_cam (G, N, 4, 4)`` float64 on the CPU (temporal views: ``ε_i = ε_1 + ε``; fixed views: one
    shared ε)."""
    eps = sample_twists(groups, views, sampling_cfg.distribution(), generator=generator, dtype=torch.float64)
    return eps, scene.poses(eps.to(scene.device)).cpu()


def sample_pairs(scene, sampling_cfg, n_pairs: int, generator: torch.Generator):
    """:func:`sample_views` of ``n_pairs`` pairs: twists ``(P, 2, 6)`` and poses ``(P, 2, 4, 4)``."""
    return sample_views(scene, sampling_cfg, n_pairs, 2, generator)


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
    method: str = "siddon",
) -> torch.Tensor:
    """Simulated X-rays ``(P, N, 1, H, W)`` (line-integral domain, float32) at poses ``T (P, N, 4, 4)``.

    ``intensity``: ``"mu"`` — physical attenuation (``warp_drr.hu_to_mu``, bone × ``bone_multiplier``),
    through Beer–Lambert and the degradations; ``"diffdrr"`` — the training density scaled to attenuation by
    :data:`DIFFDRR_MU_SCALE` (the renderer's own model: isolates the degradations from the model mismatch). ``oversample``: render at ``k×`` the
    detector resolution and average down (partial-pixel realism) before degrading. ``method``: the renderer's
    (``"siddon"`` or ``"trilinear"``). The degradations draw their noise from ``generator``, chunk by chunk.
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
    drr = warp_drr.DRR(vol, scene.affine, det, method=method, check=False)
    flat = T.reshape(P * N, 4, 4).to(scene.device).float()
    out = []
    with torch.no_grad():
        for s in range(0, P * N, chunk):
            img = drr(flat[s : s + chunk])
            if oversample > 1:
                img = torch.nn.functional.avg_pool2d(img, oversample)
            out.append(degrade(img, degradation, generator=generator))
    return torch.cat(out).reshape(P, N, 1, scene.detector.height, scene.detector.width)
