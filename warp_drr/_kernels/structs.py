"""The kernels' argument bundles, one ``@wp.struct`` per dtype: what a volume, a camera and a set of segments are to a
kernel, so that a kernel's signature says what it reads.

- ``Volume`` (compute dtype ``scalar``, storage dtype ``storage``, layout ``"array"`` or ``"texture"``): the
  voxels, the grid ``shape`` ``(X, Y, Z)``, and ``index_from_world`` ``(4, 4)``, the inverse of the voxel ->
  world affine (``q = index_from_world p + 1/2`` is the shifted index space of geometry.py). ``"array"``: the
  voxels as a flat storage array read at ``i*strides[0] + j*strides[1] + k*strides[2]`` (the tensor's own
  element strides: a permuted or sliced volume needs no copy). ``"texture"``: a copy in a ``wp.Texture3D``
  (a CUDA array, block-linear in memory: rays in any direction stay in cache), read texel by texel with
  nearest filtering (``voxel`` below returns exactly the stored value) or, for ``"texture_linear"``, with the
  hardware's trilinear filter (8-bit weights: approximate, see trilinear.py). Every traversal reads voxels
  through ``make_voxel_reader``'s ``voxel(volume, offset, i, j, k)``, so one traversal serves each layout.
- ``Camera`` (``scalar``): poses ``T_world_from_cam`` ``(B, 4, 4)``, intrinsics ``[fx, fy, cx, cy]`` ``(1 | B, 4)``
  (one row shared by every pose, or one per pose), the image ``height`` x ``width`` and the source-to-detector
  distance ``sdd``: pixel ``(row, col)`` of pose ``b`` is the segment from ``T[b, :3, 3]`` to
  ``T[b] ((col - cx) sdd / fx, (row - cy) sdd / fy, sdd)``.
- ``Segments`` (``scalar``): source and target rows ``(M, 3)`` with their broadcast rules: ray ``n`` runs from
  ``src[(n // src_rep) % src_count]`` to ``tgt[(n // tgt_rep) % tgt_count]`` (see functional._broadcast_plan).

Structs are made once per dtype (cached): every function and kernel of one dtype must name the same struct type.
Arrays inside are Warp array descriptors (pointer, shape, strides), so an instance holds no tensor; the host side
(_autograd) caches instances by the layouts they describe, which keeps repeat launches cheap.
"""

import functools

import warp as wp


LAYOUTS = ("array", "texture", "texture_linear")


@functools.lru_cache(maxsize=None)
def make_volume(scalar, storage, layout: str = "array"):
    if layout == "array":

        @wp.struct
        class Volume:
            data: wp.array(dtype=storage)
            shape: wp.vec3i
            strides: wp.vec3i
            index_from_world: wp.array2d(dtype=scalar)

        return Volume
    if layout not in LAYOUTS:
        raise ValueError(f"unknown volume layout {layout!r}; layouts: {', '.join(LAYOUTS)}")

    @wp.struct
    class TextureVolume:
        tex: wp.Texture3D  # width = Z, height = Y, depth = X: texel (k, j, i) is voxel (i, j, k)
        data: wp.array(dtype=storage)  # the array as well: "texture_linear" reads exact corners from it
        shape: wp.vec3i
        strides: wp.vec3i
        index_from_world: wp.array2d(dtype=scalar)

    return TextureVolume


@functools.lru_cache(maxsize=None)
def make_voxel_reader(scalar, storage, layout: str = "array") -> dict:
    """``voxel(volume, offset, i, j, k) -> scalar``: voxel (i, j, k), whose storage offset is ``offset`` (the
    array layout reads by offset, a texture by index); and ``sample(volume, c) -> scalar``, the trilinear
    interpolant at unshifted index coordinates ``c`` (voxel centres at integers) clamped to the border voxels,
    by the texture's hardware filter (``"texture_linear"`` only; the other layouts interpolate in code)."""
    Volume = make_volume(scalar, storage, layout)
    vec3 = wp.types.vector(length=3, dtype=scalar)
    half = wp.float32(0.5)
    if layout != "texture":  # the array, and "texture_linear"'s exact corners (its texture filters samples)

        @wp.func
        def voxel(volume: Volume, offset: int, i: int, j: int, k: int):
            return scalar(volume.data[offset])

    if layout == "array":

        @wp.func
        def sample(volume: Volume, c: vec3):
            return scalar(0.0)  # not used: the array layout interpolates its corners in code

        return {"voxel": voxel, "sample": sample}

    if layout == "texture":

        @wp.func
        def voxel(volume: Volume, offset: int, i: int, j: int, k: int):
            # unnormalized coordinates: texel n spans [n, n + 1), so its centre n + 1/2 reads it exactly
            p = wp.vec3f(wp.float32(k) + half, wp.float32(j) + half, wp.float32(i) + half)
            return scalar(wp.texture_sample(volume.tex, p, dtype=float))

    @wp.func
    def sample(volume: Volume, c: vec3):
        p = wp.vec3f(wp.float32(c[2]) + half, wp.float32(c[1]) + half, wp.float32(c[0]) + half)
        return scalar(wp.texture_sample(volume.tex, p, dtype=float))

    return {"voxel": voxel, "sample": sample}


@functools.lru_cache(maxsize=None)
def make_camera(scalar):
    @wp.struct
    class Camera:
        poses: wp.array3d(dtype=scalar)
        intrinsics: wp.array2d(dtype=scalar)
        height: int
        width: int
        sdd: scalar

    return Camera


@functools.lru_cache(maxsize=None)
def make_segments(scalar):
    @wp.struct
    class Segments:
        src: wp.array2d(dtype=scalar)
        src_rep: int
        src_count: int
        tgt: wp.array2d(dtype=scalar)
        tgt_rep: int
        tgt_count: int

    return Segments
