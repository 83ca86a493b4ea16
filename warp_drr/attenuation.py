"""Named conversions from Hounsfield units to what a DRR integrates. Nothing converts implicitly."""

import torch

__all__ = ["MU_WATER_70KEV", "hu_to_mu", "hu_to_diffdrr_density", "beer_lambert"]

#: Linear attenuation of water at a 70 keV effective energy, mm⁻¹ (0.193 cm²/g × 1 g/cm³, NIST XCOM).
MU_WATER_70KEV = 0.0193


def hu_to_mu(hu: torch.Tensor, mu_water: float = MU_WATER_70KEV) -> torch.Tensor:
    """Linear attenuation ``μ = μ_water · (1 + HU / 1000)`` in mm⁻¹, clamped at 0 (air and below).

    Args:
        hu: CT values in Hounsfield units, any shape.
        mu_water: attenuation of water in mm⁻¹ at the effective energy of the beam.
    Returns:
        Tensor of ``hu``'s shape (float), mm⁻¹. A DRR of it is the dimensionless optical depth ``∫ μ dl``.
    """
    hu = hu.to(torch.promote_types(hu.dtype, torch.float32))
    return (mu_water * (1.0 + hu / 1000.0)).clamp_min(0.0)


def hu_to_diffdrr_density(hu: torch.Tensor, bone_attenuation_multiplier: float = 1.0) -> torch.Tensor:
    """DiffDRR 0.6.1's bone-weighted density in [0, 1], for parity with DiffDRR/DiffPose renders.

    HU ≤ −800 (air) is set to the smallest soft-tissue value, −800 < HU ≤ 350 is kept, HU > 350 (bone) is
    multiplied by ``bone_attenuation_multiplier``; the result is min-max normalised over the volume.
    Unitless: a DRR of it is in mm.
    """
    v = hu.to(torch.promote_types(hu.dtype, torch.float32))
    air = v <= -800
    bone = v > 350
    soft = ~air & ~bone
    density = v.clone()
    if soft.any():
        density[air] = v[soft].min()
    density[bone] = v[bone] * bone_attenuation_multiplier
    density = density - density.min()
    top = density.max()
    if top <= 0:
        raise ValueError("hu_to_diffdrr_density: the volume is constant, min-max normalisation is undefined")
    return density / top


def beer_lambert(line_integral: torch.Tensor, i0: float = 1.0) -> torch.Tensor:
    """Transmitted intensity ``I0 · exp(−∫μ dl)`` from an optical-depth DRR (``hu_to_mu`` volumes)."""
    return i0 * torch.exp(-line_integral)
