"""Input validation shared by the public API. Every failure names the argument and the problem.

Metadata checks (type, shape, dtype, device) are free. Value checks (finiteness, rigidity, invertibility) read
data, which on CUDA costs one host synchronisation; callers gather them and run them only when ``check=True``.
"""

import math
import numbers
import threading
import weakref

import torch

FLOAT_DTYPES = (torch.float32, torch.float64)
def _warp_has_bfloat16() -> bool:
    import warp as wp  # noqa: PLC0415  (the renderer imports warp anyway; kept local to this one question)

    return hasattr(wp, "bfloat16")


# Volume storage: float16 / bfloat16 halve the bytes a traversal reads (values are widened to the rays' dtype,
# and sums are kept in it); bfloat16 where the installed warp-lang has it.
VOLUME_DTYPES = (torch.float16, torch.float32, torch.float64) + ((torch.bfloat16,) if _warp_has_bfloat16() else ())

# The kernels address voxels with 32-bit element offsets (Warp array indices are 32-bit).
MAX_VOXEL_INDEX = 2**31 - 1
# Trilinear sampling density cap: 1024 samples per voxel is already ~1000x finer than the interpolant varies.
MAX_SAMPLES_PER_VOXEL = 1024.0


def as_tensor(x, name: str, *, device=None, dtype=None) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        t = x
    else:
        try:
            t = torch.as_tensor(x)
        except Exception as exc:  # numpy arrays, nested lists...
            raise TypeError(f"{name} must be a torch.Tensor or array-like, got {type(x).__name__}") from exc
    if dtype is not None or device is not None:
        t = t.to(device=device if device is not None else t.device, dtype=dtype if dtype is not None else t.dtype)
    return t


