"""``project``: line integrals of a voxel volume along source -> target segments (the stateless public op)."""

import math

import torch

from . import _checks
from ._autograd import ProjectFunction, RayPlan

METHODS = ("siddon", "trilinear")
#: Approximate methods, not exact to rounding: ``"trilinear_texture"`` is trilinear's march with each sample
#: interpolated by the GPU's texture hardware (its weights quantized to 1/256; docs/warp_drr.md, "Volume reads").
APPROXIMATE_METHODS = ("trilinear_texture",)

__all__ = ["project", "METHODS", "APPROXIMATE_METHODS", "check_method"]


def check_method(method) -> str:
    """``method`` if it is one of ``METHODS`` or ``APPROXIMATE_METHODS``; else a ValueError naming them."""
    if method not in METHODS + APPROXIMATE_METHODS:
        raise ValueError(f"method must be one of {METHODS + APPROXIMATE_METHODS}, got {method!r}")
    return method


def _broadcast_plan(points: torch.Tensor, shape: torch.Size) -> tuple[torch.Tensor, int, int]:
    """Rows ``(M, 3)`` and ``(rep, count)`` such that ray ``n`` of ``shape`` reads row ``(n // rep) % count``.

    Without a copy when the broadcast dims of ``points`` (left-padded to ``len(shape)``) are 1 outside one
    contiguous run of full dims: e.g. sources ``(B, 1, 1, 3)`` against targets ``(B, H, W, 3)``, or targets
    ``(H, W, 3)`` shared by a batch of sources. Other patterns are materialised.
    """
    lead = (1,) * (len(shape) - (points.ndim - 1)) + tuple(points.shape[:-1])
    full = [i for i, (a, b) in enumerate(zip(lead, shape)) if a == b and b != 1]
    if not full:
        return points.reshape(1, 3), 1, 1
    first, last = full[0], full[-1]
    if all(lead[i] == shape[i] for i in range(first, last + 1)):
        rep = math.prod(shape[last + 1 :])
        count = math.prod(shape[first : last + 1])
        return points.reshape(count, 3), rep, count
    return points.expand(*shape, 3).reshape(-1, 3), 1, math.prod(shape)


def affine_inverse(affine: torch.Tensor) -> torch.Tensor:
    """Inverse of a (4, 4) affine ``[[A, t], [0, 1]]`` in float64 on the affine's device, in closed form
    (``A^-1`` rows are ``(a1 x a2, a2 x a0, a0 x a1) / det A`` for the columns ``a_i`` of ``A``): elementwise ops
    only, so no solver and no host synchronisation on CUDA. The affine must be invertible (``check=True`` or
    ``DRR`` validated it)."""
    a = affine.to(torch.float64)
    cols = a[:3, :3].T  # rows of cols are the columns a0, a1, a2
    rows = torch.stack([torch.linalg.cross(cols[1], cols[2]), torch.linalg.cross(cols[2], cols[0]),
                        torch.linalg.cross(cols[0], cols[1])])
    rows = rows / (cols[0] * rows[0]).sum()
    # the bottom row from an on-device eye: assigning a Python scalar to a CUDA element is a host-to-device copy
    out = torch.eye(4, dtype=torch.float64, device=a.device)
    out[:3, :3] = rows
    out[:3, 3] = -(rows @ a[:3, 3])
    return out


_INVERSE_CACHE: dict = {}
_INVERSE_CACHE_SIZE = 64


