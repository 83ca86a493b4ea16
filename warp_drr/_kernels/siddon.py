"""Siddon's exact line integral through a piecewise-constant voxel volume, forward and hand-written backward.

For a ray with index-space start ``s`` and direction ``d = t - s`` the traversal visits voxels in order; the ray's
parameter runs through boundaries ``a_0 < a_1 < ... < a_M`` (entry, voxel-plane crossings, exit) and

    S = sum_k V_k (a_{k+1} - a_k),        I = |t_world - s_world| * S.

Backward (Warp's automatic adjoint cannot replay this data-dependent loop, so it is written out): a boundary ``a_b``
between the voxels before and after it contributes ``(V_before - V_after) * d a_b`` to ``dS`` (outside the volume
V = 0); a crossing of the plane ``p`` on axis ``x`` sits at ``a = (p - s_x) / d_x`` so
``da/ds_x = (a - 1) / d_x`` and ``da/dt_x = -a / d_x``. Ends that are the segment's own end points (a = 0 or 1)
do not move. The volume gradient is ``dI/dV_k = |t - s| (a_{k+1} - a_k)``, scattered only when asked for.

Labelled variants (one traversal for C channels): channel ``c`` integrates the masked volume ``V [chan(k) = c]``.
Forward adds ``|t - s| V_k (a_{k+1} - a_k)`` to the ray's entry of channel ``chan(k)``. Backward of
``sum_c g_c I_c`` is the single-channel backward of the effective volume ``W_k = g_{chan(k)} V_k`` (``g = 0`` for
voxels in no channel): the same boundary jumps and scatter, with ``W`` read in place of ``V``.
"""

import typing

import warp as wp

from .geometry import make_geometry
from .structs import make_volume, make_voxel_reader


