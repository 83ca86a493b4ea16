"""The image similarity registration ascends: z-scored NCC, DiffPose's multiscale NCC, gradient correlation,
and the per-view weights.

Every similarity is evaluated in float64 from the (float32) renders, and returns the renders' dtype. Float32 is
not enough here: the windowed NCC divides by window variances down to ``eps = 1e-5`` of the image variance, so in
near-flat windows (an X-ray's background) float32 rounding of the window statistics reaches the gradient
magnified ~10⁵ times (about 1 % of the gradient's norm on a 32² phantom pair), and the optimiser's result then
hangs on summation order: on a GPU, whose reductions are split by batch size, a pair registered in a batch ended
up to 1.3 mm from where it ends alone. Float64 keeps the statistics' rounding ~10⁹ times smaller.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


_F64 = torch.float64


def _zscore(x: torch.Tensor, eps: float = 1e-8, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Per-image z-score of ``(M, 1, H, W)`` (population std); with a ``mask`` (broadcast, float 0 / 1) the
    statistics come from the masked pixels and the result is 0 outside them."""
    flat = x.flatten(1)
    if mask is None:
        mu = flat.mean(1, keepdim=True)
        var = flat.var(1, unbiased=False, keepdim=True)
        return ((flat - mu) / torch.sqrt(var + eps)).view_as(x)
    w = mask.expand_as(x).flatten(1)
    n = w.sum(1, keepdim=True)
    mu = (flat * w).sum(1, keepdim=True) / n
    var = (((flat - mu) * w) ** 2).sum(1, keepdim=True) / n
    return ((flat - mu) * w / torch.sqrt(var + eps)).view_as(x)


#: ``"mncc_fg"``'s foreground: windows whose DRR variance exceeds this share of the DRR's global variance (the
#: images are z-scored, so a share; air windows of a DRR have none).
FOREGROUND_VARIANCE = 1e-3


