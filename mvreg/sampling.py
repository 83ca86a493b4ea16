"""Multi-view pose sampling around a reference view (the paper's §3B, ``method.md`` §2).

Frames
------
The perturbations live in an **isocentre frame** ``iso``: origin at the volume centre, axes parallel to the
reference camera's (``+x`` detector columns, ``+y`` detector rows, ``+z`` from the source toward the
detector). A reference view is the pair ``(T_world_from_iso, T_iso_from_cam_ref)``; for the PA builder the
reference camera sits at ``(0, 0, −sod)`` in ``iso``, looking along ``+z`` through the centre.

For one sample with twists ``ε_1 … ε_N`` (se(3), order (ω rad, v mm) as in :mod:`mvreg.se3`)::

    ΔT_i                = Exp(ε_i)                           (a transform of the iso frame)
    T_iso_from_cam_i    = ΔT_i · T_iso_from_cam_ref           (the paper's T_i = ΔT_i · T_PA)
    T_world_from_cam_i  = T_world_from_iso · T_iso_from_cam_i

so the rotation part of ``ε`` turns the C-arm about the isocentre (axis ``ω`` in reference-camera axes) and
``v`` shifts it, independent of where the CT's world origin lies. This equals DiffPose's construction, whose
DiffDRR-0.3 camera frame had its origin half-way between source and detector, at the isocentre.

Distribution (``ε_1 ~ N(μ, σ²)``, twists ``ε ~ N(0, k·σ²)`` with ``k = 2`` in the paper, ``ε_i = ε_1 + ε``
for every further view ``i ≥ 2``, each with its own twist) — see :class:`PoseDistribution`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from . import se3

__all__ = [
    "DIFFPOSE_AXES",
    "DIFFPOSE_ROT_STD",
    "DIFFPOSE_SOD_MM",
    "DIFFPOSE_TRANS_MEAN",
    "DIFFPOSE_TRANS_STD",
    "REFERENCE_VIEWS",
    "PoseDistribution",
    "pa_reference",
    "pairwise_twists",
    "from_diffpose_axes",
    "poses_from_twists",
    "reference_view",
    "sample_twists",
    "twists_from_normal",
    "views_from_twists",
    "volume_center",
]

#: Source-to-isocentre distance (mm) of the default reference view: DiffDRR 0.3's half source-to-detector
#: distance for DeepFluoro (1020 / 2 = 510 mm) plus DiffPose's mean depth offset of 250 mm (see
#: :class:`PoseDistribution`) — a magnification of 1020 / 760 ≈ 1.34.
DIFFPOSE_SOD_MM = 760.0

#: DiffPose's offset distribution (``get_random_offset``) in *its* axes — the patient's left–right,
#: anterior–posterior (the viewing direction of its AP reference) and superior–inferior axes: rotation σ (rad)
#: and translation mean / σ (mm) per axis.
DIFFPOSE_ROT_STD = (0.2, 0.1, 0.25)
DIFFPOSE_TRANS_MEAN = (10.0, 250.0, 5.0)
DIFFPOSE_TRANS_STD = (70.0, 90.0, 50.0)

#: Iso-frame axis ``k`` (columns, rows, depth) is DiffPose's axis ``DIFFPOSE_AXES[k]`` (left–right,
#: superior–inferior, anterior–posterior); derived in :class:`PoseDistribution`.
DIFFPOSE_AXES = (0, 2, 1)


def from_diffpose_axes(values) -> tuple[float, float, float]:
    """Three per-axis numbers in DiffPose's axes (left–right, anterior–posterior, superior–inferior) → the
    iso frame's (columns, rows, depth), by :data:`DIFFPOSE_AXES`; the same map for rotations and translations."""
    values = tuple(float(v) for v in values)
    if len(values) != 3:
        raise ValueError(f"need 3 numbers, got {len(values)}")
    return tuple(values[j] for j in DIFFPOSE_AXES)


_ROT_STD = from_diffpose_axes(DIFFPOSE_ROT_STD)
_TRANS_STD = from_diffpose_axes(DIFFPOSE_TRANS_STD)
# the depth mean (250 mm) is folded into DIFFPOSE_SOD_MM; the in-plane means stay
_TRANS_MEAN = from_diffpose_axes(DIFFPOSE_TRANS_MEAN[:1] + (0.0,) + DIFFPOSE_TRANS_MEAN[2:])


