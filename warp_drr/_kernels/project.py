"""Kernels of ``project``: line integrals along arbitrary segments (``Segments`` rows with their broadcast
rules), the backward, the forward that also stores each ray's Jacobian, and the rays' locality keys (see
rays.py).
"""

import warp as wp


def make_project_kernels(seg: dict, geo: dict, Volume, Segments, scalar) -> dict:
    """``project_forward``, ``project_backward``, ``project_forward_jacobian`` and ``project_keys`` for one
    dtype; ``seg`` from segments.make_segment_funcs, ``geo`` from geometry.make_geometry(scalar)."""
    vec3 = geo["vec3"]
    tiny = geo["tiny"]
    source_of = geo["source_of"]
    target_of = geo["target_of"]
    to_index = geo["to_index"]
    ray_for_thread = geo["ray_for_thread"]
    segment_value = seg["segment_value"]
    segment_grads = seg["segment_grads"]
    segment_value_jacobian = seg["segment_value_jacobian"]
    store3 = seg["store3"]

    @wp.func
    def thread_ray(
        tid: int,
        grid_h: int,
        grid_w: int,
        fast_axis: int,
        volume: Volume,
        rays: Segments,
        order: wp.array(dtype=int),
    ):
        """The ray of a thread: ``order[tid]`` when a locality order is given (non-empty), else the image-grid
        lane mapping of geometry.ray_for_thread."""
        if order.shape[0] > 0:
            return order[tid]
        return ray_for_thread(tid, grid_h, grid_w, fast_axis, volume.index_from_world, rays)

    @wp.kernel(enable_backward=False, module="unique")
    def project_forward(
        volume: Volume,
        rays: Segments,
        samples_per_voxel: scalar,
        dummy_grad: wp.array3d(dtype=scalar),
        out: wp.array(dtype=scalar),
        grid_h: int,
        grid_w: int,
        fast_axis: int,
        order: wp.array(dtype=int),
        ray_offset: int,
    ):
        ray = thread_ray(wp.tid() + ray_offset, grid_h, grid_w, fast_axis, volume, rays, order)
        s_w = source_of(rays, ray)
        t_w = target_of(rays, ray)
        out[ray] = segment_value(volume, s_w, t_w, samples_per_voxel, dummy_grad, 0, 0, 0, 0)

    @wp.kernel(enable_backward=False, module="unique")
    def project_backward(
        volume: Volume,
        rays: Segments,
        samples_per_voxel: scalar,
        grad_out: wp.array(dtype=scalar),
        want_rays: int,
        want_vol: int,
        grad_src: wp.array2d(dtype=scalar),
        grad_tgt: wp.array2d(dtype=scalar),
        grad_vol: wp.array3d(dtype=scalar),
        grid_h: int,
        grid_w: int,
        fast_axis: int,
        order: wp.array(dtype=int),
        ray_offset: int,
    ):
        ray = thread_ray(wp.tid() + ray_offset, grid_h, grid_w, fast_axis, volume, rays, order)
        s_w = source_of(rays, ray)
        t_w = target_of(rays, ray)
        ds_w, dt_w = segment_grads(volume, s_w, t_w, samples_per_voxel, grad_out[ray], grad_vol, want_vol, 0, 0, 0, 0)
        if want_rays != 0:
            store3(grad_src, ray, ds_w)
            store3(grad_tgt, ray, dt_w)

    @wp.kernel(enable_backward=False, module="unique")
    def project_forward_jacobian(
        volume: Volume,
        rays: Segments,
        samples_per_voxel: scalar,
        dummy_grad: wp.array3d(dtype=scalar),
        out: wp.array(dtype=scalar),
        jac: wp.array2d(dtype=scalar),
        grid_h: int,
        grid_w: int,
        fast_axis: int,
        order: wp.array(dtype=int),
        ray_offset: int,
    ):
        """out[ray] = I and jac[ray] = (dI/ds_w, dI/dt_w) (6 values): the backward is then g * jac per ray."""
        ray = thread_ray(wp.tid() + ray_offset, grid_h, grid_w, fast_axis, volume, rays, order)
        s_w = source_of(rays, ray)
        t_w = target_of(rays, ray)
        value, ds_w, dt_w = segment_value_jacobian(volume, s_w, t_w, samples_per_voxel, dummy_grad)
        out[ray] = value
        for i in range(3):
            jac[ray, i] = ds_w[i]
            jac[ray, 3 + i] = dt_w[i]

    @wp.kernel(enable_backward=False, module="unique")
    def project_keys(
        volume: Volume,
        rays: Segments,
        by_stride: wp.vec3i,
        keys: wp.array(dtype=wp.int64),
        ray_offset: int,
    ):
        """Locality key of each ray (see _autograd.locality_order): dominant axis, then the voxel of the ray's
        point closest to the volume centre on the two other axes, ``by_stride`` = axes from major to minor."""
        ray = wp.tid() + ray_offset
        inv_affine = volume.index_from_world
        shape = volume.shape
        s = to_index(inv_affine, source_of(rays, ray))
        d = to_index(inv_affine, target_of(rays, ray)) - s
        half = scalar(0.5)
        centre = vec3(scalar(shape[0]) * half, scalar(shape[1]) * half, scalar(shape[2]) * half)
        a = wp.clamp(wp.dot(centre - s, d) / wp.max(wp.dot(d, d), tiny), scalar(0.0), scalar(1.0))
        p = s + a * d
        dominant = int(0)
        if wp.abs(d[1]) > wp.abs(d[dominant]):
            dominant = 1
        if wp.abs(d[2]) > wp.abs(d[dominant]):
            dominant = 2
        key = wp.int64(dominant)
        for i in range(3):
            ax = by_stride[i]
            cell = int(0)
            if ax != dominant:
                cell = wp.clamp(int(wp.floor(p[ax])), 0, shape[ax] - 1)
            key = key * wp.int64(shape[ax]) + wp.int64(cell)
        keys[ray] = key

    return {
        "project_forward": project_forward,
        "project_backward": project_backward,
        "project_forward_jacobian": project_forward_jacobian,
        "project_keys": project_keys,
    }
