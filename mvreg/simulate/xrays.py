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
    renderer: str = "warp_drr",
) -> torch.Tensor:
    """Simulated X-rays ``(P, N, 1, H, W)`` (line-integral domain, float32) at poses ``T (P, N, 4, 4)``.

    ``intensity``: ``"mu"`` — physical attenuation (``warp_drr.hu_to_mu``, bone × ``bone_multiplier``),
    through Beer–Lambert and the degradations; ``"diffdrr"`` — the training density scaled to attenuation by
    :data:`DIFFDRR_MU_SCALE` (the renderer's own model: isolates the degradations from the model mismatch). ``oversample``: render at ``k×`` the
    detector resolution and average down (partial-pixel realism) before degrading. ``method``: the renderer's
    (``"siddon"`` or ``"trilinear"``). ``renderer``: ``"warp_drr"`` (this project's) or ``"diffdrr"`` — DiffDRR
    0.6's own Siddon (or trilinear) projector in the same geometry (:func:`diffdrr_projector`), so that the X-rays
    come from another implementation than the registration's DRRs. The degradations draw their noise from
    ``generator``, chunk by chunk.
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
    if renderer == "diffdrr":
        drr = diffdrr_projector(vol, scene.affine, det, method)
    elif renderer == "warp_drr":
        drr = warp_drr.DRR(vol, scene.affine, det, method=method, check=False)
    else:
        raise ValueError(f"renderer must be 'warp_drr' or 'diffdrr', got {renderer!r}")
    flat = T.reshape(P * N, 4, 4).to(scene.device).float()
    out = []
    with torch.no_grad():
        for s in range(0, P * N, chunk):
            img = drr(flat[s : s + chunk])
            if oversample > 1:
                img = torch.nn.functional.avg_pool2d(img, oversample)
            out.append(degrade(img, degradation, generator=generator))
    return torch.cat(out).reshape(P, N, 1, scene.detector.height, scene.detector.width)


def diffdrr_projector(volume: torch.Tensor, affine: torch.Tensor, detector, method: str = "siddon", poses: int = 4):
    """DiffDRR 0.6's renderer of ``volume`` ``(X, Y, Z)`` (voxel → world by ``affine`` ``(4, 4)``, mm) on
    ``detector`` (a centred ``warp_drr.Detector``), as a callable ``render(T_world_from_cam (B, 4, 4)) → (B, 1, H,
    W)`` float32 on the volume's device: the same line integrals as ``warp_drr.DRR`` in the same frames
    (:mod:`warp_drr.interop`), from DiffDRR's own code, ``poses`` at a time (DiffDRR holds every ray's
    intersections at once: 27 GB for 8 poses at 256² of the chest CT's shape on a GPU,
    benchmarks/results/drr_speed_h200_1adfa31.json).

    The subject is built from torchio's public names as ``diffdrr.data.read`` builds it, with the volume as-is
    (no HU transform, no re-centring) and the ``"AP"`` orientation, whose ``reorient`` the poses undo. One
    difference is DiffDRR's own: its Siddon integrates the whole line through the volume, also beyond the detector
    and behind the source, where warp_drr integrates from the source to the detector; the two agree wherever the
    CT lies between them (tests/mvreg/test_evaluate.py). Raises
    ``ImportError`` naming what to install when DiffDRR (or torchio) is not importable."""
    from warp_drr.interop import REORIENT, diffdrr_detector_kwargs, diffdrr_from_warp_pose

    try:
        import torchio
        from diffdrr.drr import DRR
        from diffdrr.pose import RigidTransform
    except ImportError as exc:
        raise ImportError(
            f"X-rays rendered by DiffDRR need diffdrr 0.6 and torchio (pip install diffdrr==0.6.1): {exc}"
        ) from exc
    if method not in ("siddon", "trilinear"):
        raise ValueError(f"DiffDRR's renderer must be 'siddon' or 'trilinear', got {method!r}")
    device = volume.device
    A = torch.as_tensor(affine, dtype=torch.float64).cpu()
    image = torchio.ScalarImage(tensor=volume.detach().float().cpu()[None], affine=A.numpy())
    subject = torchio.Subject(volume=image, density=image, mask=None, orientation="AP",
                              reorient=REORIENT["AP"].float(), fiducials=None)  # fmt: skip
    drr = DRR(subject, **diffdrr_detector_kwargs(detector), renderer=method).to(device)

    def render(T: torch.Tensor) -> torch.Tensor:
        E = diffdrr_from_warp_pose(T.detach().double().cpu(), "AP").float().to(device)
        with torch.no_grad():
            return torch.cat([drr(RigidTransform(E[s : s + poses])).float() for s in range(0, E.shape[0], poses)])

    return render