@dataclass
class PoseDistribution:
    """Gaussian distribution of the first view's twist ``ε_1`` and of the inter-view twists.

    All vectors are in iso-frame axes (x columns, y rows, z depth, see the module docstring):

    Attributes:
        rot_mean, rot_std: mean and standard deviation of ``ω`` (rad), 3 numbers each.
        trans_mean, trans_std: mean and standard deviation of ``v`` (mm), 3 numbers each.
        twist_variance_factor: the twist ``ε ~ N(0, k·σ²)``; the paper's ``k = 2``.

    Defaults — DiffPose's spreads, moved into our axes. DiffPose draws the offset in se(3) log coordinates and
    composes it after its AP isocentre pose in the volume frame (``isocenter_pose.compose(offset)``, pytorch3d's
    row-vector order: ``T = T_off · T_iso`` for column vectors). So the offset acts in the volume frame, about
    the volume centre, and its rotation and translation components share one set of axes: x = left–right,
    y = anterior–posterior (the 250 ± 90 mm term: depth along its beam), z = superior–inferior
    (:data:`DIFFPOSE_ROT_STD` …). Our offset ``Exp(ε)`` is also composed on the left, in the iso frame whose
    origin is the volume centre and whose axes are the reference camera's: columns (the patient's left–right
    for a PA or AP view), rows (the long axis, toward the feet) and depth (the beam, anterior–posterior). Axis
    for axis that is DiffPose's (x, z, y) — :data:`DIFFPOSE_AXES` — for rotations and translations alike:

    - rotations σ = (0.2, 0.25, 0.1) rad: 0.2 about left–right, **0.25 about the patient's long axis** (rows),
      **0.1 about the viewing axis** (depth);
    - translations N(10, 70) along columns, N(5, 50) along rows, N(250, 90) in depth, the 250 mm mean folded
      into the reference view (``DIFFPOSE_SOD_MM`` = 510 + 250 mm), so ``trans_mean`` keeps the in-plane means.

    Axis *directions* may differ in sign between the two frames: that leaves every zero-mean spread unchanged
    and could only mirror the 10 mm and 5 mm in-plane means, well inside their 70 mm and 50 mm spreads.
    Every number is configurable.
    """

    rot_mean: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rot_std: tuple[float, float, float] = _ROT_STD
    trans_mean: tuple[float, float, float] = _TRANS_MEAN
    trans_std: tuple[float, float, float] = _TRANS_STD
    twist_variance_factor: float = 2.0

    def __post_init__(self):
        for name in ("rot_mean", "rot_std", "trans_mean", "trans_std"):
            value = tuple(float(x) for x in getattr(self, name))
            if len(value) != 3:
                raise ValueError(f"{name} must have 3 numbers (x, y, z), got {len(value)}")
            if not all(math.isfinite(x) for x in value):
                raise ValueError(f"{name} must be finite, got {value}")
            setattr(self, name, value)
        for name in ("rot_std", "trans_std"):
            if any(x < 0 for x in getattr(self, name)):
                raise ValueError(f"{name} must be non-negative, got {getattr(self, name)}")
        if not (math.isfinite(self.twist_variance_factor) and self.twist_variance_factor >= 0):
            raise ValueError(
                f"twist_variance_factor must be finite and >= 0, got {self.twist_variance_factor}"
            )

    def mean(self, dtype=torch.float32, device=None) -> torch.Tensor:
        """``μ`` as a ``(6,)`` twist ``(ω rad, v mm)``."""
        return torch.tensor(self.rot_mean + self.trans_mean, dtype=dtype, device=device)

    def std(self, dtype=torch.float32, device=None) -> torch.Tensor:
        """``σ`` as a ``(6,)`` vector (rad, mm)."""
        return torch.tensor(self.rot_std + self.trans_std, dtype=dtype, device=device)