def make_siddon(scalar, storage, layout="array"):
    """Siddon traversals ``(value, with_grads, labelled_value, labelled_grads)`` for compute dtype ``scalar`` and
    volume storage ``storage``.

    All have the signature shared by every method (see rays.py):
    ``(volume, s, d, samples_per_voxel, vol_grad, vol_weight, want_vol, chan_of, chan_w, base, stride)
    -> (S, dS/ds, dS/dt)``, ``volume`` a structs.Volume; ``samples_per_voxel`` is unused here, and the last four
    only by the labelled variants. ``layout``: how voxels are read (structs.make_volume); Siddon reads exact
    voxel values under every layout.
    """
    geo = make_geometry(scalar)
    Volume = make_volume(scalar, storage, layout)
    voxel = make_voxel_reader(scalar, storage, layout)["voxel"]
    vec3 = geo["vec3"]
    tiny = geo["tiny"]
    clip_to_box = geo["clip_to_box"]
    plane_param_grads = geo["plane_param_grads"]
    big = scalar(1.0e30)

    @wp.func
    def channel_weight(chan_w: typing.Any, base: int, stride: int, chan: int):
        """The ray's weight of channel ``chan`` (its upstream gradient); 0 for voxels in no channel."""
        w = scalar(0.0)
        if chan >= 0:
            w = chan_w[base + chan * stride]
        return w

    @wp.func
    def emit(chan_w: typing.Any, base: int, stride: int, chan: int, amount: scalar):
        # Each ray owns its entries: a plain read-modify-write, no atomics.
        if chan >= 0:
            k = base + chan * stride
            chan_w[k] = chan_w[k] + amount

    def make_traverse(with_grads: bool, labelled: bool):
        @wp.func
        def traverse(
            volume: Volume,
            s: vec3,
            d: vec3,
            samples_per_voxel: scalar,
            vol_grad: wp.array3d(dtype=scalar),
            vol_weight: scalar,
            want_vol: int,
            chan_of: typing.Any,
            chan_w: typing.Any,
            base: int,
            stride: int,
        ):
            """Returns (S, dS/ds, dS/dt) in index space; scatters vol_weight * segment into vol_grad if asked.

            Labelled: ``chan_of[i, j, k]`` is voxel (i, j, k)'s channel (-1: none); ``chan_w[base + c * stride]`` is
            channel c's output (forward: vol_weight * segment * V is added) or upstream gradient (backward).

            Voxels are read with ``voxel`` (structs.make_voxel_reader); for the array layout at the storage
            offset ``i*strides[0] + j*strides[1] + k*strides[2]``, which the loop keeps up to date instead of
            recomputing it (a texture reads by index and ignores it). Each axis lives in its own scalars
            (dynamically indexed local vectors would live in slow local memory on CUDA).
            """
            shape = volume.shape
            strides = volume.strides
            size = vec3(scalar(shape[0]), scalar(shape[1]), scalar(shape[2]))
            total = scalar(0.0)
            zero3 = vec3(scalar(0.0), scalar(0.0), scalar(0.0))
            gs = zero3
            gt = zero3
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
                n_axis = shape[axis]
                if d[axis] > tiny:
                    i = wp.clamp(int(wp.floor(p0[axis])), 0, n_axis - 1)
                    idx[axis] = i
                    step_dir[axis] = 1
                    next_a[axis] = (scalar(i + 1) - s[axis]) / d[axis]
                    delta_a[axis] = scalar(1.0) / d[axis]
                elif d[axis] < -tiny:
                    i = wp.clamp(int(wp.ceil(p0[axis])) - 1, 0, n_axis - 1)
                    idx[axis] = i
                    step_dir[axis] = -1
                    next_a[axis] = (scalar(i) - s[axis]) / d[axis]
                    delta_a[axis] = scalar(-1.0) / d[axis]
                else:
                    idx[axis] = wp.clamp(int(wp.floor(p0[axis])), 0, n_axis - 1)
            ix, iy, iz = idx[0], idx[1], idx[2]
            nxa, nya, nza = next_a[0], next_a[1], next_a[2]
            dxa, dya, dza = delta_a[0], delta_a[1], delta_a[2]
            offset = ix * strides[0] + iy * strides[1] + iz * strides[2]
            off_x = step_dir[0] * strides[0]
            off_y = step_dir[1] * strides[1]
            off_z = step_dir[2] * strides[2]

            value = voxel(volume, offset, ix, iy, iz)
            chan = int(-1)
            wc = scalar(1.0)
            if wp.static(labelled):
                chan = chan_of[ix, iy, iz]
                if wp.static(with_grads):
                    wc = channel_weight(chan_w, base, stride, chan)
                    value = value * wc
            if wp.static(with_grads):
                # Entry boundary: outside (0) before, first voxel after.
                es, et = plane_param_grads(enter_axis, a_enter, d)
                gs -= value * es
                gt -= value * et
            # Per-axis accumulators of (V_before - V_after) for the crossing-parameter gradients:
            #   dS/ds_x += c (a - 1) / d_x,  dS/dt_x += -c a / d_x
            cx_s = scalar(0.0)
            cy_s = scalar(0.0)
            cz_s = scalar(0.0)
            cx_t = scalar(0.0)
            cy_t = scalar(0.0)
            cz_t = scalar(0.0)

            a = a_enter
            max_steps = shape[0] + shape[1] + shape[2] + 3
            step_x, step_y, step_z = step_dir[0], step_dir[1], step_dir[2]
            for _step in range(max_steps):
                # The next crossing: x unless y is strictly nearer, z if strictly nearer than both. Chosen and
                # applied with selects, not branches: the lanes of a warp cross different axes at different
                # steps, and a three-way branch would run each lane's step up to three times over.
                is_y = nya < nxa
                a_next = wp.where(is_y, nya, nxa)
                is_z = nza < a_next
                a_next = wp.where(is_z, nza, a_next)
                is_y = is_y and not is_z
                is_x = not (is_y or is_z)
                if a_next >= a_exit:
                    # Last segment ends at the exit boundary: last voxel before, outside (0) after.
                    seg = a_exit - a
                    total += seg * value
                    if wp.static(labelled and not with_grads):
                        emit(chan_w, base, stride, chan, vol_weight * seg * value)
                    if wp.static(with_grads):
                        if want_vol != 0:
                            if wp.static(labelled):
                                wp.atomic_add(vol_grad, ix, iy, iz, vol_weight * seg * wc)
                            else:
                                wp.atomic_add(vol_grad, ix, iy, iz, vol_weight * seg)
                        xs, xt = plane_param_grads(exit_axis, a_exit, d)
                        gs += value * xs
                        gt += value * xt
                    break
                seg = wp.max(a_next - a, scalar(0.0))
                total += seg * value
                if wp.static(labelled and not with_grads):
                    emit(chan_w, base, stride, chan, vol_weight * seg * value)
                if wp.static(with_grads):
                    if want_vol != 0:
                        if wp.static(labelled):
                            wp.atomic_add(vol_grad, ix, iy, iz, vol_weight * seg * wc)
                        else:
                            wp.atomic_add(vol_grad, ix, iy, iz, vol_weight * seg)
                zero = scalar(0.0)
                ix += wp.where(is_x, step_x, 0)
                iy += wp.where(is_y, step_y, 0)
                iz += wp.where(is_z, step_z, 0)
                offset += wp.where(is_x, off_x, wp.where(is_y, off_y, off_z))
                nxa += wp.where(is_x, dxa, zero)  # + 0 leaves the other axes' crossings bit for bit
                nya += wp.where(is_y, dya, zero)
                nza += wp.where(is_z, dza, zero)
                inside = ix >= 0 and ix < shape[0] and iy >= 0 and iy < shape[1] and iz >= 0 and iz < shape[2]
                after = scalar(0.0)
                chan_after = int(-1)
                wc_after = scalar(1.0)
                if inside:
                    after = voxel(volume, offset, ix, iy, iz)
                    if wp.static(labelled):
                        chan_after = chan_of[ix, iy, iz]
                        if wp.static(with_grads):
                            wc_after = channel_weight(chan_w, base, stride, chan_after)
                            after = after * wc_after
                if wp.static(with_grads):
                    jump = value - after
                    j_s = jump * (a_next - scalar(1.0))
                    j_t = jump * a_next
                    cx_s += wp.where(is_x, j_s, zero)
                    cx_t -= wp.where(is_x, j_t, zero)
                    cy_s += wp.where(is_y, j_s, zero)
                    cy_t -= wp.where(is_y, j_t, zero)
                    cz_s += wp.where(is_z, j_s, zero)
                    cz_t -= wp.where(is_z, j_t, zero)
                if not inside:
                    # Left through a face a rounding error away from a_exit: that crossing was the exit.
                    break
                value = after
                if wp.static(labelled):
                    chan = chan_after
                    wc = wc_after
                a = wp.max(a, a_next)
            if wp.static(with_grads):
                # Axes with no crossings have zero accumulators; guard the division for parallel axes.
                if wp.abs(d[0]) > tiny:
                    gs[0] += cx_s / d[0]
                    gt[0] += cx_t / d[0]
                if wp.abs(d[1]) > tiny:
                    gs[1] += cy_s / d[1]
                    gt[1] += cy_t / d[1]
                if wp.abs(d[2]) > tiny:
                    gs[2] += cz_s / d[2]
                    gt[2] += cz_t / d[2]
            return total, gs, gt

        return traverse

    return make_traverse(False, False), make_traverse(True, False), make_traverse(False, True), make_traverse(True, True)
