"""``DRR``: an ``nn.Module`` holding a CT and a detector that renders batches of poses in one launch."""

import torch
from torch import nn

from . import _checks
from ._autograd import ImagePlan, LabelRenderFunction, RenderFunction
from .camera import Detector, camera_points
from .functional import affine_inverse, check_method

__all__ = ["DRR"]


def _same(a, b) -> bool:
    """Tags match: tensors by identity (their version is a separate tag entry), everything else by value."""
    if isinstance(a, torch.Tensor) or isinstance(b, torch.Tensor):
        return a is b
    return type(a) is type(b) and a == b


def _batched(T):
    """``(T (B, 4, 4), True)`` for one unbatched ``(4, 4)`` pose (as ``(1, 4, 4)``), else ``(T, False)``."""
    if isinstance(T, torch.Tensor) and T.shape == (4, 4):
        return T[None], True
    return T, False


class DRR(nn.Module):
    """Digitally reconstructed radiographs of one volume seen by one detector.

    Args:
        volume: ``(X, Y, Z)`` attenuation (float16/32/64; any units, e.g. mm⁻¹ from ``hu_to_mu``).
        affine: ``(4, 4)`` voxel -> world matrix, mm (see docs/conventions.md for the voxel-centre rule).
        detector: the ``Detector`` (pixels, spacing, sdd, principal point).
        method: ``"siddon"`` (exact) or ``"trilinear"``; ``"trilinear_texture"``: trilinear by the GPU's
            texture filter (approximate; see ``warp_drr.project``).
        samples_per_voxel: trilinear sampling density along each ray (samples per voxel of index-space path),
            finite, in ``(0, 1024]``.
        check: validate each call's poses (finite, proper rigid) — one host synchronisation per call on CUDA.
            The volume and affine are validated here; the volume again only after an in-place edit (once per
            tensor version, see ``set_volume``).
        labels: optional ``(X, Y, Z)`` integer label volume (uint8/int16/int32/int64 or bool, labels >= 0) in the
            volume's voxel grid and on its device: renders one channel per structure (see ``channels``).
        channels: the labels to render, in output-channel order; default every label present in ``labels``,
            background 0 included, ascending — so the channels add up to the unlabelled render. At most 256.

    ``forward(T_world_from_cam)`` renders ``(B, 1, H, W)`` line integrals (volume units × mm) of
    ``(B, 4, 4)`` poses (one ``(4, 4)`` pose: one ``(1, H, W)`` image), or with ``labels`` ``(B, C, H, W)``:
    channel ``i`` is the render of ``volume * (labels == channels[i])`` (siddon; trilinear: the trilinear
    interpolant of that masked volume), all channels in one traversal per pixel and differentiable like the
    single-channel render. Labels not in ``channels`` are not rendered.

    State: ``affine`` and ``volume`` are buffers (in ``state_dict``); the inverse affine and the intrinsics are
    derived from ``affine`` and ``detector`` where used and recomputed whenever either changes, so
    ``load_state_dict`` (a volume of another shape included), ``set_volume``, in-place edits and a new
    ``detector`` always render the current geometry. Module casts (``.half()``, ``.to(torch.float16)``) change
    the volume's storage dtype only; the affine stays float64. Gradients: see ``warp_drr.project``.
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
        labels: torch.Tensor | None = None,
        channels=None,
    ):
        super().__init__()
        if not isinstance(detector, Detector):
            raise TypeError(f"detector must be a warp_drr.Detector, got {type(detector).__name__}")
        self.detector = detector
        self.method = check_method(method)
        self.samples_per_voxel = _checks.check_samples_per_voxel(samples_per_voxel)
        self.check = check
        affine = _checks.check_affine(affine)
        self.register_buffer("affine", affine)
        self.register_buffer("volume", torch.empty(0))
        # Geometry derived from `affine` and `detector`, each entry tagged with the source it was derived from:
        # a tag mismatch (new affine tensor, in-place change, new detector, other device) recomputes it, so no
        # path (load_state_dict, set_volume, module.to, attribute assignment) can render a stale geometry.
        self._derived: dict = {}
        self.set_volume(volume)
        self.channels: tuple[int, ...] | None = None
        if labels is not None:
            labels = _checks.check_labels(labels, self.volume)
            chosen = _checks.check_channels(channels, _checks.present_labels(labels))
            self.channels = tuple(chosen)
            # The voxel -> output channel map is all the kernels need (a buffer: follows .to() and state_dict).
            self.register_buffer("channel_of_voxel", _checks.channel_map(labels, chosen))
        elif channels is not None:
            raise ValueError("channels needs labels: pass the label volume as labels=...")
        self.to(volume.device)  # the module lives where its volume was given

    def set_volume(self, volume: torch.Tensor, *, check: bool = True) -> None:
        """Replace the volume ``(X, Y, Z)`` (same frame: the affine stays), e.g. with a new contrast or shape.

        Shape, dtype, addressability and emptiness are always checked; ``check=True`` also scans for NaN/Inf,
        which costs one host synchronisation on CUDA — pass ``False`` for volumes computed from an already
        validated one.
        """
        volume = _checks.check_volume(volume)
        _checks.check_sample_count(self.samples_per_voxel, tuple(volume.shape))
        if check:
            _checks.check_volume_values(volume)
        device = self.volume.device if self.volume.numel() else volume.device
        self.volume = volume.to(device)
        # Validated here, or vouched for by the caller (check=False): forward re-scans only after an edit.
        _checks.mark_values_checked(self.volume)

    def _apply(self, fn, recurse=True):
        # Module casts (.half(), .to(torch.float16), .float()) change the volume's storage dtype only: the
        # affine stays float64 (millimetre geometry in float16 would keep 11 bits). Device moves apply to both.
        affine = self.affine
        super()._apply(fn, recurse)
        if self.affine.dtype != torch.float64:
            self._buffers["affine"] = affine.to(device=self.affine.device, dtype=torch.float64)
        return self

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        # A volume of another shape replaces ours (as set_volume would) instead of failing torch's size check.
        incoming = state_dict.get(prefix + "volume")
        if isinstance(incoming, torch.Tensor) and incoming.shape != self.volume.shape:
            _checks.check_volume(incoming, "state_dict volume")
            _checks.check_sample_count(self.samples_per_voxel, tuple(incoming.shape))
            self.volume = torch.empty(incoming.shape, dtype=self.volume.dtype, device=self.volume.device)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def _derive(self, name: str, tag: tuple, make):
        """The cached tensor ``name`` if it was derived from ``tag``, else ``make()`` (cached under ``tag``)."""
        hit = self._derived.get(name)
        if hit is not None and len(hit[0]) == len(tag) and all(map(_same, hit[0], tag)):
            return hit[1]
        value = make()
        self._derived[name] = (tag, value)
        return value

    def _index_from_world(self, dtype: torch.dtype) -> torch.Tensor:
        """``inverse(affine)`` ``(4, 4)`` in ``dtype`` on the affine's device, recomputed whenever the affine changes
        (new tensor or in-place write); computed on the device without a host synchronisation."""
        a = self.affine
        return self._derive(
            f"index_from_world/{dtype}",
            (a, a._version),
            lambda: affine_inverse(a).to(dtype).contiguous(),
        )

    @property
    def K(self) -> torch.Tensor:
        """``(3, 3)`` float64 intrinsics of ``detector`` (pixels), on the volume's device."""
        det, device = self.detector, self.volume.device
        return self._derive("K", (det, device), lambda: det.K.to(device))

    def _check_pose(self, T: torch.Tensor, name: str = "T_world_from_cam") -> None:
        if not isinstance(T, torch.Tensor):
            kind = type(T).__name__
            raise TypeError(f"{name} must be a torch.Tensor of shape (B, 4, 4) or (4, 4), got {kind}")
        if T.ndim != 3 or T.shape[-2:] != (4, 4):
            raise ValueError(f"{name} must have shape (B, 4, 4) or (4, 4) (one pose), got {tuple(T.shape)}")
        if T.shape[0] == 0:
            raise ValueError(f"{name} holds no poses (batch of 0)")
        if T.dtype not in _checks.FLOAT_DTYPES:
            raise TypeError(f"{name} must be float32 or float64, got {T.dtype}")
        if T.device != self.volume.device:
            raise ValueError(f"{name} is on {T.device} but the DRR's volume is on {self.volume.device}")
        if self.volume.dtype not in _checks.VOLUME_DTYPES:
            raise TypeError(
                f"the DRR's volume is {self.volume.dtype} (after a module cast?): volumes are stored as "
                f"{', '.join(str(d).replace('torch.', '') for d in _checks.VOLUME_DTYPES)}"
            )
        if self.volume.dtype.itemsize > T.dtype.itemsize:
            raise TypeError(f"{name} is {T.dtype} but the volume is {self.volume.dtype}: pass float64 poses")
        if self.check:
            problem = _checks.rigid_problem(T, name)
            if problem:
                raise ValueError(problem)
            # A volume edited in place since set_volume is scanned once per edit (free when unchanged).
            _checks.check_volume_values(self.volume)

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
        the rays ``forward`` traces (it makes them in the kernel instead). One ``(4, 4)`` pose (with ``K``
        ``(3, 3)``): sources ``(1, 1, 3)`` and targets ``(H, W, 3)``."""
        T, single = _batched(T_world_from_cam)
        if single and K is not None:
            K = K[None]
        R, origin = T[:, :3, :3], T[:, :3, 3]
        det = self.detector
        pixels = camera_points(self._intrinsics(T.dtype, K), det.height, det.width, det.sdd)  # (1|B, H*W, 3)
        targets = pixels @ R.transpose(-1, -2) + origin[:, None, :]
        sources, targets = origin[:, None, None, :], targets.reshape(T.shape[0], det.height, det.width, 3)
        return (sources[0], targets[0]) if single else (sources, targets)

    def _intrinsics(self, dtype: torch.dtype, K: torch.Tensor | None) -> torch.Tensor:
        """``[fx, fy, cx, cy]`` rows, ``(1, 4)`` for the detector or ``(B, 4)`` from per-pose ``K``."""
        if K is None:
            det, device = self.detector, self.volume.device
            return self._derive(
                f"intrinsics/{dtype}",
                (det, device),
                lambda: torch.tensor([[det.fx, det.fy, det.cx, det.cy]], dtype=dtype, device=device),
            )
        K = K.detach().to(dtype)
        return torch.stack([K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2]], dim=1)

    def forward(self, T_world_from_cam: torch.Tensor, K: torch.Tensor | None = None) -> torch.Tensor:
        """Render ``(B, 1, H, W)`` DRRs (``(B, C, H, W)`` with labels) for poses ``T_world_from_cam``
        ``(B, 4, 4)`` (mm), in one launch; one unbatched ``(4, 4)`` pose renders one unbatched ``(1, H, W)``
        (``(C, H, W)``) image.

        ``K`` ``(B, 3, 3)`` (``(3, 3)`` with an unbatched pose): optional per-pose intrinsics (pixels); the
        detector plane stays at ``z = sdd``. Differentiable w.r.t. the poses and the volume (not ``K``). Rays
        are made in the kernel: a render allocates its image and nothing else.
        """
        T, single = _batched(T_world_from_cam)
        if single:
            if K is not None and isinstance(K, torch.Tensor) and K.shape == (3, 3):
                K = K[None]
            return self.forward(T, K)[0]
        self._check_pose(T)
        dtype = T.dtype
        if K is not None:
            self._check_K(K, T.shape[0])
        intrinsics = self._intrinsics(dtype, K)
        det = self.detector
        plan = ImagePlan(det.height, det.width, det.sdd, self.method, self.samples_per_voxel)
        if self.channels is not None:
            chan_of = self.channel_of_voxel
            if chan_of.shape != self.volume.shape:
                raise ValueError(
                    f"the DRR's labels have shape {tuple(chan_of.shape)} but its volume now has shape "
                    f"{tuple(self.volume.shape)}: build a new DRR with labels in the new grid"
                )
            C = len(self.channels)
            flat = LabelRenderFunction.apply(
                self.volume, self._index_from_world(dtype), T.contiguous(), intrinsics, chan_of, C, plan
            )
            return flat.view(T.shape[0], C, det.height, det.width)
        flat = RenderFunction.apply(
            self.volume, self._index_from_world(dtype), T.contiguous(), intrinsics, plan, torch.is_grad_enabled()
        )
        return flat.view(T.shape[0], 1, det.height, det.width)

    def project_points(
        self, T_world_from_cam: torch.Tensor, points: torch.Tensor, K: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Pixel coordinates ``(B, N, 2)`` as ``(u, v)`` = (column, row) of world points ``(N, 3)`` or
        ``(B, N, 3)``; one unbatched ``(4, 4)`` pose (``K`` ``(3, 3)``) and points ``(N, 3)`` give ``(N, 2)``.

        Consistent with ``forward``: a point on the ray of pixel ``(row, col)`` maps to ``(col, row)``, with
        ``(0, 0)`` the centre of the top-left pixel. Points at or behind the source (camera z <= 0) have no
        image; their coordinates are meaningless.
        """
        T_world_from_cam, single = _batched(T_world_from_cam)
        if single:
            if K is not None and isinstance(K, torch.Tensor) and K.shape == (3, 3):
                K = K[None]
            uv = self.project_points(T_world_from_cam, points, K)
            return uv[0] if isinstance(points, torch.Tensor) and points.ndim == 2 else uv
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
