"""``Detector``: a pinhole X-ray camera (source at the origin, detector plane at z = sdd), and its rays."""

from dataclasses import dataclass

import torch

__all__ = ["Detector"]


def _positive(value, name: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be a number, got {type(value).__name__}") from exc
    if not v > 0 or v == float("inf"):
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return v


@dataclass(frozen=True)
class Detector:
    """A flat-panel X-ray detector seen from a point source (see docs/conventions.md).

    Camera frame: source at the origin, ``+x`` along increasing columns, ``+y`` along increasing rows, ``+z``
    toward the detector, which lies in the plane ``z = sdd``. Pixel ``(row, col)`` is centred at camera point
    ``((col - cx) * col_spacing, (row - cy) * row_spacing, sdd)``.

    Attributes:
        height, width: detector size in pixels (rows, columns).
        sdd: source-to-detector distance, mm.
        row_spacing, col_spacing: pixel pitch along rows (y) and columns (x), mm.
        cx, cy: principal point in pixels (column, row); ``None`` means the centre ``((W-1)/2, (H-1)/2)``.
    """

    height: int
    width: int
    sdd: float
    row_spacing: float
    col_spacing: float
    cx: float | None = None
    cy: float | None = None

    def __post_init__(self):
        for name in ("height", "width"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v <= 0:
                raise ValueError(f"detector {name} must be a positive integer number of pixels, got {v!r}")
        object.__setattr__(self, "sdd", _positive(self.sdd, "sdd"))
        object.__setattr__(self, "row_spacing", _positive(self.row_spacing, "row_spacing"))
        object.__setattr__(self, "col_spacing", _positive(self.col_spacing, "col_spacing"))
        cx = (self.width - 1) / 2.0 if self.cx is None else float(self.cx)
        cy = (self.height - 1) / 2.0 if self.cy is None else float(self.cy)
        if not (torch.isfinite(torch.tensor([cx, cy])).all()):
            raise ValueError(f"principal point must be finite, got ({cx}, {cy})")
        object.__setattr__(self, "cx", cx)
        object.__setattr__(self, "cy", cy)

    @property
    def fx(self) -> float:
        """Focal length along columns, pixels."""
        return self.sdd / self.col_spacing

    @property
    def fy(self) -> float:
        """Focal length along rows, pixels."""
        return self.sdd / self.row_spacing

    @property
    def K(self) -> torch.Tensor:
        """(3, 3) float64 intrinsic matrix: ``[u, v, 1] ∝ K [x, y, z]`` with ``(u, v)`` = (column, row) pixels."""
        return torch.tensor(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=torch.float64
        )

    @classmethod
    def from_K(cls, K, height: int, width: int, *, sdd: float) -> "Detector":
        """Build a detector from a (3, 3) intrinsic matrix (pixels) and the source-to-detector distance (mm).

        The pixel spacings follow from ``fx = sdd / col_spacing`` and ``fy = sdd / row_spacing``.
        """
        K = torch.as_tensor(K, dtype=torch.float64)
        if K.shape != (3, 3):
            raise ValueError(f"K must be (3, 3), got shape {tuple(K.shape)}")
        if not torch.isfinite(K).all():
            raise ValueError("K contains NaN or Inf")
        if K[0, 1].abs() > 1e-9 * K[0, 0].abs() or K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
            raise ValueError(f"K must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (no skew), got {K.tolist()}")
        fx, fy = float(K[0, 0]), float(K[1, 1])
        if fx <= 0 or fy <= 0:
            raise ValueError(
                f"K's focal lengths must be positive, got fx={fx}, fy={fy}: a negative focal length describes a "
                "mirrored camera frame (as DeepFluoro stores it); convert it first (see docs/conventions.md)"
            )
        sdd = _positive(sdd, "sdd")
        return cls(height, width, sdd, sdd / fy, sdd / fx, float(K[0, 2]), float(K[1, 2]))

    @classmethod
    def from_fov(cls, size: int, fov: float, sdd: float) -> "Detector":
        """A square ``size × size`` detector spanning ``fov`` mm on each side at the detector plane."""
        spacing = _positive(fov, "fov") / size
        return cls(size, size, sdd, spacing, spacing)

    def pixel_points(self, device=None, dtype=torch.float32) -> torch.Tensor:
        """(H, W, 3) camera-frame points (mm) of the pixel centres on the detector plane."""
        intrinsics = torch.tensor([[self.fx, self.fy, self.cx, self.cy]], dtype=dtype, device=device)
        return camera_points(intrinsics, self.height, self.width, self.sdd)[0].reshape(self.height, self.width, 3)


def camera_points(intrinsics: torch.Tensor, height: int, width: int, sdd: float) -> torch.Tensor:
    """(K, H*W, 3) camera-frame pixel centres (mm) at ``z = sdd`` for intrinsics rows ``[fx, fy, cx, cy]``
    ``(K, 4)`` (pixels), in their dtype and device; the formula the render kernels use."""
    rows = torch.arange(height, device=intrinsics.device, dtype=intrinsics.dtype)
    cols = torch.arange(width, device=intrinsics.device, dtype=intrinsics.dtype)
    fx, fy, cx, cy = (intrinsics[:, i, None, None] for i in range(4))
    x = (cols[None, None, :] - cx) * sdd / fx
    y = (rows[None, :, None] - cy) * sdd / fy
    x, y = torch.broadcast_tensors(x, y)
    return torch.stack([x, y, torch.full_like(x, sdd)], dim=-1).reshape(intrinsics.shape[0], -1, 3)