def similarity_target(
    target: torch.Tensor,
    kind: str = "ncc",
    patch_size: int = 13,
    patch_weight: float = 0.5,
    mask: torch.Tensor | None = None,
):
    """Prepare fixed images once; returns ``sim(moving (M, 1, H, W)) → (M,)`` in ``[−1, 1]``.

    ``"ncc"``: the mean of the product of the z-scored images (population std), as :func:`mvreg.losses.ncc`.
    ``"mncc"``: ``(1 − w)·NCC + w·mean over every patch_size² window (stride 1) of the window's NCC``, both
    images z-scored globally first; window statistics by box filters (DiffDRR's patch NCC, computed without
    unfolding). Windows with no contrast contribute 0.
    ``"gc"``: gradient correlation (Penney et al. 1998), ``½ (NCC(∂ₓm, ∂ₓt) + NCC(∂ᵧm, ∂ᵧt))`` of the 3 × 3
    Sobel derivatives over the pixels whose 3 × 3 neighbourhood lies inside the image (and the mask): it
    compares edges, not intensities, so a contrast that differs between bone and soft tissue moves it less.

    Args:
        target: ``(M, 1, H, W)`` fixed images.
        mask: optional ``(H, W)`` bool: only these pixels count (statistics and sums; for ``"mncc"`` only the
            windows lying wholly inside it), e.g. :func:`mvreg.preprocess.border_mask` against collimators.
    """
    if target.ndim != 4 or target.shape[1] != 1:
        raise ValueError(f"target must be (M, 1, H, W), got {tuple(target.shape)}")
    m = None
    if mask is not None:
        if tuple(mask.shape) != tuple(target.shape[-2:]):
            raise ValueError(f"mask must be {tuple(target.shape[-2:])}, got {tuple(mask.shape)}")
        if not bool(mask.any()):
            raise ValueError("the similarity mask keeps no pixel")
        m = mask.to(device=target.device, dtype=_F64)[None, None]
    zt = _zscore(target.to(_F64), mask=m)
    count = float(m.sum()) if m is not None else float(target.shape[-1] * target.shape[-2])
    if kind == "ncc":

        def sim(moving: torch.Tensor) -> torch.Tensor:
            return ((_zscore(moving.to(_F64), mask=m) * zt).flatten(1).sum(1) / count).to(moving.dtype)

        return sim
    if kind == "gc":
        return _gradient_correlation(target.to(_F64), m)
    if kind not in ("mncc", "mncc_fg"):
        raise ValueError(f"similarity must be 'ncc', 'mncc', 'mncc_fg' or 'gc', got {kind!r}")
    p = int(patch_size)
    if p > min(target.shape[-2:]):
        raise ValueError(
            f"patch size {p} exceeds the {target.shape[-2]}x{target.shape[-1]} image (choose a smaller --patch-size)"
        )
    eps = 1e-5  # DiffDRR's InstanceNorm eps, in units of the global variance (the images are z-scored)

    def box(x):
        return F.avg_pool2d(x, p, stride=1)

    mt = box(zt)
    vt = (box(zt * zt) - mt * mt).clamp_min(0)
    w = float(patch_weight)
    # windows wholly inside the mask (all of them without one)
    inside = None if m is None else (box(m) > 1 - 1e-6).to(_F64)
    n_windows = float(inside.sum()) if inside is not None else float(mt.shape[-1] * mt.shape[-2])
    if n_windows == 0:
        raise ValueError(f"no {p}x{p} window fits inside the similarity mask")

    def sim(moving: torch.Tensor) -> torch.Tensor:
        zm = _zscore(moving.to(_F64), mask=m)
        glob = (zm * zt).flatten(1).sum(1) / count
        mm = box(zm)
        vm = (box(zm * zm) - mm * mm).clamp_min(0)
        cov = box(zm * zt) - mm * mt
        local = cov / torch.sqrt((vm + eps) * (vt + eps))
        if inside is not None:
            local = local * inside
        if kind == "mncc_fg":  # the windows where the DRR shows something: air windows say nothing either way
            fg = (vm > FOREGROUND_VARIANCE).to(_F64) * (1.0 if inside is None else inside)
            patch = (local * fg).flatten(1).sum(1) / fg.flatten(1).sum(1).clamp_min(1.0)
        else:
            patch = local.flatten(1).sum(1) / n_windows
        return ((1 - w) * glob + w * patch).to(moving.dtype)

    return sim


def bone_fit(target: torch.Tensor, mask: torch.Tensor | None = None, bounds=(0.25, 4.0)):
    """Prepare fixed images ``(M, 1, H, W)`` once; returns ``combine(channels (M, 2, H, W)) → (image (M, 1, H, W),
    factor (M,))`` with ``image = rest + factor · bone``.

    The factor comes from the least-squares fit ``target ≈ α·rest + β·bone + c`` over the pixels of ``mask``
    (``(H, W)`` bool; all pixels without one): ``factor = β / α``, which maximises the NCC of the target with
    ``rest + factor · bone`` (for ``α > 0``); clamped to ``bounds``, and 1 where the fit is degenerate (no bone in
    the view, ``α ≤ 0``). It is computed without gradient: at an interior optimum the similarity's derivative
    with respect to it is zero (envelope theorem), so the pose gradient through the two channels is exact.
    The fit's sums are float64 (as the similarities, module docstring); the image keeps the channels' dtype.
    """
    lo, hi = (float(b) for b in bounds)
    w = None
    if mask is not None:
        w = mask.to(device=target.device, dtype=_F64)[None, None]
    n = float(w.sum()) if w is not None else float(target.shape[-1] * target.shape[-2])

    def centred(x):
        xw = x if w is None else x * w
        mu = xw.flatten(1).sum(1).view(-1, 1, 1, 1) / n
        return (x - mu) if w is None else (x - mu) * w

    tc = centred(target.to(_F64))

    def dot(a, b):
        return (a * b).flatten(1).sum(1)

    def combine(channels: torch.Tensor):
        rest, bone = channels[:, :1], channels[:, 1:2]
        with torch.no_grad():
            rc, bc = centred(rest.to(_F64)), centred(bone.to(_F64))
            grr, gbb, grb = dot(rc, rc), dot(bc, bc), dot(rc, bc)
            cr, cb = dot(tc, rc), dot(tc, bc)
            det = grr * gbb - grb * grb
            alpha = gbb * cr - grb * cb  # × 1 / det
            beta = grr * cb - grb * cr
            ok = (det > 1e-12 * grr * gbb) & (alpha * det.sign() > 0) & (gbb > 0)
            factor = torch.where(ok, beta / alpha.where(ok, torch.ones_like(alpha)), torch.ones_like(alpha))
            factor = factor.nan_to_num(1.0).clamp(lo, hi).to(bone.dtype)
        return rest + factor.view(-1, 1, 1, 1) * bone, factor

    return combine


