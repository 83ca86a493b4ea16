"""Optional figures like the paper's: DRR edges over the X-ray (Fig. 1) and landmarks under the true and
estimated poses (Fig. 5). matplotlib is not a dependency: it is imported only when a figure is drawn, and a
missing matplotlib raises ``ImportError`` naming it (the CLIs then skip the figures with that message).

The array helpers (:func:`edge_map`, :func:`edge_overlay`) need only torch and numpy.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

__all__ = [
    "CYAN",
    "ORANGE",
    "edge_map",
    "edge_overlay",
    "overlay_sheet",
    "registration_figures",
    "require_matplotlib",
]

#: The paper's colours: true pose cyan, estimated pose orange, their overlap light aquamarine.
CYAN = (0.0, 1.0, 1.0)
ORANGE = (1.0, 0.6, 0.0)
AQUAMARINE = (0.5, 0.9, 0.75)


def require_matplotlib():
    """``matplotlib.pyplot`` with the non-interactive Agg backend, or an ``ImportError`` naming the package."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise ImportError(
            "figures need matplotlib, which is not installed (pip install matplotlib)"
        ) from None
    return plt


def edge_map(image: torch.Tensor, quantile: float = 0.9) -> np.ndarray:
    """Edges of an ``(H, W)`` image: Sobel gradient magnitude above its ``quantile`` → ``(H, W)`` bool array."""
    x = torch.as_tensor(image, dtype=torch.float32)[None, None]
    kx = torch.tensor([[-1.0, 0.0, 1.0], [-2.0, 0.0, 2.0], [-1.0, 0.0, 1.0]])
    gx = F.conv2d(F.pad(x, (1, 1, 1, 1), mode="replicate"), kx.view(1, 1, 3, 3))
    gy = F.conv2d(F.pad(x, (1, 1, 1, 1), mode="replicate"), kx.t().reshape(1, 1, 3, 3))
    mag = torch.sqrt(gx * gx + gy * gy)[0, 0]
    if float(mag.max()) == 0.0:
        return np.zeros(tuple(mag.shape), dtype=bool)
    return (mag > torch.quantile(mag.flatten(), quantile)).numpy()


def edge_overlay(
    xray: torch.Tensor, drr_est: torch.Tensor, drr_true: torch.Tensor | None = None
) -> np.ndarray:
    """An ``(H, W, 3)`` float RGB image in [0, 1]: the X-ray in grey, the DRR edges at the estimated pose in
    orange and (if given) at the true pose in cyan, their overlap in light aquamarine (the paper's Fig. 1)."""
    x = torch.as_tensor(xray, dtype=torch.float32)
    x = (x - x.min()) / (x.max() - x.min()).clamp_min(1e-12)
    rgb = np.repeat(x.numpy()[..., None], 3, axis=2) * 0.8
    est = edge_map(drr_est)
    rgb[est] = ORANGE
    if drr_true is not None:
        true = edge_map(drr_true)
        rgb[true & ~est] = CYAN
        rgb[true & est] = AQUAMARINE
    return rgb


def _save_atomic(fig, path: Path) -> None:
    tmp = path.with_name(f".{path.stem}.tmp{os.getpid()}{path.suffix}")
    fig.savefig(tmp, dpi=120, bbox_inches="tight")
    os.replace(tmp, path)


def registration_figures(out_dir, scene, detector, images, result, truth=None, names=None, volume=None):
    """Write one PNG per view of group 0 of a :class:`mvreg.register.RegistrationResult`: the X-ray with DRR
    edges (estimated orange, true cyan), and the landmarks projected under the true (cyan) and estimated
    (orange) poses. ``images``: ``(N, H, W)`` the registered X-rays; ``truth``: ``(N, 4, 4)`` or ``None``.

    Returns:
        the written paths. Raises ``ImportError`` without matplotlib.
    """
    import warp_drr

    plt = require_matplotlib()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    volume = scene.contrast(2.5) if volume is None else volume
    drr = warp_drr.DRR(volume, scene.affine, detector, check=False)
    T_est = result.T_world_from_cam[0].to(volume.device).float()
    N = T_est.shape[0]
    names = names or [f"view{i}" for i in range(N)]
    with torch.no_grad():
        est = drr(T_est)[:, 0].cpu()
        true = drr(truth.to(volume.device).float())[:, 0].cpu() if truth is not None else None
        pts = scene.points.to(volume.device).float()
        uv_est = drr.project_points(T_est, pts).cpu()
        uv_true = (
            drr.project_points(truth.to(volume.device).float(), pts).cpu() if truth is not None else None
        )
    paths = []
    for i in range(N):
        fig, axes = plt.subplots(1, 2, figsize=(9, 4.6))
        axes[0].imshow(edge_overlay(images[i].cpu(), est[i], None if true is None else true[i]))
        axes[0].set_title(
            f"{names[i]}: DRR edges (estimated orange" + (", true cyan)" if true is not None else ")")
        )
        axes[1].imshow(images[i].cpu().numpy(), cmap="gray")
        if uv_true is not None:
            axes[1].scatter(
                uv_true[i, :, 0], uv_true[i, :, 1], s=28, facecolors="none", edgecolors=[CYAN], label="true"
            )
        axes[1].scatter(uv_est[i, :, 0], uv_est[i, :, 1], s=10, c=[ORANGE], label="estimated")
        axes[1].set_xlim(-0.5, detector.width - 0.5)
        axes[1].set_ylim(detector.height - 0.5, -0.5)
        axes[1].legend(loc="lower right", fontsize=7)
        axes[1].set_title("landmarks")
        for ax in axes:
            ax.set_axis_off()
        path = out / f"{names[i].replace('/', '_').rsplit('.', 1)[0]}.png"
        _save_atomic(fig, path)
        plt.close(fig)
        paths.append(path)
    return paths


def overlay_sheet(path, panels, columns: int) -> Path:
    """One PNG of edge overlays (the paper's Fig. 1 style), ``columns`` per row: ``panels`` a list of
    ``(title, xray (H, W), drr_est (H, W), drr_true (H, W))``. Raises ``ImportError`` without matplotlib."""
    plt = require_matplotlib()
    path = Path(path)
    rows = max(1, -(-len(panels) // columns))
    fig, axes = plt.subplots(rows, columns, figsize=(3.2 * columns, 3.4 * rows), squeeze=False)
    for k, ax in enumerate(axes.flat):
        ax.set_axis_off()
        if k < len(panels):
            title, xray, est, true = panels[k]
            ax.imshow(edge_overlay(xray, est, true))
            ax.set_title(title, fontsize=7)
    _save_atomic(fig, path)
    plt.close(fig)
    return path