def sample_twists(
    n_samples: int,
    n_views: int,
    distribution: PoseDistribution,
    *,
    generator: torch.Generator | None = None,
    dtype: torch.dtype = torch.float32,
    device=None,
) -> torch.Tensor:
    """Sample per-view twists ``ε_i`` for ``n_samples`` independent multi-view samples.

    ``ε_1 ~ N(μ, σ²)``; for each further view ``i ≥ 2`` an independent twist ``ε ~ N(0, k·σ²)`` gives
    ``ε_i = ε_1 + ε`` (so ``ε_i`` has variance ``(1 + k)·σ²``).

    Args:
        n_samples: batch size ``B`` (≥ 1).
        n_views: views per sample ``N`` (≥ 1; the method needs ≥ 2, the single-view baseline uses 1 or more).
        distribution: the :class:`PoseDistribution`.
        generator: torch random generator (on ``device``'s type, or CPU) for reproducible draws.

    Returns:
        ``(B, N, 6)`` twists ``(ω rad, v mm)``.
    """
    if not isinstance(n_samples, int) or n_samples < 1:
        raise ValueError(f"n_samples must be a positive integer, got {n_samples!r}")
    if not isinstance(n_views, int) or n_views < 1:
        raise ValueError(f"n_views must be a positive integer, got {n_views!r}")
    gen_device = generator.device if generator is not None else torch.device("cpu")
    # Draw on the generator's device (so a CPU generator gives the same numbers for any target device).
    z = torch.randn(n_samples, n_views, 6, generator=generator, dtype=torch.float64, device=gen_device)
    mu = distribution.mean(torch.float64, gen_device)
    sigma = distribution.std(torch.float64, gen_device)
    eps = twists_from_normal(z, mu, sigma, distribution.twist_variance_factor)
    return eps.to(device=device if device is not None else gen_device, dtype=dtype)


def twists_from_normal(z: torch.Tensor, mu: torch.Tensor, sigma: torch.Tensor, k: float) -> torch.Tensor:
    """The twists :func:`sample_twists` makes from its standard normal draws, on their device.

    Args:
        z: ``(B, N, 6)`` standard normal draws.
        mu, sigma: ``(6,)`` mean and standard deviation of ``ε_1`` (rad, mm), on ``z``'s device.
        k: the twist variance factor (``ε ~ N(0, k·σ²)`` between views).

    Returns:
        ``(B, N, 6)`` twists ``(ω rad, v mm)`` in ``z``'s dtype: ``ε_1 = μ + σ z_1``, ``ε_i = ε_1 + √k σ z_i``.
        Pure tensor arithmetic (no host synchronisation), so it can run inside a captured CUDA graph.
    """
    first = mu + sigma * z[:, :1]
    twists = math.sqrt(k) * sigma * z[:, 1:]
    return torch.cat([first, first + twists], dim=1)


def pairwise_twists(eps: torch.Tensor) -> torch.Tensor:
    """Known twists between views: ``d[b, i, j] = ε_j − ε_i`` (``(B, N, 6)`` → ``(B, N, N, 6)``).

    For two views ``d[:, 0, 1]`` is the paper's ``ε`` (``ε_2 = ε_1 + ε``).
    """
    if eps.ndim != 3 or eps.shape[-1] != 6:
        raise ValueError(f"eps must have shape (B, N, 6), got {tuple(eps.shape)}")
    return eps[:, None, :, :] - eps[:, :, None, :]


def views_from_twists(eps: torch.Tensor, T_iso_from_cam_ref: torch.Tensor) -> torch.Tensor:
    """``T_iso_from_cam = Exp(ε) · T_iso_from_cam_ref`` for twists ``(..., 6)`` → ``(..., 4, 4)`` (mm)."""
    return se3.se3_exp(eps) @ T_iso_from_cam_ref.to(eps.dtype)


def poses_from_twists(
    eps: torch.Tensor, T_world_from_iso: torch.Tensor, T_iso_from_cam_ref: torch.Tensor
) -> torch.Tensor:
    """World camera poses ``T_world_from_cam = T_world_from_iso · Exp(ε) · T_iso_from_cam_ref``.

    Args:
        eps: ``(..., 6)`` twists (ω rad, v mm) in iso-frame axes.
        T_world_from_iso: ``(4, 4)`` isocentre frame in world mm.
        T_iso_from_cam_ref: ``(4, 4)`` reference camera in the isocentre frame.

    Returns:
        ``(..., 4, 4)`` poses ``T_world_from_cam`` (mm), in ``eps``'s dtype and device.
    """
    se3._check_twist(eps, "eps")
    return T_world_from_iso.to(eps) @ views_from_twists(eps, T_iso_from_cam_ref.to(eps))


def volume_center(shape, affine: torch.Tensor) -> torch.Tensor:
    """World position (mm) ``(3,)`` float64 of the centre of a volume of ``shape (X, Y, Z)``: voxel index
    ``((X−1)/2, (Y−1)/2, (Z−1)/2)`` (voxels are centred on integer indices, docs/conventions.md)."""
    if len(shape) != 3:
        raise ValueError(f"shape must be (X, Y, Z), got {tuple(shape)}")
    affine = torch.as_tensor(affine, dtype=torch.float64)
    idx = torch.tensor([(s - 1) / 2 for s in shape] + [1.0], dtype=torch.float64)
    return (affine.cpu() @ idx)[:3]


