"""Siddon's exact line integral through a piecewise-constant voxel volume, forward and hand-written backward.

For a ray with index-space start ``s`` and direction ``d = t - s`` the traversal visits voxels in order; the ray's
parameter runs through boundaries ``a_0 < a_1 < ... < a_M`` (entry, voxel-plane crossings, exit) and

    S = sum_k V_k (a_{k+1} - a_k),        I = |t_world - s_world| * S.

Backward (Warp's automatic adjoint cannot replay this data-dependent loop, so it is written out): a boundary ``a_b``
between the voxels before and after it contributes ``(V_before - V_after) * d a_b`` to ``dS`` (outside the volume
V = 0); a crossing of the plane ``p`` on axis ``x`` sits at ``a = (p - s_x) / d_x`` so
``da/ds_x = (a - 1) / d_x`` and ``da/dt_x = -a / d_x``. Ends that are the segment's own end points (a = 0 or 1)
do not move. The volume gradient is ``dI/dV_k = |t - s| (a_{k+1} - a_k)``, scattered only when asked for.
"""

import warp as wp

from .geometry import make_geometry


def make_siddon(scalar, storage):
    """Build (forward, backward) kernels for compute dtype ``scalar`` and volume storage dtype ``storage``."""
    geo = make_geometry(scalar)
    vec3 = geo["vec3"]
    tiny = geo["tiny"]
    load_point = geo["load_point"]
    to_index = geo["to_index"]
    ray_for_thread = geo["ray_for_thread"]
    index_grad_to_world = geo["index_grad_to_world"]
    clip_to_box = geo["clip_to_box"]
    plane_param_grads = geo["plane_param_grads"]
    big = scalar(1.0e30)

    def make_traverse(with_grads: bool):
        @wp.func
        def traverse(
            vol: wp.array3d(dtype=storage),
            s: vec3,
            d: vec3,
            vol_grad: wp.array3d(dtype=scalar),
            vol_weight: scalar,
            want_vol: int,
        ):
            """Returns (S, dS/ds, dS/dt) in index space; scatters vol_weight * segment into vol_grad if asked."""
            size = vec3(scalar(vol.shape[0]), scalar(vol.shape[1]), scalar(vol.shape[2]))
            total = scalar(0.0)
            gs = vec3(scalar(0.0), scalar(0.0), scalar(0.0))
            gt = vec3(scalar(0.0), scalar(0.0), scalar(0.0))
            a_enter, a_exit, enter_axis, exit_axis = clip_to_box(s, d, size)
            if a_enter >= a_exit:
                return total, gs, gt

            # First voxel, next crossing parameter and per-axis step (Amanatides & Woo style incremental Siddon).
            p0 = s + a_enter * d
            idx = wp.vec3i(0, 0, 0)
            step_dir = wp.vec3i(0, 0, 0)
            next_a = vec3(big, big, big)
            delta_a = vec3(big, big, big)
            for axis in range(3):
                n_axis = vol.shape[axis]
                if d[axis] > tiny:
                    i = int(wp.floor(p0[axis]))
                    i = wp.clamp(i, 0, n_axis - 1)
                    idx[axis] = i
                    step_dir[axis] = 1
                    next_a[axis] = (scalar(i + 1) - s[axis]) / d[axis]
                    delta_a[axis] = scalar(1.0) / d[axis]
                elif d[axis] < -tiny:
                    i = int(wp.ceil(p0[axis])) - 1
                    i = wp.clamp(i, 0, n_axis - 1)
                    idx[axis] = i
                    step_dir[axis] = -1
                    next_a[axis] = (scalar(i) - s[axis]) / d[axis]
                    delta_a[axis] = scalar(-1.0) / d[axis]
                else:
                    i = int(wp.floor(p0[axis]))
                    idx[axis] = wp.clamp(i, 0, n_axis - 1)

            value = scalar(vol[idx[0], idx[1], idx[2]])
            if wp.static(with_grads):
                # Entry boundary: outside (0) before, first voxel after.
                es, et = plane_param_grads(enter_axis, a_enter, d)
                gs -= value * es
                gt -= value * et

            a = a_enter
            max_steps = vol.shape[0] + vol.shape[1] + vol.shape[2] + 3
            for _step in range(max_steps):
                axis = int(0)
                if next_a[1] < next_a[axis]:
                    axis = 1
                if next_a[2] < next_a[axis]:
                    axis = 2
                a_next = next_a[axis]
                if a_next >= a_exit:
                    # Last segment ends at the exit boundary: last voxel before, outside (0) after.
                    seg = a_exit - a
                    total += seg * value
                    if wp.static(with_grads):
                        if want_vol != 0:
                            wp.atomic_add(vol_grad, idx[0], idx[1], idx[2], vol_weight * seg)
                        xs, xt = plane_param_grads(exit_axis, a_exit, d)
                        gs += value * xs
                        gt += value * xt
                    break
                seg = wp.max(a_next - a, scalar(0.0))
                total += seg * value
                if wp.static(with_grads):
                    if want_vol != 0:
                        wp.atomic_add(vol_grad, idx[0], idx[1], idx[2], vol_weight * seg)
                idx[axis] = idx[axis] + step_dir[axis]
                inside = idx[axis] >= 0 and idx[axis] < vol.shape[axis]
                after = scalar(0.0)
                if inside:
                    after = scalar(vol[idx[0], idx[1], idx[2]])
                if wp.static(with_grads):
                    cs, ct = plane_param_grads(axis, a_next, d)
                    gs += (value - after) * cs
                    gt += (value - after) * ct
                if not inside:
                    # Left through a face a rounding error away from a_exit: that crossing was the exit.
                    break
                value = after
                a = wp.max(a, a_next)
                next_a[axis] = next_a[axis] + delta_a[axis]
            return total, gs, gt

        return traverse

    traverse_value = make_traverse(False)
    traverse_grads = make_traverse(True)

    @wp.kernel(enable_backward=False, module="unique")
    def forward(
        vol: wp.array3d(dtype=storage),
        inv_affine: wp.array2d(dtype=scalar),
        src: wp.array2d(dtype=scalar),
        src_rep: int,
        src_count: int,
        tgt: wp.array2d(dtype=scalar),
        tgt_rep: int,
        tgt_count: int,
        dummy_grad: wp.array3d(dtype=scalar),
        out: wp.array(dtype=scalar),
        grid_h: int,
        grid_w: int,
        fast_axis: int,
        ray_offset: int,
    ):
        ray = ray_for_thread(wp.tid() + ray_offset, grid_h, grid_w, fast_axis, inv_affine, tgt, tgt_rep, tgt_count)
        s_w = load_point(src, ray, src_rep, src_count)
        t_w = load_point(tgt, ray, tgt_rep, tgt_count)
        length = wp.length(t_w - s_w)
        result = scalar(0.0)
        if length > scalar(0.0):
            s = to_index(inv_affine, s_w)
            d = to_index(inv_affine, t_w) - s
            total, gs, gt = traverse_value(vol, s, d, dummy_grad, scalar(0.0), 0)
            result = length * total
        out[ray] = result

    @wp.kernel(enable_backward=False, module="unique")
    def backward(
        vol: wp.array3d(dtype=storage),
        inv_affine: wp.array2d(dtype=scalar),
        src: wp.array2d(dtype=scalar),
        src_rep: int,
        src_count: int,
        tgt: wp.array2d(dtype=scalar),
        tgt_rep: int,
        tgt_count: int,
        grad_out: wp.array(dtype=scalar),
        want_rays: int,
        want_vol: int,
        grad_src: wp.array2d(dtype=scalar),
        grad_tgt: wp.array2d(dtype=scalar),
        grad_vol: wp.array3d(dtype=scalar),
        grid_h: int,
        grid_w: int,
        fast_axis: int,
        ray_offset: int,
    ):
        ray = ray_for_thread(wp.tid() + ray_offset, grid_h, grid_w, fast_axis, inv_affine, tgt, tgt_rep, tgt_count)
        g = grad_out[ray]
        s_w = load_point(src, ray, src_rep, src_count)
        t_w = load_point(tgt, ray, tgt_rep, tgt_count)
        diff = t_w - s_w
        length = wp.length(diff)
        ds_w = vec3(scalar(0.0), scalar(0.0), scalar(0.0))
        dt_w = vec3(scalar(0.0), scalar(0.0), scalar(0.0))
        if length > scalar(0.0):
            s = to_index(inv_affine, s_w)
            d = to_index(inv_affine, t_w) - s
            total, gs, gt = traverse_grads(vol, s, d, grad_vol, g * length, want_vol)
            # I = |t - s| S:  dI/ds = -S u + |t - s| M^T dS/ds_index,  u = (t - s) / |t - s|
            u = diff / length
            ds_w = g * (-total * u + length * index_grad_to_world(inv_affine, gs))
            dt_w = g * (total * u + length * index_grad_to_world(inv_affine, gt))
        if want_rays != 0:
            for c in range(3):
                grad_src[ray, c] = ds_w[c]
                grad_tgt[ray, c] = dt_w[c]

    return forward, backward
