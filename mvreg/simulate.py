"""Simulated X-rays with realistic degradations, for evaluation at known poses (and ``python -m mvreg.simulate``).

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

``python -m mvreg.simulate --out DIR`` writes simulated views of the built-in phantom (or a checkpoint's CT) at
sampled poses — images (``.npy``, optionally 16-bit PNG), their detector and the true poses — that
``python -m mvreg.register`` reads (docs/registration.md).
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from .io.atomic import write_json_atomic
from .io.files import detector_dict
from .preprocess import gaussian_blur, minmax

__all__ = ["Degradation", "collimation_mask", "degrade", "main", "write_json_atomic"]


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


def _save_npy_atomic(path: Path, array) -> None:
    import os

    import numpy as np

    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}.npy")
    np.save(tmp, array)
    os.replace(tmp, path)


def _save_png16_atomic(path: Path, image: torch.Tensor) -> None:
    """A 16-bit grayscale PNG of ``(H, W)`` scaled to the full range (min → 0, max → 65535)."""
    import os

    import numpy as np

    try:
        from PIL import Image
    except ImportError:
        raise ImportError("writing 16-bit PNGs needs Pillow (pip install pillow)") from None
    x = minmax(image.float()).cpu().numpy()
    arr = np.round(x * 65535).astype(np.uint16)
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}.png")
    Image.fromarray(arr).save(tmp)
    os.replace(tmp, path)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m mvreg.simulate",
        description="Simulate degraded X-rays of a CT at sampled poses (the training distribution), and write "
        "the images, their detector and the true poses for python -m mvreg.register.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument(
        "--checkpoint",
        metavar="PT",
        help="take the CT, detector and pose distribution from a mvreg.train checkpoint (default: the phantom)",
    )
    p.add_argument("--size", type=int, default=64, help="detector pixels per side (without --checkpoint)")
    p.add_argument(
        "--phantom-shape", type=int, default=64, help="phantom voxels per side (without --checkpoint)"
    )
    p.add_argument("--views", type=int, default=2, help="views of one sample (its twists as in training)")
    p.add_argument("--seed", type=int, default=0, help="pose and noise seed")
    p.add_argument(
        "--photons", type=float, default=Degradation.photons, help="photons per pixel (0: no noise)"
    )
    p.add_argument(
        "--blur", type=float, default=Degradation.blur_sigma, help="detector blur sigma, px (0: none)"
    )
    p.add_argument("--clean", action="store_true", help="no degradation at all")
    p.add_argument("--png", action="store_true", help="also write 16-bit PNGs")
    p.add_argument("--device", default="cpu")
    return p


def main(argv: list[str] | None = None) -> int:
    from . import config as C
    from .io.checkpoints import load_checkpoint
    from .scene import build_scene_from_config

    args = build_parser().parse_args(argv)
    try:
        from ._cli import parse_device

        device = parse_device(args.device)
        if args.checkpoint:
            cfg = load_checkpoint(args.checkpoint)["config"]
        else:
            cfg = C.preset("cpu")
            cfg.detector.size = args.size
            cfg.data.phantom_shape = (args.phantom_shape,) * 3
            cfg.sampling.views = args.views
            cfg.validate()
        if cfg.sampling.mode == "fixed" and args.views != 2:
            raise ValueError("a fixed-view (PA + LAT) checkpoint simulates exactly 2 views")
        scene = build_scene_from_config(cfg, device)
        deg = (
            Degradation.none()
            if args.clean
            else Degradation(photons=args.photons or None, blur_sigma=args.blur or None)
        )
        from .sampling import sample_twists

        gen = torch.Generator().manual_seed(args.seed)
        eps = sample_twists(1, args.views, cfg.sampling.distribution(), generator=gen, dtype=torch.float64)
        T = scene.poses(eps.to(device))[0]
        mu = scene.contrast.base if scene.intensity == "mu" else None
        import warp_drr

        mu = warp_drr.hu_to_mu(scene.hu) if mu is None else mu
        scene.drr.set_volume(mu.float(), check=False)
        with torch.no_grad():
            L = scene.drr(T.float())
        images = degrade(L, deg, generator=gen)
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        files = []
        for i in range(args.views):
            f = out / f"view{i}.npy"
            _save_npy_atomic(f, images[i, 0].cpu().numpy())
            files.append(f.name)
            if args.png:
                _save_png16_atomic(out / f"view{i}.png", images[i, 0])
        write_json_atomic(out / "detector.json", detector_dict(scene.detector))
        write_json_atomic(
            out / "truth.json",
            {
                "format": "mvreg-poses-v1",
                "ct": scene.source,
                "images": files,
                "T_world_from_cam": T.cpu().tolist(),
                "twists": eps[0].tolist(),
                "degradation": asdict(deg),
                # what the X-rays integrate, so that mvreg.register renders matching DRRs by itself
                "physics": {
                    "intensity": "mu",
                    "bone_multiplier": 1.0,
                    "mu_water_per_mm": warp_drr.MU_WATER_70KEV,
                    "method": scene.drr.method,
                },
            },
        )
    except (FileNotFoundError, ValueError, ImportError) as exc:
        print(f"mvreg.simulate: error: {exc}", file=sys.stderr)
        return 2
    print(f"mvreg.simulate: wrote {args.views} views of {scene.source} to {out} (truth.json, detector.json)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