def world_to_index(affine: torch.Tensor, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    """The (4, 4) index <- world matrix the kernels use, on ``device`` in ``dtype``, from a (4, 4) voxel -> world
    affine (mm), without a host synchronisation.

    A CPU affine is inverted on the CPU and its copy on ``device`` is cached by the affine's values (reading a
    CPU tensor is free), so repeated calls with one geometry make no host -> device copy, which on CUDA would
    block the host. An affine on another device is inverted there by ``affine_inverse`` (no sync).
    """
    if affine.device.type != "cpu":
        return affine_inverse(affine.to(device)).to(dtype).contiguous()
    key = (tuple(affine.detach().to(torch.float64).flatten().tolist()), device, dtype)
    inv = _INVERSE_CACHE.get(key)
    if inv is None:
        if len(_INVERSE_CACHE) >= _INVERSE_CACHE_SIZE:
            _INVERSE_CACHE.clear()
        host = affine_inverse(affine.detach())
        inv = _INVERSE_CACHE[key] = host.to(device=device, dtype=dtype).contiguous()
    return inv


def _check_devices(volume, sources, targets) -> None:
    devices = {"volume": volume.device, "sources": sources.device, "targets": targets.device}
    if len(set(devices.values())) > 1:
        listed = ", ".join(f"{k} on {v}" for k, v in devices.items())
        raise ValueError(f"all tensors must be on one device, got {listed}")
    if volume.device.type not in ("cpu", "cuda"):
        raise ValueError(f"warp_drr runs on cpu or cuda devices, got {volume.device}")


def _check_dtypes(volume, sources, targets) -> None:
    if sources.dtype != targets.dtype:
        raise TypeError(f"sources ({sources.dtype}) and targets ({targets.dtype}) must share one dtype")
    if volume.dtype.itemsize > sources.dtype.itemsize:
        raise TypeError(
            f"volume is {volume.dtype} but rays are {sources.dtype}: the volume may not be more precise than "
            "the computation; cast the rays up or the volume down"
        )


def project(
    volume: torch.Tensor,
    affine,
    sources: torch.Tensor,
    targets: torch.Tensor,
    *,
    method: str = "siddon",
    samples_per_voxel: float = 2.0,
    check: bool = True,
) -> torch.Tensor:
    """Integrate ``volume`` along the segments from ``sources`` to ``targets``.

    Args:
        volume: ``(X, Y, Z)`` float16/32/64 tensor on CPU or CUDA, indexed like a nibabel data array. Voxel
            ``(i, j, k)`` is centred at ``affine @ (i, j, k, 1)`` and fills ``index ± ½`` on each axis.
        affine: ``(4, 4)`` voxel -> world matrix (mm); any invertible affine. Not differentiated.
        sources, targets: ``(..., 3)`` world points (mm), float32 or float64, broadcast against each other.
        method: ``"siddon"`` (exact for the piecewise-constant voxel volume) or ``"trilinear"`` (midpoint rule
            over the trilinearly interpolated volume, on each ray's own in-volume range); or
            ``"trilinear_texture"``: trilinear's samples interpolated by the texture hardware (approximate,
            faster; float32/float16 volumes, no volume gradient; see docs/warp_drr.md, "Volume reads").
        samples_per_voxel: trilinear only: samples per voxel length of index-space path, finite, in
            ``(0, 1024]``.
        check: validate values too (NaN/Inf in any input, singular affine). The volume's values are scanned once
            per tensor and version (an unchanged volume passed again costs nothing; an in-place edit is scanned
            anew); the rays and affine every call, which on CUDA costs one host synchronisation. Pass ``False``
            in hot CUDA loops on inputs you have validated.

    Returns:
        Tensor of the broadcast shape ``(...)``: the integral over the part of each segment inside the volume,
        in volume units × mm, in the rays' dtype. Differentiable (once) w.r.t. ``volume``, ``sources`` and
        ``targets``. The volume gradient ``(X, Y, Z)`` is accumulated in the rays' dtype and rounded once to the
        volume's dtype: for float16 storage that is float16 precision (relative error ≤ 2⁻¹¹), and a gradient
        beyond float16's range raises ``FloatingPointError`` (checking costs one host sync on CUDA). On CUDA
        it is an atomic scatter: under ``torch.use_deterministic_algorithms(True)`` it raises (or warns with
        ``warn_only``); on CPU it is deterministic.

    Volumes are limited to fewer than 2³¹ voxels and storage elements (32-bit offsets in the kernels).
    """
    check_method(method)
    samples_per_voxel = _checks.check_samples_per_voxel(samples_per_voxel)
    volume = _checks.check_volume(volume)
    _checks.check_sample_count(samples_per_voxel, tuple(volume.shape))
    sources = _checks.check_points(sources, "sources")
    targets = _checks.check_points(targets, "targets")
    _check_devices(volume, sources, targets)
    _check_dtypes(volume, sources, targets)
    try:
        shape = torch.broadcast_shapes(sources.shape[:-1], targets.shape[:-1])
    except RuntimeError as exc:
        raise ValueError(
            f"sources {tuple(sources.shape)} and targets {tuple(targets.shape)} do not broadcast"
        ) from exc
    num_rays = math.prod(shape)
    if num_rays == 0:
        raise ValueError(f"no rays: the broadcast shape {tuple(shape)} is empty")

    affine_t = _checks.check_affine_shape(_checks.as_tensor(affine, "affine"))
    if check:
        problem = _checks.affine_problem(affine_t)
        if problem:
            raise ValueError(problem)
    inv_affine = world_to_index(affine_t, volume.device, sources.dtype)
    if check:
        # The volume once per version (it is usually the same tensor call after call); the rays every call.
        _checks.check_volume_values(volume)
        _checks.raise_if_nonfinite({"sources": sources, "targets": targets})

    src_rows, src_rep, src_count = _broadcast_plan(sources, shape)
    tgt_rows, tgt_rep, tgt_count = _broadcast_plan(targets, shape)
    grid_h, grid_w = (shape[-2], shape[-1]) if len(shape) >= 2 else (1, num_rays)
    plan = RayPlan(
        num_rays, src_rep, src_count, tgt_rep, tgt_count, method, float(samples_per_voxel), grid_h, grid_w
    )
    out = ProjectFunction.apply(volume, inv_affine, src_rows, tgt_rows, plan, torch.is_grad_enabled())
    return out.reshape(shape)
