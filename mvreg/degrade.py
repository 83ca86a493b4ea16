"""The X-ray degradations of simulated views, for evaluation at known poses (``python -m mvreg.simulate``,
``python -m mvreg.evaluate``).

A simulated X-ray starts from the line integral ``L = ∫μ dl`` of a μ volume (mm⁻¹, ``warp_drr.hu_to_mu``:
physical attenuation, unlike the bone-weighted density the registration renders) and goes through the chain a
real image goes through (:class:`Degradation`, every step optional)::

    I = exp(−L)                                  Beer–Lambert, I0 = 1
    I ← I · t  outside the open field            collimation: shutters cut a random margin per side
    I ← Poisson(N0 · I) / N0                     quantum noise, N0 photons per unattenuated pixel
    I ← G_σ * I                                  detector blur (point-spread function, σ pixels)
    L' = −log(I)                                 the line integral a log-transformed real image gives
    L' ← a · minmax(L')^γ + b                    contrast / gamma change (processing differences)

The result is in the line-integral domain, like a preprocessed real X-ray, and is not normalised further.
NCC is invariant to ``a`` and ``b``, not to ``γ``, the noise, the blur or the collimation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .preprocess import gaussian_blur, minmax

__all__ = ["Degradation", "collimation_mask", "degrade"]


@dataclass
class Degradation:
    """Per-image random degradations of a simulated X-ray (see the module docstring). ``None`` disables a step.

    Attributes:
        photons: mean photon count per unattenuated pixel ``N0`` (Poisson noise).
        blur_sigma: detector blur σ, pixels (of the simulated image).
        gamma: ``(low, high)``: γ is drawn log-uniformly in this range per image.
        contrast: ``(low, high)``: the contrast factor ``a`` is drawn uniformly per image (``b`` = 0.1 · U(−1, 1)).
        collimation: the shutters cover a margin of ``U(0, collimation)`` × the image size on each side.
        collimator_transmission: the fraction of the beam that passes the shutters.
    """

    photons: float | None = 2.0e4
    blur_sigma: float | None = 0.7
    gamma: tuple[float, float] | None = (0.8, 1.25)
    contrast: tuple[float, float] | None = (0.8, 1.2)
    collimation: float | None = 0.06
    collimator_transmission: float = 0.05

    def __post_init__(self):
        if self.photons is not None and not self.photons > 0:
            raise ValueError(f"photons must be positive, got {self.photons}")
        if self.blur_sigma is not None and self.blur_sigma < 0:
            raise ValueError(f"blur_sigma must be >= 0, got {self.blur_sigma}")
        for name in ("gamma", "contrast"):
            r = getattr(self, name)
            if r is not None:
                r = tuple(float(x) for x in r)
                if len(r) != 2 or not (0 < r[0] <= r[1]):
                    raise ValueError(f"{name} must be (low, high) with 0 < low <= high, got {r}")
                setattr(self, name, r)
        if self.collimation is not None and not (0 <= self.collimation < 0.5):
            raise ValueError(f"collimation must be in [0, 0.5), got {self.collimation}")
        if not (0 < self.collimator_transmission <= 1):
            raise ValueError(f"collimator_transmission must be in (0, 1], got {self.collimator_transmission}")

    @classmethod
    def none(cls) -> Degradation:
        """No degradation at all: the output is the clean line integral."""
        return cls(photons=None, blur_sigma=None, gamma=None, contrast=None, collimation=None)


def collimation_mask(shape, margins) -> torch.Tensor:
    """``(H, W)`` bool, True in the open field: ``margins = (top, bottom, left, right)`` pixels are shut."""
    H, W = shape
    top, bottom, left, right = (int(m) for m in margins)
    mask = torch.zeros(H, W, dtype=torch.bool)
    mask[top : H - bottom, left : W - right] = True
    return mask


def degrade(
    line_integral: torch.Tensor, degradation: Degradation, *, generator: torch.Generator | None = None
) -> torch.Tensor:
    """Simulate X-rays from optical-depth DRRs.

    Args:
        line_integral: ``(M, 1, H, W)`` ``∫μ dl`` (unitless, a DRR of a μ volume in mm⁻¹).
        degradation: the :class:`Degradation`.
        generator: a CPU ``torch.Generator`` for reproducible draws (the images may live on any device).

    Returns:
        ``(M, 1, H, W)`` float32 images in the line-integral domain.
    """
    if line_integral.ndim != 4 or line_integral.shape[1] != 1:
        raise ValueError(f"line_integral must be (M, 1, H, W), got {tuple(line_integral.shape)}")
    d = degradation
    device = line_integral.device
    M, _, H, W = line_integral.shape
    L = line_integral.float()
    if d.photons is None and d.blur_sigma is None and d.collimation is None:
        out = L.clone()
    else:
        intensity = torch.exp(-L)
        if d.collimation:
            u = torch.rand(M, 4, generator=generator, dtype=torch.float64) * d.collimation
            open_field = torch.stack(
                [
                    collimation_mask((H, W), (u[m, 0] * H, u[m, 1] * H, u[m, 2] * W, u[m, 3] * W))
                    for m in range(M)
                ]
            )[:, None].to(device)
            intensity = torch.where(open_field, intensity, intensity * d.collimator_transmission)
        if d.photons is not None:
            rate = (intensity * d.photons).cpu()
            counts = torch.poisson(rate, generator=generator).to(device)
            # A pixel that caught no photon would have an infinite line integral: count it as half a photon.
            intensity = counts.clamp_min(0.5) / d.photons
        if d.blur_sigma:
            intensity = gaussian_blur(intensity, d.blur_sigma)
        out = -torch.log(intensity)
    if d.gamma is not None or d.contrast is not None:
        out = minmax(out)
        if d.gamma is not None:
            lo, hi = math.log(d.gamma[0]), math.log(d.gamma[1])
            g = torch.exp(lo + (hi - lo) * torch.rand(M, generator=generator, dtype=torch.float64))
            out = out.clamp_min(0) ** g.float().to(device).view(M, 1, 1, 1)
        if d.contrast is not None:
            a = d.contrast[0] + (d.contrast[1] - d.contrast[0]) * torch.rand(M, generator=generator)
            b = 0.1 * (2 * torch.rand(M, generator=generator) - 1)
            out = a.to(device).view(M, 1, 1, 1) * out + b.to(device).view(M, 1, 1, 1)
    return out.float()