_SOBEL = torch.tensor([[-1.0, 0.0, 1.0], [-2.0, 0.0, 2.0], [-1.0, 0.0, 1.0]]) / 8


_SOBEL_ON: dict = {}


def _sobel(x: torch.Tensor) -> torch.Tensor:
    """``(M, 1, H, W)`` → ``(M, 2, H − 2, W − 2)``: the Sobel derivatives along the columns and the rows."""
    key = (str(x.device), x.dtype)
    if key not in _SOBEL_ON:  # made once per device: a host → device copy per call could not be graph-captured
        _SOBEL_ON[key] = torch.stack([_SOBEL, _SOBEL.T])[:, None].to(x)
    return F.conv2d(x, _SOBEL_ON[key])


def _gradient_correlation(target: torch.Tensor, m: torch.Tensor | None):
    if min(target.shape[-2:]) < 3:
        raise ValueError(
            f"gradient correlation needs images of at least 3x3 pixels, got {tuple(target.shape[-2:])}"
        )
    # pixels whose whole 3 × 3 stencil is inside the mask
    inner = None if m is None else (F.avg_pool2d(m, 3, stride=1) > 1 - 1e-6).to(_F64)
    if inner is not None and not bool(inner.any()):
        raise ValueError("no 3x3 neighbourhood fits inside the similarity mask")
    count = (
        float(inner.sum()) if inner is not None else float((target.shape[-2] - 2) * (target.shape[-1] - 2))
    )

    def z(x):  # both derivatives z-scored separately: (M, 2, h, w) → (2M, 1, h, w)
        g = _sobel(x)
        return _zscore(g.reshape(-1, 1, *g.shape[-2:]), mask=inner)

    zt = z(target)

    def sim(moving: torch.Tensor) -> torch.Tensor:
        return ((z(moving.to(_F64)) * zt).flatten(1).sum(1).view(-1, 2).mean(1) / count).to(moving.dtype)

    return sim


def view_weights(sim: torch.Tensor, kind: str = "paper", worst_weight: float = 0.8) -> torch.Tensor:
    """Per-view loss weights ``(G, N)`` from the similarities ``(G, N)`` (no gradient).

    ``"paper"``: the view with the lowest similarity of its group gets ``worst_weight`` (0.8), the others share
    ``1 − worst_weight`` (0.2 for two views); a single view gets 1. ``"equal"``: ``1/N`` each.
    """
    N = sim.shape[1]
    if kind == "equal" or N == 1:
        return torch.full_like(sim, 1.0 / N)
    if kind != "paper":
        raise ValueError(f"weighting must be 'paper' or 'equal', got {kind!r}")
    # (exact ties, which do not occur with real images, would give every tied view the larger weight)
    worst = sim <= sim.amin(1, keepdim=True)
    return torch.where(worst, worst_weight, (1 - worst_weight) / (N - 1)).to(sim.dtype)
