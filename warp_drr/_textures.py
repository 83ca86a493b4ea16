"""Volumes as Warp 3D textures (``wp.Texture3D``): which layout a launch reads its volume from, and the textures,
made once per volume tensor and kept while that tensor lives.

Why: a CUDA texture stores the volume in a CUDA array, whose block-linear layout keeps 3D neighbours close in
memory, so rays crossing the volume in any direction stay in the texture cache (a linear array is cache-friendly
only along its fastest axis). Siddon reads exact texels (nearest filtering, unnormalized coordinates), so the
images are the array path's to rounding; ``"texture_linear"`` also gets the hardware's trilinear filter (approximate:
8-bit weights). The cost: the texture is a copy (the volume's bytes again on the GPU) made at the first texture
read of a tensor, and it holds values, not gradients, so a launch that wants the volume's gradient reads the array.

A texture is looked up by the tensor object (not by its address: memory a freed tensor left is soon reused by
another) and its content version: an in-place edit (``volume.mul_(2)``) makes the next read build a new texture.
It is dropped when the tensor is garbage-collected (the last launch that read it may hold it until that kernel
launches again). Inside a CUDA graph capture no texture can be made (it
allocates and copies), so a capture reads textures made before it, or else the array.
"""

from __future__ import annotations

import threading
import weakref

import torch
import warp as wp

from .settings import Settings

#: volume dtypes a texture can hold (Warp's textures have no bfloat16 or float64 texels)
TEXTURE_DTYPES = (torch.float32, torch.float16)


def textures_available() -> bool:
    """Whether this Warp build has 3D textures (``wp.Texture3D``, sampled in kernels by ``wp.texture_sample``:
    Warp 1.15 and newer)."""
    return hasattr(wp, "Texture3D") and hasattr(wp, "TextureFilterMode")


def choose_layout(tuning: Settings, volume: torch.Tensor, want_vol: bool, *, linear: bool = False) -> str:
    """The layout a launch reads ``volume`` from (structs.LAYOUTS), under ``tuning.volume_reads``.

    ``"auto"`` and ``"array"``: the array (measured on an H200, texel reads made every Siddon and exact
    trilinear forward of a batch of 8 slower, by 4-49 %: docs/warp_drr.md, "Volume reads"); ``"texture"``: a texture
    wherever one can hold the volume (also on the CPU, where Warp samples it in software: slow, for tests).
    ``linear``: the method wants the hardware filter (``trilinear_texture``), which only a texture has: it
    raises when none can be had.
    """
    if not linear and tuning.volume_reads != "texture":
        return "array"  # the default: decided before any check, every render passes here
    reason = _texture_blocker(volume, want_vol)
    if linear:  # the method asks for the texture's filter, whatever volume_reads says
        if reason is not None:
            raise ValueError(f"method 'trilinear_texture' reads the volume through a texture, but {reason}; "
                             "use method 'trilinear' (exact)")
        return "texture_linear"
    return "array" if reason is not None else "texture"


def _texture_blocker(volume: torch.Tensor, want_vol: bool) -> str | None:
    """Why no texture can serve this launch, or None."""
    if want_vol:
        return "the volume's gradient is wanted (textures hold values only)"
    if not textures_available():
        return f"this Warp ({wp.config.version}) has no 3D textures (Warp 1.15 or newer has)"
    if volume.dtype not in TEXTURE_DTYPES:
        return f"textures hold float32 or float16 texels, not {str(volume.dtype).replace('torch.', '')}"
    return _failed.get(_size_key(volume))


class TextureEntry:
    """One volume's texture, and the kernels' structs made around it (one per index <- world matrix)."""

    __slots__ = ("ref", "key", "texture", "structs")

    def __init__(self, ref, key, texture):
        self.ref, self.key, self.texture, self.structs = ref, key, texture, {}


_cache: dict[tuple[int, str], TextureEntry] = {}
_failed: dict[tuple, str] = {}  # volume sizes no texture could be made for (too large, ...), with the reason
_lock = threading.Lock()


def _content_key(volume: torch.Tensor) -> tuple:
    return (volume.data_ptr(), tuple(volume.shape), volume.stride(), volume.dtype, volume.device,
            volume._version)


def _size_key(volume: torch.Tensor) -> tuple:
    return (tuple(volume.shape), volume.dtype, volume.device)


def texture_entry(volume: torch.Tensor, linear: bool = False) -> TextureEntry | None:
    """The texture holding ``volume`` ``(X, Y, Z)`` (``wp.Texture3D`` of width Z, height Y, depth X; nearest
    filtering, or the trilinear filter with ``linear``; clamped at the border; unnormalized coordinates), made
    now if this tensor has none or was edited since; None where none can be made now (inside a CUDA graph
    capture; or the device refused it, and then the reason is kept and volumes of that size read the array)."""
    filt = "linear" if linear else "nearest"
    slot = (id(volume), filt)
    key = _content_key(volume)
    entry = _cache.get(slot)
    if entry is not None and entry.ref() is volume and entry.key == key:
        return entry
    if volume.device.type == "cuda" and torch.cuda.is_current_stream_capturing():
        return None
    try:
        texture = _make_texture(volume, linear)
    except (RuntimeError, ValueError, MemoryError) as error:
        _failed[_size_key(volume)] = f"no texture could be made for a volume of this size ({error})"
        return None

    def forget(_ref, slot=slot):
        with _lock:
            current = _cache.get(slot)
            if current is not None and current.ref() is None:
                del _cache[slot]

    entry = TextureEntry(weakref.ref(volume, forget), key, texture)
    with _lock:
        _cache[slot] = entry
    return entry


def _make_texture(volume: torch.Tensor, linear: bool):
    from ._runtime import ensure_warp, quiet_warp  # noqa: PLC0415  (the runtime imports this module)

    ensure_warp()
    device = volume.device
    source = volume.detach().contiguous()
    if device.type == "cuda":
        # the texture is filled by a copy Warp orders on its own stream: let torch's pending writes land first
        torch.cuda.current_stream(device).synchronize()
    with quiet_warp():
        texture = wp.Texture3D(
            wp.from_torch(source, requires_grad=False),
            filter_mode=wp.TextureFilterMode.LINEAR if linear else wp.TextureFilterMode.CLOSEST,
            address_mode=wp.TextureAddressMode.CLAMP,
            normalized_coords=False,
            device=wp.device_from_torch(device),
        )
    if device.type == "cuda":
        wp.synchronize_device(wp.device_from_torch(device))  # the copy is done before `source` may be freed
    return texture


def cached_textures() -> int:
    """How many textures are held now (for tests: each is dropped with its tensor)."""
    with _lock:
        return sum(1 for e in _cache.values() if e.ref() is not None)
