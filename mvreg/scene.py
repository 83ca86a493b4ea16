"""A training scene: one CT (HU), its landmarks, the detector, the PA reference view and the renderer.

The CT is kept in HU on the training device; each batch converts it to the renderer's intensity with that
batch's bone-contrast multiplier (:meth:`Scene.set_contrast`), so all renders of a batch — targets,
predicted and cross-view poses — see the same contrast.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from . import sampling
from .data.landmarks import DEEPFLUORO_LANDMARKS, load_landmarks, validate_landmarks
from .metrics import box_points

__all__ = [
    "BONE_HU",
    "ContrastVolume",
    "Scene",
    "build_scene",
    "build_scene_from_config",
    "intensity_volume",
    "is_deepfluoro_path",
]

#: HU above which a voxel counts as bone for the contrast multiplier (DiffDRR's threshold).
BONE_HU = 350.0


def intensity_volume(hu: torch.Tensor, kind: str, bone_multiplier: float) -> torch.Tensor:
    """What the renderer integrates, from a HU volume ``(X, Y, Z)``.

    Args:
        hu: HU volume.
        kind: ``"diffdrr"`` — ``warp_drr.hu_to_diffdrr_density`` (DiffDRR / DiffPose's bone-weighted min-max
            density, unitless); ``"mu"`` — ``warp_drr.hu_to_mu`` (mm⁻¹) with voxels above 350 HU multiplied.
        bone_multiplier: the bone contrast multiplier (> 0).

    Returns:
        ``(X, Y, Z)`` float32 volume.
    """
    import warp_drr

    if not bone_multiplier > 0:
        raise ValueError(f"bone_multiplier must be positive, got {bone_multiplier}")
    if kind == "diffdrr":
        return warp_drr.hu_to_diffdrr_density(hu, bone_attenuation_multiplier=float(bone_multiplier)).float()
    if kind == "mu":
        mu = warp_drr.hu_to_mu(hu)
        return torch.where(hu > BONE_HU, mu * float(bone_multiplier), mu).float()
    raise ValueError(f"intensity must be 'diffdrr' or 'mu', got {kind!r}")


class ContrastVolume:
    """Per-batch intensity volumes from one HU volume, without host synchronisation.

    Equal to :func:`intensity_volume` for every multiplier ``m > 0``, but the class masks and the extremes of
    each class are computed once: DiffDRR's min-max normalisation of ``where(bone, hu·m, base)`` has
    ``min = min(base_min, m·bone_min)`` and ``max = max(base_max, m·bone_max)`` (bone HU are positive), so a
    batch costs two element-wise passes and no ``.item()`` — on a GPU the host can keep queuing work.

    Args:
        hu: ``(X, Y, Z)`` HU volume (on the training device).
        kind: ``"diffdrr"`` or ``"mu"`` (see :func:`intensity_volume`).
        structure: optional ``(X, Y, Z)`` bool mask: voxels outside it integrate to nothing (structure-wise
            DRRs, ``--mask SEG --labels ...``); the intensity scale is the whole CT's either way.
    """

    def __init__(self, hu: torch.Tensor, kind: str, structure: torch.Tensor | None = None):
        import warp_drr

        self.structure = None if structure is None else structure.to(hu.device, torch.bool)
        if kind not in ("diffdrr", "mu"):
            raise ValueError(f"intensity must be 'diffdrr' or 'mu', got {kind!r}")
        self.kind = kind
        v = hu.float()
        self.bone = v > BONE_HU
        if kind == "mu":
            self.base = warp_drr.hu_to_mu(v).float()
            return
        air = v <= -800
        soft = ~air & ~self.bone
        base = v.clone()
        if bool(soft.any()):
            base[air] = v[soft].min()
        self.base = base
        nonbone = base[~self.bone]
        bone = v[self.bone]
        # (min, max) of the non-bone voxels and of the bone voxels' HU; None where a class is empty
        self.nonbone_range = (float(nonbone.min()), float(nonbone.max())) if nonbone.numel() else None
        self.bone_range = (float(bone.min()), float(bone.max())) if bone.numel() else None

    def __call__(self, bone_multiplier: float) -> torch.Tensor:
        """The ``(X, Y, Z)`` float32 volume for this bone multiplier (> 0)."""
        m = float(bone_multiplier)
        if not m > 0:
            raise ValueError(f"bone_multiplier must be positive, got {bone_multiplier}")
        return self._masked(self._volume(m))

    def at(self, bone_multiplier: torch.Tensor) -> torch.Tensor:
        """The ``(X, Y, Z)`` float32 volume for a multiplier held in a 0-d float64 tensor on the volume's device.

        Equal to ``self(float(bone_multiplier))``, computed by tensor operations alone: no host
        synchronisation, and a captured CUDA graph replays it for whatever value the tensor holds. The
        multiplier is not validated here (that would need its value on the host); it must be positive.
        """
        m = bone_multiplier
        if self.kind == "mu":
            return self._masked(torch.where(self.bone, self.base * m, self.base))
        if self.nonbone_range is None and self.bone_range is None:
            raise ValueError("the CT is constant; its DiffDRR density is undefined")
        # min/max as clamps: lo = min(base_min, m·bone_min), hi = max(base_max, m·bone_max), in float64 as the
        # Python-float path computes them
        if self.bone_range is None:
            lo, hi = self.nonbone_range
        elif self.nonbone_range is None:
            lo, hi = m * self.bone_range[0], m * self.bone_range[1]
        else:
            lo = (m * self.bone_range[0]).clamp(max=self.nonbone_range[0])
            hi = (m * self.bone_range[1]).clamp(min=self.nonbone_range[1])
        scaled = torch.where(self.bone, self.base * m, self.base)
        return self._masked((scaled - lo) / (hi - lo))

    def _masked(self, volume: torch.Tensor) -> torch.Tensor:
        return volume if self.structure is None else volume * self.structure

    def _volume(self, m: float) -> torch.Tensor:
        if self.kind == "mu":
            return torch.where(self.bone, self.base * m, self.base)
        lows, highs = [], []
        if self.nonbone_range is not None:
            lows.append(self.nonbone_range[0])
            highs.append(self.nonbone_range[1])
        if self.bone_range is not None:
            lows.append(self.bone_range[0] * m)
            highs.append(self.bone_range[1] * m)
        lo, hi = min(lows), max(highs)
        if hi <= lo:
            raise ValueError("the CT is constant; its DiffDRR density is undefined")
        scaled = torch.where(self.bone, self.base * m, self.base)
        return (scaled - lo) / (hi - lo)


@dataclass
class Scene:
    """Everything needed to render training and validation images of one CT.

    Attributes:
        hu: ``(X, Y, Z)`` HU volume on the device.
        affine: ``(4, 4)`` float64 voxel → world (mm).
        points: ``(P, 3)`` float64 world mm — the mTRE targets (landmarks, or box corners without them).
        point_names: their names.
        T_world_from_iso, T_iso_from_cam: ``(4, 4)`` float64 reference view (:func:`mvreg.sampling.pa_reference`).
        detector: the ``warp_drr.Detector``.
        drr: the ``warp_drr.DRR`` module (its volume is replaced per batch).
        intensity: ``"diffdrr"`` or ``"mu"``.
        source: a short description of where the CT came from.
        contrast: the :class:`ContrastVolume` of ``hu``.
        view_refs: ``None`` (temporal views: every view uses ``T_iso_from_cam``) or ``(N, 4, 4)`` float64
            per-view references ``T_iso_from_cam_ref_i`` of a fixed-view rig (:mod:`mvreg.fixed_views`); then
            :meth:`poses` needs twists with the view on axis 1.
        world: ``"RAS"`` or ``"LPS"``, the CT's world axes.
    """

    hu: torch.Tensor
    affine: torch.Tensor
    points: torch.Tensor
    point_names: list[str]
    T_world_from_iso: torch.Tensor
    T_iso_from_cam: torch.Tensor
    detector: object
    drr: torch.nn.Module
    intensity: str
    source: str
    contrast: ContrastVolume
    view_refs: torch.Tensor | None = None
    world: str = "RAS"
    # the volume set_contrast renders: one tensor reused for every batch (see set_contrast)
    _contrast_buffer: torch.Tensor | None = field(default=None, repr=False, compare=False)

    @property
    def device(self) -> torch.device:
        return self.hu.device

    def set_contrast(self, bone_multiplier: float) -> None:
        """Render with this bone multiplier from now on."""
        # The volume is computed from the validated HU volume by finite operations, so it skips the finiteness
        # scan, which would synchronise the host with the GPU on every batch.
        volume = self.contrast(bone_multiplier)
        buf = self._contrast_buffer
        if buf is None or buf.shape != volume.shape or buf.dtype != volume.dtype or buf.device != volume.device:
            self._contrast_buffer = buf = volume
        else:
            # Written into the same tensor every batch: the renderer caches a kernel argument per tensor
            # address, and each cached argument keeps its tensor alive, so a fresh volume per batch stayed
            # resident (a CT-sized allocation per step, ~140 MB for 512 x 512 x 133, until the cache filled).
            buf.copy_(volume)
            del volume
        if self.drr.volume is not buf:
            self.drr.set_volume(buf, check=False)

    @property
    def n_fixed_views(self) -> int | None:
        """Number of views of the fixed rig, or ``None`` for temporal views."""
        return None if self.view_refs is None else int(self.view_refs.shape[0])

    def view_references(self, n_views: int) -> torch.Tensor:
        """``(n_views, 4, 4)`` per-view ``T_iso_from_cam_ref_i`` (the same reference repeated for temporal views)."""
        if self.view_refs is None:
            return self.T_iso_from_cam.expand(n_views, 4, 4)
        if n_views != self.view_refs.shape[0]:
            raise ValueError(f"this scene's fixed rig has {self.view_refs.shape[0]} views, not {n_views}")
        return self.view_refs

    def poses(self, eps: torch.Tensor) -> torch.Tensor:
        """Twists ``(..., 6)`` (ω rad, v mm) → ``T_world_from_cam (..., 4, 4)`` (mm), in ``eps``'s dtype.

        Temporal views: ``T_world_from_iso · Exp(ε) · T_iso_from_cam``. Fixed views: ``eps`` is ``(B, N, ..., 6)``
        with view ``i`` on axis 1 and ``T_world_from_iso · Exp(ε) · T_iso_from_cam_ref_i``.
        """
        if self.view_refs is None:
            return sampling.poses_from_twists(eps, self.T_world_from_iso, self.T_iso_from_cam)
        N = self.view_refs.shape[0]
        if eps.ndim < 3 or eps.shape[1] != N:
            raise ValueError(
                f"fixed views: twists must be (B, {N}, ..., 6) with the view on axis 1, got {tuple(eps.shape)}"
            )
        refs = self.view_refs.to(eps).reshape(1, N, *([1] * (eps.ndim - 3)), 4, 4)
        return sampling.poses_from_twists(eps, self.T_world_from_iso, refs)

    def render(self, T_world_from_cam: torch.Tensor) -> torch.Tensor:
        """``(M, 4, 4)`` poses → ``(M, 1, H, W)`` DRRs (float32, differentiable w.r.t. the poses)."""
        return self.drr(T_world_from_cam.float())


def is_deepfluoro_path(volume) -> bool:
    """Whether a ``data.volume`` path names a DeepFluoro HDF5 file (by its extension)."""
    return volume is not None and str(volume).lower().endswith((".h5", ".hdf5"))


def build_scene(
    *,
    volume: str | None,
    landmarks: str | None,
    world: str,
    phantom_shape,
    phantom_fov_mm,
    phantom_seed: int,
    detector_size: int,
    sdd: float,
    detector_extent_mm: float,
    sod: float,
    intensity: str,
    method: str,
    device: torch.device,
    specimen: str | None = None,
    reference: str = "pa",
    view_angles=None,
    mask: str | None = None,
    labels=None,
) -> Scene:
    """Load or build the CT, validate it and its landmarks, and set up the renderer on ``device``.

    ``volume``: ``None`` (the built-in phantom), a NIfTI CT, or a DeepFluoro ``.h5`` file with ``specimen``
    (its CT in HU, LPS world, and its 14 landmarks). ``reference``: ``"pa"`` or ``"ap"``
    (:func:`mvreg.sampling.reference_view`). ``view_angles``: ``None`` for temporal views, or the per-view rig
    angles (rad) of fixed views about the patient's long axis through the CT centre (:mod:`mvreg.fixed_views`).
    ``mask`` / ``labels``: a label volume on the CT's grid and the labels to render (``None``: every nonzero one);
    the DRRs then show only those structures (:func:`mvreg.data.load_structure_mask`).

    Raises before any training: a missing / unreadable / NaN CT (``load_ct``), a landmarks file with unknown
    names or points outside the volume, or an invalid detector.
    """
    import warp_drr

    from .data.ct import load_ct
    from .data.phantom import make_phantom

    if is_deepfluoro_path(volume):
        from .data.deepfluoro import load_specimen

        if specimen is None:
            raise ValueError(f"{volume} is a DeepFluoro file: name the specimen (1-6 or its group name)")
        spec = load_specimen(volume, specimen)
        hu, affine, marks, world = spec.hu, spec.affine, spec.landmarks, "LPS"
        source = f"DeepFluoro {spec.name} (specimen {spec.number})"
        if landmarks is not None:
            marks = load_landmarks(landmarks, world=world)
    elif volume is None:
        ph = make_phantom(
            tuple(phantom_shape), fov_mm=tuple(phantom_fov_mm), seed=int(phantom_seed), device=device
        )
        hu, affine, marks, world, source = (
            ph.hu,
            ph.affine,
            ph.landmarks,
            ph.world,
            f"phantom seed {phantom_seed}",
        )
        if landmarks is not None:
            marks = load_landmarks(landmarks, world=world)
    else:
        hu, affine = load_ct(volume)
        source = str(volume)
        marks = load_landmarks(landmarks, world=world) if landmarks is not None else None
    if marks is not None:
        validate_landmarks(marks, tuple(hu.shape), affine, source=str(landmarks or "phantom landmarks"))
        names = [n for n in DEEPFLUORO_LANDMARKS if n in marks] + [
            n for n in marks if n not in DEEPFLUORO_LANDMARKS
        ]
        points = torch.stack([marks[n] for n in names])
    else:
        points = box_points(tuple(hu.shape), affine)
        names = [f"box{i}" for i in range(points.shape[0])]
    spacing = float(detector_extent_mm) / int(detector_size)
    det = warp_drr.Detector(int(detector_size), int(detector_size), float(sdd), spacing, spacing)
    T_world_from_iso, T_iso_from_cam = sampling.reference_view(
        tuple(hu.shape), affine, reference, sod=float(sod), world=world
    )
    view_refs = None
    if view_angles is not None:
        from .fixed_views import fixed_view_references

        view_refs = fixed_view_references(T_world_from_iso, T_iso_from_cam, tuple(view_angles)).to(device)
    hu = hu.to(device)
    # check=False: training poses come from Exp() and are rigid by construction; validating each call would
    # cost a host synchronisation per render on CUDA.
    structure = None
    if mask is not None:
        from .data.structures import load_structure_mask

        structure = load_structure_mask(mask, labels, tuple(hu.shape), affine)  # ContrastVolume moves it
        source += f" | structures {list(labels) if labels is not None else 'all labels'} of {mask}"
    contrast = ContrastVolume(hu, intensity, structure)
    drr = warp_drr.DRR(contrast(1.0), affine, det, method=method, check=False)
    return Scene(
        hu=hu,
        affine=affine,
        points=points,
        point_names=names,
        T_world_from_iso=T_world_from_iso.to(device),
        T_iso_from_cam=T_iso_from_cam.to(device),
        detector=det,
        drr=drr,
        intensity=intensity,
        source=source,
        contrast=contrast,
        view_refs=view_refs,
        world=world,
    )


def build_scene_from_config(cfg, device: torch.device) -> Scene:
    """:func:`build_scene` from a :class:`mvreg.training_config.Config` (its data, detector and sampling sections)."""
    return build_scene(
        volume=cfg.data.volume,
        landmarks=cfg.data.landmarks,
        world=cfg.data.world,
        phantom_shape=cfg.data.phantom_shape,
        phantom_fov_mm=cfg.data.phantom_fov_mm,
        phantom_seed=cfg.data.phantom_seed,
        detector_size=cfg.detector.size,
        sdd=cfg.detector.sdd,
        detector_extent_mm=cfg.detector.extent_mm,
        sod=cfg.sampling.sod,
        intensity=cfg.data.intensity,
        method=cfg.data.method,
        device=device,
        specimen=cfg.data.specimen,
        reference=cfg.sampling.reference,
        view_angles=cfg.sampling.view_angles(),
        mask=cfg.data.mask,
        labels=cfg.data.labels,
    )
