"""What one registration registers: :class:`RegistrationProblem` — the CT's DRR volume with its affine, the
detector, the ``G × N`` target X-rays, the renderer and the bone voxels — and the one place its DRRs are
built. Every stage (:mod:`.stages`) takes a problem instead of these six values."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import torch

from ..preprocess import check_image


@dataclass(frozen=True)
class RegistrationProblem:
    """The fixed data of a registration of ``G`` groups of ``N`` views.

    Attributes:
        volume: ``(X, Y, Z)`` what the DRRs integrate (e.g. ``ContrastVolume(hu, "diffdrr")(2.5)``), on the
            device the registration runs on.
        affine: ``(4, 4)`` voxel → world (mm).
        detector: the ``warp_drr.Detector`` of every target image (all views share it).
        targets: ``(G, N, 1, H, W)`` X-rays in the line-integral domain (any scale: NCC is affine-invariant).
        method: the renderer, ``"siddon"`` or ``"trilinear"``.
        bone: ``(X, Y, Z)`` bool bone voxels, or ``None``; needed by ``fit_bone`` only.
        pyramid: a render at a downsampling factor ``f > 1`` integrates the volume shrunk ``f`` times per axis
            (:func:`shrink_volume`), as ITK's multi-resolution registration shrinks both images per level:
            the coarse levels, the global search and its grids cost about ``f³`` times fewer voxel steps.

    The shrunk volumes, the bone labels and the DRR modules are built once per problem and shared by its
    :meth:`select` / :meth:`repeat` copies (the same volume): every stage renders through the same modules
    instead of preparing the CT again (with ``fit_bone``, its voxel → channel map).
    """

    volume: torch.Tensor
    affine: torch.Tensor
    detector: object
    targets: torch.Tensor
    method: str = "siddon"
    bone: torch.Tensor | None = None
    pyramid: bool = False
    _shrunk: dict = field(default_factory=dict, repr=False, compare=False)
    _drrs: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def shape(self) -> tuple[int, int]:
        """``(G, N)``: groups and views per group."""
        return tuple(self.targets.shape[:2])

    @property
    def device(self) -> torch.device:
        return self.volume.device

    def select(self, groups: torch.Tensor) -> RegistrationProblem:
        """The problem of the groups ``groups`` (``(k,)`` indices) alone."""
        return replace(self, targets=self.targets[groups.to(self.targets.device)])

    def repeat(self, runs: int) -> RegistrationProblem:
        """``runs`` copies of every group, run-major (group ``r · G + g``): the targets of a batch of runs."""
        return replace(self, targets=self.targets.repeat(runs, 1, 1, 1, 1))

    def checked_targets(self, model=None) -> torch.Tensor:
        """The targets checked against their detector (and ``model``'s ``(G, N)`` when given), as ``(G · N, 1,
        H, W)`` float32 on the volume's device.

        Raises:
            ValueError: targets of the wrong shape, a size that disagrees with the detector or the pose model,
                NaN / Inf or constant images.
        """
        targets, det = self.targets, self.detector
        if targets.ndim != 5 or targets.shape[2] != 1:
            raise ValueError(f"targets must be (G, N, 1, H, W), got {tuple(targets.shape)}")
        G, N, _, H, W = targets.shape
        if (H, W) != (det.height, det.width):
            raise ValueError(f"the images are {H}x{W} pixels but their detector is {det.height}x{det.width}")
        if model is not None and model.shape != (G, N):
            raise ValueError(f"the pose model has {model.shape} groups x views, the targets {(G, N)}")
        return check_image(targets.to(self.device).float(), "X-ray").reshape(G * N, 1, H, W)

    def bone_labels(self) -> torch.Tensor:
        """The ``(X, Y, Z)`` uint8 labels (1 = bone) of ``fit_bone``, checked against the volume."""
        key = ("labels", id(self.bone), id(self.volume))
        if key not in self._drrs:  # every entry is (what was built, what it was built from)
            self._drrs[key] = (bone_labels(self.bone, self.volume), self.bone)
        return self._drrs[key][0]

    def structure(self) -> torch.Tensor:
        """``(G, N)`` float64 on the CPU: how much each target shows (:func:`mvreg.preprocess.structure_share`),
        computed once for the stages and checks that ask."""
        key = ("structure", id(self.targets))
        if key not in self._drrs:
            from ..preprocess import structure_share

            self._drrs[key] = (structure_share(self.targets[:, :, 0]).cpu(), self.targets)
        return self._drrs[key][0]

    def drr(self, detector=None, labels: torch.Tensor | None = None, factor: int = 1):
        """A ``warp_drr.DRR`` of the volume on ``detector`` (default: the problem's); with ``labels`` (the
        :meth:`bone_labels`) it renders bone and the rest as two channels. ``factor``: the render's
        downsampling factor; with :attr:`pyramid` the volume (and labels) shrunk by it."""
        import warp_drr

        det = self.detector if detector is None else detector
        # by the labels' identity: bone_labels() hands out one tensor per problem, so its stages share the module
        key = ("drr", det, int(factor), None if labels is None else id(labels), id(self.volume))
        if key in self._drrs:
            return self._drrs[key][0]
        given = labels  # kept with the module, so that no other tensor can take its id while the entry lives
        volume, affine = self.volume, self.affine
        if self.pyramid and factor > 1:
            if factor not in self._shrunk:
                self._shrunk[factor] = shrink_volume(volume, affine, factor)
            volume, affine = self._shrunk[factor]
            if labels is not None:  # a voxel of the shrunk volume is bone where any of its block is
                lkey = ("shrunk labels", int(factor), id(given))
                if lkey not in self._drrs:
                    small = shrink_volume(given.float(), self.affine, factor, reduce="max")[0]
                    self._drrs[lkey] = (small.to(torch.uint8), given)
                labels = self._drrs[lkey][0]
        label_kw = {} if labels is None else {"labels": labels, "channels": (0, 1)}
        module = warp_drr.DRR(volume, affine, det, method=self.method, check=False, **label_kw)
        self._drrs[key] = (module, given)
        return module


def bone_labels(bone, volume) -> torch.Tensor:
    """The ``(X, Y, Z)`` uint8 labels (1 = bone) of ``fit_bone`` from the bool ``bone``, checked against
    ``volume``."""
    if bone is None:
        raise ValueError("fit_bone needs the bone voxels: pass bone= (e.g. registration_bone(scene))")
    bone = torch.as_tensor(bone)
    if tuple(bone.shape) != tuple(volume.shape):
        raise ValueError(f"the bone mask is {tuple(bone.shape)} but the volume {tuple(volume.shape)}")
    if not bool(bone.any()):
        raise ValueError(
            "fit_bone: the CT has no bone voxel (none above 350 HU); register without fit_bone (--set local.similarity.fit_bone=false)"
        )
    return bone.to(device=volume.device, dtype=torch.uint8)


def registration_bone(scene) -> torch.Tensor:
    """``(X, Y, Z)`` bool: the voxels ``fit_bone`` treats as bone (above 350 HU, the threshold of both
    intensity models)."""
    from ..scene import BONE_HU

    return scene.hu > BONE_HU


def registration_volume(scene, cfg) -> torch.Tensor:
    """The ``(X, Y, Z)`` volume the registration DRRs integrate: the scene's CT (HU) converted by the DRR
    model of ``cfg`` (a :class:`~.config.RegisterConfig`: ``drr.intensity`` with ``drr.bone_multiplier``),
    on the scene's device; zero outside the scene's structure mask when it has one (``--mask`` / ``--labels``)."""
    from ..scene import intensity_volume

    volume = intensity_volume(scene.hu, cfg.drr.intensity, cfg.drr.bone_multiplier)
    structure = scene.contrast.structure
    return volume if structure is None else volume * structure


def shrink_volume(volume: torch.Tensor, affine: torch.Tensor, factor: int, reduce: str = "mean"):
    """``volume (X, Y, Z)`` averaged (``reduce="max"``: maximum) over blocks of ``factor³`` voxels, zero-padded
    to whole blocks (outside the CT is air), and its ``(4, 4)`` voxel → world affine (mm): the block ``i`` is
    centred on the original voxels ``f·i … f·i + f − 1``. The mean keeps every line integral through the
    blocks (a ray crossing a block at length ``L`` integrates its mean over ``L``)."""
    f = int(factor)
    if f < 1:
        raise ValueError(f"the shrink factor must be a positive integer, got {factor!r}")
    x = volume[None, None].float()
    pad = [(-n) % f for n in volume.shape]
    x = torch.nn.functional.pad(x, (0, pad[2], 0, pad[1], 0, pad[0]))
    pool = torch.nn.functional.avg_pool3d if reduce == "mean" else torch.nn.functional.max_pool3d
    small = pool(x, f)[0, 0].to(volume.dtype).contiguous()
    A = torch.as_tensor(affine, dtype=torch.float64)
    scale = torch.eye(4, dtype=torch.float64)
    scale[:3, :3] *= f
    scale[:3, 3] = (f - 1) / 2
    return small, (A.to(scale.device) @ scale).to(A.device)

