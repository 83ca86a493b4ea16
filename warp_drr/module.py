"""``DRR``: an ``nn.Module`` holding a CT and a detector that renders batches of poses in one launch."""

import torch
from torch import nn

from . import _checks
from ._autograd import ImagePlan, RenderFunction
from .camera import Detector, camera_points
from .functional import METHODS, world_to_index

__all__ = ["DRR"]


class DRR(nn.Module):
    """Digitally reconstructed radiographs of one volume seen by one detector.

    Args:
        volume: ``(X, Y, Z)`` attenuation (float16/32/64; any units, e.g. mm⁻¹ from ``hu_to_mu``).
        affine: ``(4, 4)`` voxel -> world matrix, mm (see docs/conventions.md for the voxel-centre rule).
        detector: the ``Detector`` (pixels, spacing, sdd, principal point).
        method: ``"siddon"`` (exact) or ``"trilinear"``.
        samples_per_voxel: trilinear sampling density along each ray (samples per voxel of index-space path).
        check: validate each call's poses (finite, proper rigid) — one host synchronisation per call on CUDA.
            The volume and affine are validated once, here.

    ``forward(T_world_from_cam)`` renders ``(B, 1, H, W)`` line integrals (volume units × mm).
    """

    def __init__(
        self,
        volume: torch.Tensor,
        affine,
        detector: Detector,
        *,
        method: str = "siddon",
        samples_per_voxel: float = 2.0,
        check: bool = True,
    ):
        super().__init__()
        if not isinstance(detector, Detector):
            raise TypeError(f"detector must be a warp_drr.Detector, got {type(detector).__name__}")
        if method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {method!r}")
        if not samples_per_voxel > 0:
            raise ValueError(f"samples_per_voxel must be positive, got {samples_per_voxel!r}")
        self.detector = detector
        self.method = method
        self.samples_per_voxel = float(samples_per_voxel)
        self.check = check
        affine = _checks.check_affine(affine)
        self.register_buffer("affine", affine)
        self.register_buffer("volume", torch.empty(0))
        self.set_volume(volume)
        inv = world_to_index(affine, torch.device("cpu"), torch.float64)
        # One copy per ray dtype so forward() never converts (no per-call allocation or transfer).
        self.register_buffer("_index_from_world64", inv, persistent=False)
        self.register_buffer("_index_from_world32", inv.float(), persistent=False)
        self.register_buffer("K", detector.K, persistent=False)
        intrinsics = torch.tensor([[detector.fx, detector.fy, detector.cx, detector.cy]], dtype=torch.float64)
        self.register_buffer("_intrinsics64", intrinsics, persistent=False)
        self.register_buffer("_intrinsics32", intrinsics.float(), persistent=False)
        self.to(volume.device)  # the module lives where its volume was given

    def set_volume(self, volume: torch.Tensor, *, check: bool = True) -> None:
        """Replace the volume ``(X, Y, Z)`` (same frame: the affine stays), e.g. with a new contrast.

        Shape, dtype and emptiness are always checked; ``check=True`` also scans for NaN/Inf, which costs one
        host synchronisation on CUDA — pass ``False`` for volumes computed from an already validated one.
        """
        volume = _checks.check_volume(volume)
        if check:
            _checks.raise_if_nonfinite({"volume": volume})
        device = self.volume.device if self.volume.numel() else volume.device
        self.volume = volume.to(device)

    def _index_from_world(self, dtype: torch.dtype) -> torch.Tensor:
        m = self._index_from_world64 if dtype == torch.float64 else self._index_from_world32
        return m if m.dtype == dtype else m.to(dtype)  # after module.to(dtype) the cached copies changed type

    def _check_pose(self, T: torch.Tensor, name: str = "T_world_from_cam") -> None:
        if not isinstance(T, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor of shape (B, 4, 4), got {type(T).__name__}")
        if T.ndim != 3 or T.shape[-2:] != (4, 4):
            raise ValueError(f"{name} must have shape (B, 4, 4), got {tuple(T.shape)}")
        if T.shape[0] == 0:
            raise ValueError(f"{name} holds no poses (batch of 0)")
        if T.dtype not in _checks.FLOAT_DTYPES:
            raise TypeError(f"{name} must be float32 or float64, got {T.dtype}")
        if T.device != self.volume.device:
            raise ValueError(f"{name} is on {T.device} but the DRR's volume is on {self.volume.device}")
        if self.volume.dtype.itemsize > T.dtype.itemsize:
            raise TypeError(f"{name} is {T.dtype} but the volume is {self.volume.dtype}: pass float64 poses")
        if self.check:
            problem = _checks.rigid_problem(T, name)
            if problem:
                raise ValueError(problem)

    def _check_K(self, K: torch.Tensor, batch: int) -> None:
        if not isinstance(K, torch.Tensor) or K.shape != (batch, 3, 3):
            shape = tuple(K.shape) if isinstance(K, torch.Tensor) else type(K).__name__
            raise ValueError(f"K must be a ({batch}, 3, 3) tensor of per-pose intrinsics, got {shape}")
        if K.device != self.volume.device:
            raise ValueError(f"K is on {K.device} but the DRR's volume is on {self.volume.device}")
        if self.check:
            _checks.raise_if_nonfinite({"K": K})
            if (K[:, 0, 0] <= 0).any() or (K[:, 1, 1] <= 0).any():
                raise ValueError("K's focal lengths must be positive (see docs/conventions.md)")
            if (K[:, 0, 1] != 0).any() or (K[:, 1, 0] != 0).any() or (K[:, 2] != K.new_tensor([0, 0, 1])).any():
                raise ValueError("K must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] per pose (no skew)")

    def rays(self, T_world_from_cam: torch.Tensor, K: torch.Tensor | None = None):
        """World-frame sources ``(B, 1, 1, 3)`` and pixel targets ``(B, H, W, 3)`` (mm) for a batch of poses:
        the rays ``forward`` traces (it makes them in the kernel instead)."""
        T = T_world_from_cam
        R, origin = T[:, :3, :3], T[:, :3, 3]
        det = self.detector
        pixels = camera_points(self._intrinsics(T.dtype, K), det.height, det.width, det.sdd)  # (1|B, H*W, 3)
        targets = pixels @ R.transpose(-1, -2) + origin[:, None, :]
        return origin[:, None, None, :], targets.reshape(T.shape[0], det.height, det.width, 3)

    def _intrinsics(self, dtype: torch.dtype, K: torch.Tensor | None) -> torch.Tensor:
        """``[fx, fy, cx, cy]`` rows, ``(1, 4)`` for the detector or ``(B, 4)`` from per-pose ``K``."""
        if K is None:
            intrinsics = self._intrinsics64 if dtype == torch.float64 else self._intrinsics32
            return intrinsics if intrinsics.dtype == dtype else intrinsics.to(dtype)
        K = K.detach().to(dtype)
        return torch.stack([K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2]], dim=1)

    def forward(self, T_world_from_cam: torch.Tensor, K: torch.Tensor | None = None) -> torch.Tensor:
        """Render ``(B, 1, H, W)`` DRRs for poses ``T_world_from_cam`` ``(B, 4, 4)`` (mm), in one launch.

        ``K`` ``(B, 3, 3)``: optional per-pose intrinsics (pixels); the detector plane stays at ``z = sdd``.
        Differentiable w.r.t. the poses and the volume (not ``K``). Rays are made in the kernel: a render
        allocates its image and nothing else.
        """
        T = T_world_from_cam
        self._check_pose(T)
        dtype = T.dtype
        if K is not None:
            self._check_K(K, T.shape[0])
        intrinsics = self._intrinsics(dtype, K)
        det = self.detector
        plan = ImagePlan(det.height, det.width, det.sdd, self.method, self.samples_per_voxel)
        flat = RenderFunction.apply(
            self.volume, self._index_from_world(dtype), T.contiguous(), intrinsics, plan
        )
        return flat.view(T.shape[0], 1, det.height, det.width)

    def project_points(
        self, T_world_from_cam: torch.Tensor, points: torch.Tensor, K: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Pixel coordinates ``(B, N, 2)`` as ``(u, v)`` = (column, row) of world points ``(N, 3)`` or ``(B, N, 3)``.

        Consistent with ``forward``: a point on the ray of pixel ``(row, col)`` maps to ``(col, row)``, with
        ``(0, 0)`` the centre of the top-left pixel. Points at or behind the source (camera z <= 0) have no
        image; their coordinates are meaningless.
        """
        self._check_pose(T_world_from_cam)
        points = _checks.check_points(points, "points")
        if points.ndim not in (2, 3):
            raise ValueError(f"points must be (N, 3) or (B, N, 3), got {tuple(points.shape)}")
        T = T_world_from_cam
        R, origin = T[:, :3, :3], T[:, :3, 3]
        p = points.to(T.dtype)
        if p.ndim == 2:
            p = p[None]
        cam = (p - origin[:, None, :]) @ R  # R^T (p - o), row-vector form
        Kb = self.K.to(T.dtype)[None].expand(T.shape[0], 3, 3) if K is None else K.to(T.dtype)
        uvw = cam @ Kb.transpose(-1, -2)
        return uvw[..., :2] / uvw[..., 2:3]