# Anatomical directions of the patient axes in the two world conventions used by CT files.
_DIRECTIONS = {
    "RAS": {"right": (1.0, 0.0, 0.0), "anterior": (0.0, 1.0, 0.0), "superior": (0.0, 0.0, 1.0)},
    "LPS": {"right": (-1.0, 0.0, 0.0), "anterior": (0.0, -1.0, 0.0), "superior": (0.0, 0.0, 1.0)},
}


#: Reference views :func:`reference_view` builds.
REFERENCE_VIEWS = ("pa", "ap")


def reference_view(
    shape,
    affine: torch.Tensor,
    view: str = "pa",
    *,
    sod: float = DIFFPOSE_SOD_MM,
    world: str = "RAS",
    center: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """A reference view of a volume: ``"pa"`` (:func:`pa_reference`) or ``"ap"``.

    ``"ap"`` is the PA view turned by π about the patient's long axis through the centre: the source ``sod`` mm
    *anterior* of the centre, the beam posterior, rows toward the feet, columns toward the patient's left
    (``+x = y × z``). Which one a data set needs depends on where its C-arm source sits; the training
    distribution must cover the real views (see docs/registration.md).

    Returns:
        ``(T_world_from_iso, T_iso_from_cam_ref)`` as :func:`pa_reference`.
    """
    if view not in REFERENCE_VIEWS:
        raise ValueError(f"reference view must be one of {REFERENCE_VIEWS}, got {view!r}")
    T_world_from_iso, T_iso_from_cam = pa_reference(shape, affine, sod=sod, world=world, center=center)
    if view == "pa":
        return T_world_from_iso, T_iso_from_cam
    # A half-turn about the iso frame's y axis (the patient's long axis, since iso y = inferior) through the
    # centre: source and beam direction reverse, rows still run toward the feet.
    half_turn = torch.diag(torch.tensor([-1.0, 1.0, -1.0, 1.0], dtype=torch.float64))
    return T_world_from_iso, half_turn @ T_iso_from_cam


def pa_reference(
    shape,
    affine: torch.Tensor,
    *,
    sod: float = DIFFPOSE_SOD_MM,
    world: str = "RAS",
    center: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The posterior-anterior reference view of a volume.

    The source lies ``sod`` mm posterior of the volume centre; the beam points anterior (camera ``+z``),
    detector rows run toward the feet (``+y`` = inferior, so the head is at the top of the image) and columns
    toward the patient's right (``+x = y × z``, forced by a right-handed camera: the image is the view *from
    the source*, mirrored relative to the radiological PA display).

    Args:
        shape: ``(X, Y, Z)`` volume shape.
        affine: ``(4, 4)`` voxel → world (mm).
        sod: source-to-isocentre distance, mm.
        world: ``"RAS"`` (NIfTI, the built-in phantom) or ``"LPS"`` (DICOM, DeepFluoro) world axes.
        center: optional world isocentre (mm) ``(3,)``; default :func:`volume_center`.

    Returns:
        ``(T_world_from_iso, T_iso_from_cam_ref)``, two ``(4, 4)`` float64 transforms; their product is the
        reference pose ``T_world_from_cam``.
    """
    if world not in _DIRECTIONS:
        raise ValueError(f"world must be one of {sorted(_DIRECTIONS)}, got {world!r}")
    if not (isinstance(sod, (int, float)) and math.isfinite(sod) and sod > 0):
        raise ValueError(f"sod (source-to-isocentre distance, mm) must be positive, got {sod!r}")
    d = {k: torch.tensor(v, dtype=torch.float64) for k, v in _DIRECTIONS[world].items()}
    z = d["anterior"]
    y = -d["superior"]
    x = torch.linalg.cross(y, z)
    R = torch.stack([x, y, z], dim=1)  # columns: camera axes in world
    c = volume_center(shape, affine) if center is None else torch.as_tensor(center, dtype=torch.float64)
    T_world_from_iso = se3.make_transform(R, c)
    T_iso_from_cam = se3.make_transform(
        torch.eye(3, dtype=torch.float64), torch.tensor([0.0, 0.0, -float(sod)], dtype=torch.float64)
    )
    return T_world_from_iso, T_iso_from_cam
