"""The pose regressor Φ: ResNet18 (torchvision, one input channel, random init) + a two-layer MLP → se(3)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

__all__ = ["NORMS", "PoseRegressor", "normalize_image"]

#: Normalization layers the backbone can use. ``"group"`` (DiffPose's choice) does not depend on the batch,
#: so the per-rank batch size under DDP and the train / eval mode do not change the output.
NORMS = ("group", "batch", "instance", "none")

# DiffPose normalises every image to [0, 1] and then with these constants (its ``Transforms``).
_IMAGE_MEAN, _IMAGE_STD = 0.3080, 0.1494


def normalize_image(image: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """Per-image min-max to [0, 1], then DiffPose's fixed normalisation ``(x − 0.3080) / 0.1494``.

    Args:
        image: ``(B, 1, H, W)`` DRRs or X-rays in any intensity unit.

    Returns:
        ``(B, 1, H, W)`` network input (unitless).
    """
    if image.ndim != 4:
        raise ValueError(f"image must have shape (B, C, H, W), got {tuple(image.shape)}")
    flat = image.flatten(1)
    lo = flat.amin(1).view(-1, 1, 1, 1)
    hi = flat.amax(1).view(-1, 1, 1, 1)
    return ((image - lo) / (hi - lo + eps) - _IMAGE_MEAN) / _IMAGE_STD


def _norm_layer(kind: str, groups: int):
    if kind == "group":

        def make(channels: int) -> nn.Module:
            g = groups
            while channels % g:  # largest divisor of channels not above the requested group count
                g -= 1
            return nn.GroupNorm(g, channels)

        return make
    if kind == "batch":
        return nn.BatchNorm2d
    if kind == "instance":
        return lambda channels: nn.InstanceNorm2d(channels, affine=True)
    if kind == "none":
        return lambda channels: nn.Identity()
    raise ValueError(f"norm must be one of {NORMS}, got {kind!r}")


class PoseRegressor(nn.Module):
    """Φ: image → twist ε̂ (se(3), order (ω rad, v mm)), the perturbation of the reference view.

    ``torchvision.models.resnet18(weights=None)`` (random init, nothing is downloaded) with a one-channel
    first convolution and its classifier replaced by ``Linear(512, hidden) → ReLU → Linear(hidden, 6)``.
    The head's raw output ``z`` is mapped to ``ε̂ = out_bias + out_scale ⊙ z``; with ``out_scale`` = σ and
    ``out_bias`` = μ of the sampling distribution the network predicts standardised coordinates, so rad and
    mm outputs start on the same O(1) footing (without it the mm outputs would need weights ~100× larger).

    Args:
        norm: one of :data:`NORMS`.
        norm_groups: groups of GroupNorm (reduced to a divisor of each layer's channel count).
        hidden: width of the MLP's hidden layer; 0: one ``Linear(512, 6)`` (DiffPose's two linear heads).
        out_scale, out_bias: 6 numbers each (rad, rad, rad, mm, mm, mm); default 1 and 0.

    ``forward(image (B, 1, H, W))`` → ``(B, 6)`` twists; images go through :func:`normalize_image` first.
    """

    def __init__(
        self,
        *,
        norm: str = "group",
        norm_groups: int = 32,
        hidden: int = 256,
        out_scale: Sequence[float] | torch.Tensor | None = None,
        out_bias: Sequence[float] | torch.Tensor | None = None,
    ):
        super().__init__()
        from torchvision.models import resnet18  # lazy: torchvision is heavy to import

        if not isinstance(hidden, int) or hidden < 0:
            raise ValueError(f"hidden must be an integer >= 0, got {hidden!r}")
        if not isinstance(norm_groups, int) or norm_groups < 1:
            raise ValueError(f"norm_groups must be a positive integer, got {norm_groups!r}")
        self.backbone = resnet18(weights=None, norm_layer=_norm_layer(norm, norm_groups))
        self.backbone.conv1 = nn.Conv2d(1, 64, kernel_size=7, stride=2, padding=3, bias=False)
        self.backbone.fc = nn.Identity()
        if hidden == 0:  # DiffPose's heads: linear rotation and translation layers, together Linear(512, 6)
            self.head = nn.Sequential(nn.Linear(512, 6))
        else:
            self.head = nn.Sequential(nn.Linear(512, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, 6))
        scale = torch.ones(6) if out_scale is None else torch.as_tensor(out_scale, dtype=torch.float32)
        bias = torch.zeros(6) if out_bias is None else torch.as_tensor(out_bias, dtype=torch.float32)
        if scale.shape != (6,) or bias.shape != (6,):
            raise ValueError(
                f"out_scale and out_bias must have 6 numbers, got {tuple(scale.shape)}, {tuple(bias.shape)}"
            )
        if not (torch.isfinite(scale).all() and torch.isfinite(bias).all()):
            raise ValueError("out_scale and out_bias must be finite")
        self.register_buffer("out_scale", scale.clone())
        self.register_buffer("out_bias", bias.clone())
        self.norm = norm

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        if image.ndim != 4 or image.shape[1] != 1:
            raise ValueError(f"image must have shape (B, 1, H, W), got {tuple(image.shape)}")
        features = self.backbone(normalize_image(image))
        z = self.head(features).float()  # float32 even under autocast: poses need the precision
        return self.out_bias + self.out_scale * z
