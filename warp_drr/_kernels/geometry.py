"""Ray set-up shared by every kernel: broadcast loads, world -> voxel mapping, ray/box clipping.

Index space inside the kernels is *shifted*: ``q = inverse(affine) @ p + 0.5``, so voxel ``i`` fills ``[i, i + 1)``
and the volume is the box ``[0, X) x [0, Y) x [0, Z)``. The parametrisation ``p(a) = s + a (t - s)`` is the same in
world and index space (the map is affine), so crossing parameters computed in index space are exact in world
space too; only the length ``|t - s|`` must be measured in world mm.
"""

import warp as wp

from .structs import make_segments


def make_geometry(scalar):
    """Return the ``@wp.func`` helpers for one compute dtype (``wp.float32`` or ``wp.float64``)."""
    vec3 = wp.types.vector(3, dtype=scalar)
    Segments = make_segments(scalar)
    # Components of the direction smaller than this (in voxels over the whole segment) are treated as parallel
    # to the voxel planes: their crossing parameters would overflow and they cross no plane inside the segment.
    tiny = scalar(1.0e-12) if scalar == wp.float64 else scalar(1.0e-7)

    @wp.func
    def load_point(points: wp.array2d(dtype=scalar), ray: int, rep: int, count: int):
        # Broadcast rule: ray n reads row (n // rep) % count (see functional._broadcast_plan).
        row = (ray // rep) % count
        return vec3(points[row, 0], points[row, 1], points[row, 2])

    @wp.func
    def source_of(rays: Segments, ray: int):
        return load_point(rays.src, ray, rays.src_rep, rays.src_count)

    @wp.func
    def target_of(rays: Segments, ray: int):
        return load_point(rays.tgt, ray, rays.tgt_rep, rays.tgt_count)

    @wp.func
    def to_index(inv_affine: wp.array2d(dtype=scalar), p: vec3):
        half = scalar(0.5)
        return vec3(
            inv_affine[0, 0] * p[0] + inv_affine[0, 1] * p[1] + inv_affine[0, 2] * p[2] + inv_affine[0, 3] + half,
            inv_affine[1, 0] * p[0] + inv_affine[1, 1] * p[1] + inv_affine[1, 2] * p[2] + inv_affine[1, 3] + half,
            inv_affine[2, 0] * p[0] + inv_affine[2, 1] * p[1] + inv_affine[2, 2] * p[2] + inv_affine[2, 3] + half,
        )

    @wp.func
    def index_direction(inv_affine: wp.array2d(dtype=scalar), v: vec3):
        """A world direction (no translation) in index space: M v."""
        return vec3(
            inv_affine[0, 0] * v[0] + inv_affine[0, 1] * v[1] + inv_affine[0, 2] * v[2],
            inv_affine[1, 0] * v[0] + inv_affine[1, 1] * v[1] + inv_affine[1, 2] * v[2],
            inv_affine[2, 0] * v[0] + inv_affine[2, 1] * v[1] + inv_affine[2, 2] * v[2],
        )

    @wp.func
    def index_grad_to_world(inv_affine: wp.array2d(dtype=scalar), g: vec3):
        # q = M p + c  =>  dI/dp = M^T dI/dq
        return vec3(
            inv_affine[0, 0] * g[0] + inv_affine[1, 0] * g[1] + inv_affine[2, 0] * g[2],
            inv_affine[0, 1] * g[0] + inv_affine[1, 1] * g[1] + inv_affine[2, 1] * g[2],
            inv_affine[0, 2] * g[0] + inv_affine[1, 2] * g[1] + inv_affine[2, 2] * g[2],
        )

    @wp.func
    def ray_for_thread(
        tid: int,
        grid_h: int,
        grid_w: int,
        fast_axis: int,
        inv_affine: wp.array2d(dtype=scalar),
        rays: Segments,
    ):
        """Map a thread to a ray so that consecutive threads walk neighbouring rays through neighbouring memory.

        Rays form groups of ``grid_h x grid_w`` pixels (an image). Within a group, threads run along whichever
        image axis (columns or rows) is better aligned with the volume's fastest-varying memory axis: adjacent
        lanes then read adjacent addresses (coalesced on CUDA, cache-line reuse on CPU). The choice is made from
        the group's own corner pixels, so it follows each pose without a host round trip. ``fast_axis < 0``
        keeps the plain row-major order.
        """
        per_group = grid_h * grid_w
        group = tid // per_group
        local = tid - group * per_group
        base = group * per_group
        ray = tid
        if grid_h > 1 and grid_w > 1 and fast_axis >= 0:
            t00 = to_index(inv_affine, target_of(rays, base))
            t01 = to_index(inv_affine, target_of(rays, base + grid_w - 1))
            t10 = to_index(inv_affine, target_of(rays, base + (grid_h - 1) * grid_w))
            along_cols = t01 - t00
            along_rows = t10 - t00
            col_align = wp.abs(along_cols[fast_axis]) / (wp.length(along_cols) + tiny)
            row_align = wp.abs(along_rows[fast_axis]) / (wp.length(along_rows) + tiny)
            if row_align > col_align:
                row = local % grid_h
                col = local // grid_h
                ray = base + row * grid_w + col
        return ray

    @wp.func
    def clip_to_box(s: vec3, d: vec3, size: vec3):
        """Clip the segment s + a d, a in [0, 1], to the box [0, size).

        Returns (a_enter, a_exit, enter_axis, exit_axis); an axis of -1 means the parameter is the segment's own
        end (0 or 1) and does not move with the box. a_enter >= a_exit means the segment misses the box.
        """
        a_enter = scalar(0.0)
        a_exit = scalar(1.0)
        enter_axis = int(-1)
        exit_axis = int(-1)
        for axis in range(3):
            if wp.abs(d[axis]) < tiny:
                # Parallel to this axis' planes: inside the slab [0, size) or missed entirely.
                if s[axis] < scalar(0.0) or s[axis] >= size[axis]:
                    a_exit = scalar(-1.0)
            else:
                a0 = (scalar(0.0) - s[axis]) / d[axis]
                a1 = (size[axis] - s[axis]) / d[axis]
                lo = wp.min(a0, a1)
                hi = wp.max(a0, a1)
                if lo > a_enter:
                    a_enter = lo
                    enter_axis = axis
                if hi < a_exit:
                    a_exit = hi
                    exit_axis = axis
        return a_enter, a_exit, enter_axis, exit_axis

    @wp.func
    def plane_param_grads(axis: int, a: scalar, d: vec3):
        """d(a)/ds and d(a)/dt for a = (plane - s[axis]) / d[axis], d = t - s (index space)."""
        gs = vec3(scalar(0.0), scalar(0.0), scalar(0.0))
        gt = vec3(scalar(0.0), scalar(0.0), scalar(0.0))
        if axis >= 0:
            gs[axis] = (a - scalar(1.0)) / d[axis]
            gt[axis] = -a / d[axis]
        return gs, gt

    return {
        "vec3": vec3,
        "tiny": tiny,
        "source_of": source_of,
        "target_of": target_of,
        "to_index": to_index,
        "ray_for_thread": ray_for_thread,
        "index_grad_to_world": index_grad_to_world,
        "index_direction": index_direction,
        "clip_to_box": clip_to_box,
        "plane_param_grads": plane_param_grads,
    }
