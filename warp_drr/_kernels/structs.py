"""The kernels' argument bundles, one ``@wp.struct`` per dtype: what a volume, a camera and a set of segments are to a
kernel, so that a kernel's signature says what it reads.

- ``Volume`` (compute dtype ``scalar``, storage dtype ``storage``): the voxels as a flat storage array read at
  ``i*strides[0] + j*strides[1] + k*strides[2]`` (the tensor's own element strides: a permuted or sliced volume
  needs no copy), the grid ``shape`` ``(X, Y, Z)``, and ``index_from_world`` ``(4, 4)``, the inverse of the
  voxel -> world affine (``q = index_from_world p + 1/2`` is the shifted index space of geometry.py).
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


@functools.lru_cache(maxsize=None)
def make_volume(scalar, storage):
    @wp.struct
    class Volume:
        data: wp.array(dtype=storage)
        shape: wp.vec3i
        strides: wp.vec3i
        index_from_world: wp.array2d(dtype=scalar)

    return Volume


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