def check_volume(volume, name: str = "volume") -> torch.Tensor:
    if not isinstance(volume, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor of shape (X, Y, Z), got {type(volume).__name__}")
    if volume.ndim != 3:
        raise ValueError(f"{name} must have shape (X, Y, Z), got shape {tuple(volume.shape)}")
    if volume.numel() == 0:
        raise ValueError(f"{name} is empty: shape {tuple(volume.shape)}")
    if volume.dtype not in VOLUME_DTYPES:
        names = ", ".join(str(d).replace("torch.", "") for d in VOLUME_DTYPES)
        raise TypeError(f"{name} must be one of {names}, got {volume.dtype}")
    problem = addressing_problem(tuple(volume.shape), tuple(volume.stride()), name)
    if problem:
        raise ValueError(problem)
    return volume


def addressing_problem(shape: tuple, strides: tuple, name: str = "volume") -> str | None:
    """Why a volume of this shape and these element strides cannot be addressed by the kernels, or None.

    Reads of the volume use 32-bit offsets ``i*sx + j*sy + k*sz`` into its storage, and its gradient is a
    contiguous tensor of ``X*Y*Z`` voxels indexed the same way: both must stay below 2**31.
    """
    numel = math.prod(shape)
    span = 1 + sum((n - 1) * st for n, st in zip(shape, strides))
    if numel > MAX_VOXEL_INDEX or span > MAX_VOXEL_INDEX:
        return (
            f"{name} of shape {shape} and strides {strides} has {numel} voxels over {span} storage elements: "
            f"the kernels address voxels with 32-bit offsets (at most {MAX_VOXEL_INDEX}); crop or downsample it, "
            "or render it in parts (line integrals add along a ray)"
        )
    return None


def check_samples_per_voxel(value, name: str = "samples_per_voxel") -> float:
    """A finite, positive trilinear sampling density (samples per voxel of index-space path), at most
    ``MAX_SAMPLES_PER_VOXEL``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a number, got {type(value).__name__}")
    v = float(value)
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be a finite positive number, got {value!r}")
    if v > MAX_SAMPLES_PER_VOXEL:
        raise ValueError(
            f"{name}={v:g} exceeds {MAX_SAMPLES_PER_VOXEL:g}: each sample reads 8 voxels, so a ray across a "
            f"512-voxel volume would take {v * 512:.3g} samples ({v * 512 * 8:.3g} voxel reads) per pixel; the "
            "trilinear integral converges long before that (method='siddon' is exact)"
        )
    return v


def check_sample_count(samples_per_voxel: float, shape: tuple) -> None:
    """The longest ray (the volume's index-space diagonal) must keep its sample count a 32-bit integer."""
    diagonal = math.sqrt(sum(float(n) ** 2 for n in shape))
    if samples_per_voxel * diagonal > MAX_VOXEL_INDEX:
        raise ValueError(
            f"samples_per_voxel={samples_per_voxel:g} on a volume of shape {tuple(shape)} gives up to "
            f"{samples_per_voxel * diagonal:.3g} samples per ray, more than a 32-bit count holds"
        )


def check_points(points, name: str) -> torch.Tensor:
    if not isinstance(points, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor of shape (..., 3) in mm, got {type(points).__name__}")
    if points.ndim == 0 or points.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (..., 3) (x, y, z in mm), got shape {tuple(points.shape)}")
    if points.dtype not in FLOAT_DTYPES:
        raise TypeError(f"{name} must be float32 or float64, got {points.dtype}")
    return points


def check_affine_shape(affine: torch.Tensor, name: str = "affine") -> torch.Tensor:
    if affine.shape != (4, 4):
        raise ValueError(f"{name} must be a (4, 4) voxel -> world matrix, got shape {tuple(affine.shape)}")
    if not affine.dtype.is_floating_point:
        affine = affine.to(torch.float64)
    return affine


def affine_problem(affine: torch.Tensor) -> str | None:
    """Why a (4, 4) voxel -> world affine is unusable, or None. Reads values (syncs if on CUDA)."""
    a = affine.detach().to("cpu", torch.float64)
    if not torch.isfinite(a).all():
        return "affine contains NaN or Inf"
    if not torch.allclose(a[3], torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64)):
        return f"affine's last row must be [0, 0, 0, 1], got {a[3].tolist()}"
    svals = torch.linalg.svdvals(a[:3, :3])
    if svals.min() <= 1e-9 * max(float(svals.max()), 1e-300):
        return f"affine is singular (singular values {svals.tolist()})"
    return None


def check_affine(affine) -> torch.Tensor:
    """Validate a voxel -> world affine completely and return it as a float64 CPU tensor."""
    a = check_affine_shape(as_tensor(affine, "affine"))
    problem = affine_problem(a)
    if problem:
        raise ValueError(problem)
    return a.detach().to("cpu", torch.float64)


def nonfinite_names(named: dict[str, torch.Tensor]) -> list[str]:
    """Names of the tensors holding NaN or Inf, with one host synchronisation for all of them."""
    if not named:
        return []
    flags = torch.stack([~torch.isfinite(t.detach()).all() for t in named.values()])
    bad = flags.cpu().tolist()
    return [name for name, b in zip(named, bad) if b]


def raise_if_nonfinite(named: dict[str, torch.Tensor]) -> None:
    bad = nonfinite_names(named)
    if bad:
        raise ValueError(f"{', '.join(bad)} contain(s) NaN or Inf")


# Volumes whose values were validated, by the id of the tensor object: (weak reference, version, layout). A tensor
# counts as validated while it is the same object with the same data pointer, layout and version counter (every
# in-place write through torch, on it or on any view of it, bumps the version), so a call on an unchanged volume
# costs a dictionary lookup instead of a pass over the voxels (and, on CUDA, a host synchronisation).
_validated: dict = {}
_validated_lock = threading.Lock()


def _layout(t: torch.Tensor) -> tuple:
    return (t.data_ptr(), tuple(t.shape), tuple(t.stride()), t.dtype, t.device, t._version)


def _forget(key: int):
    def callback(_ref):
        with _validated_lock:
            _validated.pop(key, None)

    return callback


def mark_values_checked(t: torch.Tensor) -> None:
    """Record ``t`` (as it is now) as holding only finite values: validated, or derived from validated data."""
    key = id(t)
    with _validated_lock:
        _validated[key] = (weakref.ref(t, _forget(key)), _layout(t))


def values_checked(t: torch.Tensor) -> bool:
    entry = _validated.get(id(t))
    return entry is not None and entry[0]() is t and entry[1] == _layout(t)


def check_volume_values(volume: torch.Tensor, name: str = "volume") -> None:
    """Raise if ``volume`` holds NaN or Inf; free when this tensor, unchanged, passed before. Values changed
    behind torch's back (through ``.data``, or a NumPy array sharing the memory) are not seen: call
    ``raise_if_nonfinite`` directly after such edits."""
    if values_checked(volume):
        return
    raise_if_nonfinite({name: volume})
    mark_values_checked(volume)


def rigid_problem(T: torch.Tensor, name: str, tol: float = 1e-4) -> str | None:
    """Why a batch of (B, 4, 4) matrices is not proper rigid, or None. Reads values (one sync on CUDA)."""
    T = T.detach()
    R = T[..., :3, :3].to(torch.float64)
    eye = torch.eye(3, dtype=torch.float64, device=T.device)
    orth_err = (R.transpose(-1, -2) @ R - eye).abs().amax(dim=(-1, -2))
    det = torch.linalg.det(R)
    bottom = T[..., 3, :].to(torch.float64)
    bottom_err = (bottom - torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64, device=T.device)).abs().amax(-1)
    finite = torch.isfinite(T).flatten(1).all(dim=1) if T.ndim == 3 else torch.isfinite(T).all().reshape(1)
    stats = torch.stack([(~finite).any().double(), orth_err.max(), det.min(), bottom_err.max()]).cpu().tolist()
    nonfinite, orth, det_min, bot = stats
    if nonfinite:
        return f"{name} contains NaN or Inf"
    if bot > tol:
        return f"{name}'s last row must be [0, 0, 0, 1] (error {bot:.3g})"
    if orth > tol:
        return f"{name} is not rigid: its rotation part is not orthonormal (max |RᵀR - I| = {orth:.3g})"
    if det_min < 0:
        return f"{name} is a reflection (det R = {det_min:.3g}), not a proper rotation"
    return None


# Each channel is a full image per pose: a cap keeps an accidental per-voxel "label map" (e.g. a float volume cast
# to int) from allocating thousands of images.
MAX_CHANNELS = 256


def check_labels(labels, volume: torch.Tensor, name: str = "labels") -> torch.Tensor:
    """An integer label volume matching ``volume`` in shape and device, without negative labels (reads values:
    one host synchronisation on CUDA)."""
    if not isinstance(labels, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor of integer labels, shape (X, Y, Z), got {type(labels).__name__}")
    if labels.dtype.is_floating_point or labels.dtype.is_complex:
        raise TypeError(
            f"{name} must hold integer labels (uint8/int16/int32/int64 or bool), got {labels.dtype}: round a "
            "resampled segmentation with nearest-neighbour interpolation and cast it, e.g. labels.round().long()"
        )
    if labels.shape != volume.shape:
        raise ValueError(f"{name} has shape {tuple(labels.shape)} but the volume has shape {tuple(volume.shape)}: "
                         "the label volume must be in the CT's voxel grid")
    if labels.device != volume.device:
        raise ValueError(f"{name} is on {labels.device} but the volume is on {volume.device}")
    if labels.dtype != torch.bool and labels.numel() and int(labels.min()) < 0:
        raise ValueError(f"{name} holds negative labels (min {int(labels.min())}): labels must be >= 0 (0 = background)")
    if labels.dtype == torch.int64 and labels.numel() and int(labels.max()) > MAX_VOXEL_INDEX:
        raise ValueError(f"{name} holds labels above {MAX_VOXEL_INDEX} (max {int(labels.max())})")
    return labels


def check_channels(channels, present: list[int], name: str = "channels") -> list[int]:
    """The requested labels as a list of distinct ints, each present in the label volume; ``None``: all present."""
    if channels is None:
        channels = list(present)
    elif isinstance(channels, torch.Tensor):
        if channels.dtype.is_floating_point or channels.dtype.is_complex or channels.ndim != 1:
            raise TypeError(f"{name} must be a 1-D sequence of integer labels, got a {channels.dtype} tensor of "
                            f"shape {tuple(channels.shape)}")
        channels = channels.tolist()
    elif isinstance(channels, (str, bytes)) or not hasattr(channels, "__iter__"):
        raise TypeError(f"{name} must be a sequence of integer labels, got {type(channels).__name__}")
    out = []
    for c in channels:
        if isinstance(c, bool) or not isinstance(c, numbers.Integral):
            raise TypeError(f"{name} must hold integer labels, got {c!r} ({type(c).__name__})")
        out.append(int(c))
    if not out:
        raise ValueError(f"{name} is empty: name at least one label to render")
    if len(out) > MAX_CHANNELS:
        raise ValueError(f"{name} asks for {len(out)} channels, more than {MAX_CHANNELS} (each channel is a full image "
                         "per pose): render the structures in groups")
    dupes = sorted({c for c in out if out.count(c) > 1})
    if dupes:
        raise ValueError(f"{name} lists label(s) {dupes} more than once")
    missing = [c for c in out if c not in set(present)]
    if missing:
        shown = present if len(present) <= 20 else present[:20] + ["..."]
        raise ValueError(f"{name} asks for label(s) {missing} absent from the label volume (present: {shown})")
    return out


def present_labels(labels: torch.Tensor) -> list[int]:
    """The distinct labels of a label volume, ascending. uint8 / bool labels are counted (a pass over the
    volume) rather than sorted: on a 512 × 512 × 133 CT that is 0.07 s against 0.66 s on two CPU cores."""
    if labels.dtype in (torch.uint8, torch.bool):
        counts = torch.bincount(labels.reshape(-1).to(torch.uint8), minlength=2)
        return counts.nonzero().flatten().tolist()
    return [int(v) for v in torch.unique(labels).tolist()]


def channel_map(labels: torch.Tensor, channels: list[int]) -> torch.Tensor:
    """``(X, Y, Z)`` int32 contiguous: the output channel of each voxel, -1 for labels not asked for."""
    if len(channels) <= 8:
        # a few channels (bone / rest, a handful of organs): one comparison per channel instead of an int64 copy
        # and a search per voxel (on a 512 × 512 × 133 CT 0.16 s against 2.4 s on two CPU cores)
        out = torch.full(labels.shape, -1, dtype=torch.int32, device=labels.device)
        for k, c in enumerate(channels):
            out.masked_fill_(labels == c, k)
        return out
    wanted = torch.tensor(channels, dtype=torch.int64, device=labels.device)
    ordered, perm = torch.sort(wanted)
    flat = labels.to(torch.int64)
    pos = torch.searchsorted(ordered, flat).clamp(max=len(channels) - 1)
    hit = ordered[pos] == flat
    return torch.where(hit, perm[pos], torch.full_like(pos, -1)).to(torch.int32).contiguous()
