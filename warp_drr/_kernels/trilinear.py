"""Line integral of the trilinearly interpolated volume, by the midpoint rule over each ray's own in-volume range.

The continuous volume ``f`` interpolates voxel centres (index coordinates ``c = q - 0.5``) and is clamped to the
border voxels in the outer half-voxel shell, so it is defined on the same box ``[0, n)`` (shifted index space) as
Siddon's piecewise-constant volume and both methods agree on a constant volume. A ray clipped to
``[a_s, a_e]`` gets ``n = max(1, ceil(samples_per_voxel * index-space length))`` samples at
``a_m = a_s + (m + 1/2) h``, ``h = (a_e - a_s) / n``, and

    S = h * sum_m f(s + a_m d),        I = |t_world - s_world| * S.

Backward by hand (the sample count is data-dependent): with ``u_m = (m + 1/2) / n``,
``dS/ds = dh/ds * F + h * sum_m [(1 - a_m) grad f_m + (grad f_m . d) ((1 - u_m) da_s/ds + u_m da_e/ds)]``
and likewise for ``t`` with ``a_m`` in place of ``1 - a_m``; ``dh = (da_e - da_s) / n``.

Labelled variants: channel ``c`` integrates the trilinear interpolant of the masked volume ``V [chan = c]`` (per-
channel masked interpolation, not nearest label), on the same samples. Each sample's eight corner terms
``w_corner V_corner`` go to their corners' channels, so by linearity the channels add up to the single-channel
integral exactly (up to rounding). Backward of ``sum_c g_c I_c`` reads ``W = g_{chan} V`` at the corners, as in
siddon.py.
"""

import typing

import warp as wp

from .geometry import make_geometry
from .structs import make_volume, make_voxel_reader


def make_trilinear(scalar, storage, layout="array"):
    """Trilinear marches ``(value, with_grads, labelled_value, labelled_grads)`` with the traversal signature
    shared by every method (rays.py). ``layout`` (structs.make_volume): ``"array"`` and ``"texture"`` read the
    eight corners of each sample and interpolate in code (exact); ``"texture_linear"`` takes each sample's value
    from the texture's hardware filter (one fetch; CUDA stores its interpolation weights with 8 fractional bits,
    so values differ from the exact interpolant by a fraction of the local voxel contrast) and, where gradients are
    wanted, the gradient of the exact interpolant from the corners. Labelled marches are always exact."""
    geo = make_geometry(scalar)
    Volume = make_volume(scalar, storage, layout)
    reader = make_voxel_reader(scalar, storage, layout)
    voxel = reader["voxel"]
    sample = reader["sample"]
    hardware = layout == "texture_linear"
    vec3 = geo["vec3"]
    clip_to_box = geo["clip_to_box"]
    plane_param_grads = geo["plane_param_grads"]

    @wp.func
    def cell(c: scalar, n: int):
        """Lower corner index, upper corner index and fraction along one axis; clamped to the border voxels."""
        top = scalar(n - 1)
        inside = c > scalar(0.0) and c < top
        cc = wp.clamp(c, scalar(0.0), top)
        i0 = wp.min(int(wp.floor(cc)), wp.max(n - 2, 0))
        i1 = wp.min(i0 + 1, n - 1)
        frac = cc - scalar(i0)
        slope = scalar(0.0)
        if inside:
            slope = scalar(1.0)
        return i0, i1, frac, slope

    @wp.func
    def corner(chan_of: typing.Any, chan_w: typing.Any, base: int, stride: int, i: int, j: int, k: int):
        """The ray's weight of voxel (i, j, k)'s channel (its upstream gradient); 0 for voxels in no channel."""
        chan = chan_of[i, j, k]
        w = scalar(0.0)
        if chan >= 0:
            w = chan_w[base + chan * stride]
        return w

    @wp.func
    def emit(chan_of: typing.Any, chan_w: typing.Any, base: int, stride: int, i: int, j: int, k: int, amount: scalar):
        # Each ray owns its entries: a plain read-modify-write, no atomics.
        chan = chan_of[i, j, k]
        if chan >= 0:
            e = base + chan * stride
            chan_w[e] = chan_w[e] + amount

    def make_march(with_grads: bool, labelled: bool):
        @wp.func
        def march(
            volume: Volume,
            s: vec3,
            d: vec3,
            samples_per_voxel: scalar,
            vol_grad: wp.array3d(dtype=scalar),
            vol_weight: scalar,
            want_vol: int,
            chan_of: typing.Any,
            chan_w: typing.Any,
            chan_base: int,
            stride: int,
        ):
            """Returns (S, dS/ds, dS/dt) in index space; scatters vol_weight * h * weights if asked.

            Labelled (see siddon.py for ``chan_of``, ``chan_w``): forward adds vol_weight * h * w_corner * V_corner
            to each corner's channel; backward reads g_chan * V at the corners."""
            shape = volume.shape
            strides = volume.strides
            size = vec3(scalar(shape[0]), scalar(shape[1]), scalar(shape[2]))
            zero3 = vec3(scalar(0.0), scalar(0.0), scalar(0.0))
            a_s, a_e, axis_s, axis_e = clip_to_box(s, d, size)
            if a_s >= a_e:
                return scalar(0.0), zero3, zero3
            span = a_e - a_s
            count = wp.max(int(wp.ceil(samples_per_voxel * span * wp.length(d))), 1)
            h = span / scalar(count)
            total = scalar(0.0)
            g_s = zero3  # sum (1 - a_m) grad f
            g_t = zero3  # sum a_m grad f
            d_lo = scalar(0.0)  # sum (1 - u_m) grad f . d
            d_hi = scalar(0.0)  # sum u_m grad f . d
            half = scalar(0.5)
            inv_count = scalar(1.0) / scalar(count)
            # Sample m sits at c = c0 + m * dc in (unshifted) index coordinates.
            c0 = s + (a_s + half * h) * d - vec3(half, half, half)
            dc = h * d
            for m in range(count):
                u = (scalar(m) + half) * inv_count
                a = a_s + (scalar(m) + half) * h
                c = c0 + scalar(m) * dc
                if wp.static(hardware and not labelled and not with_grads):
                    total += sample(volume, c)  # one filtered fetch: no corners, no weights
                    continue
                i0, i1, fx, sx = cell(c[0], shape[0])
                j0, j1, fy, sy = cell(c[1], shape[1])
                k0, k1, fz, sz = cell(c[2], shape[2])
                base = i0 * strides[0] + j0 * strides[1] + k0 * strides[2]
                ox = (i1 - i0) * strides[0]
                oy = (j1 - j0) * strides[1]
                oz = (k1 - k0) * strides[2]
                v000 = voxel(volume, base, i0, j0, k0)
                v100 = voxel(volume, base + ox, i1, j0, k0)
                v010 = voxel(volume, base + oy, i0, j1, k0)
                v110 = voxel(volume, base + ox + oy, i1, j1, k0)
                v001 = voxel(volume, base + oz, i0, j0, k1)
                v101 = voxel(volume, base + ox + oz, i1, j0, k1)
                v011 = voxel(volume, base + oy + oz, i0, j1, k1)
                v111 = voxel(volume, base + ox + oy + oz, i1, j1, k1)
                one = scalar(1.0)
                if wp.static(labelled and with_grads):
                    w000 = corner(chan_of, chan_w, chan_base, stride, i0, j0, k0)
                    w100 = corner(chan_of, chan_w, chan_base, stride, i1, j0, k0)
                    w010 = corner(chan_of, chan_w, chan_base, stride, i0, j1, k0)
                    w110 = corner(chan_of, chan_w, chan_base, stride, i1, j1, k0)
                    w001 = corner(chan_of, chan_w, chan_base, stride, i0, j0, k1)
                    w101 = corner(chan_of, chan_w, chan_base, stride, i1, j0, k1)
                    w011 = corner(chan_of, chan_w, chan_base, stride, i0, j1, k1)
                    w111 = corner(chan_of, chan_w, chan_base, stride, i1, j1, k1)
                    v000 = v000 * w000
                    v100 = v100 * w100
                    v010 = v010 * w010
                    v110 = v110 * w110
                    v001 = v001 * w001
                    v101 = v101 * w101
                    v011 = v011 * w011
                    v111 = v111 * w111
                if wp.static(labelled and not with_grads):
                    e = vol_weight * h
                    ex0 = one - fx
                    ey0 = one - fy
                    ez0 = one - fz
                    emit(chan_of, chan_w, chan_base, stride, i0, j0, k0, e * ex0 * ey0 * ez0 * v000)
                    emit(chan_of, chan_w, chan_base, stride, i1, j0, k0, e * fx * ey0 * ez0 * v100)
                    emit(chan_of, chan_w, chan_base, stride, i0, j1, k0, e * ex0 * fy * ez0 * v010)
                    emit(chan_of, chan_w, chan_base, stride, i1, j1, k0, e * fx * fy * ez0 * v110)
                    emit(chan_of, chan_w, chan_base, stride, i0, j0, k1, e * ex0 * ey0 * fz * v001)
                    emit(chan_of, chan_w, chan_base, stride, i1, j0, k1, e * fx * ey0 * fz * v101)
                    emit(chan_of, chan_w, chan_base, stride, i0, j1, k1, e * ex0 * fy * fz * v011)
                    emit(chan_of, chan_w, chan_base, stride, i1, j1, k1, e * fx * fy * fz * v111)
                # Interpolate along x, then y, then z.
                v00 = v000 + fx * (v100 - v000)
                v10 = v010 + fx * (v110 - v010)
                v01 = v001 + fx * (v101 - v001)
                v11 = v011 + fx * (v111 - v011)
                v0 = v00 + fy * (v10 - v00)
                v1 = v01 + fy * (v11 - v01)
                if wp.static(hardware and not labelled):
                    total += sample(volume, c)  # the value the forward gives; the gradient below is exact
                else:
                    total += v0 + fz * (v1 - v0)
                if wp.static(with_grads):
                    dfx = (one - fy) * (one - fz) * (v100 - v000) + fy * (one - fz) * (v110 - v010)
                    dfx += (one - fy) * fz * (v101 - v001) + fy * fz * (v111 - v011)
                    dfy = (one - fz) * (v10 - v00) + fz * (v11 - v01)
                    dfz = v1 - v0
                    grad_f = vec3(dfx * sx, dfy * sy, dfz * sz)
                    g_s += (one - a) * grad_f
                    g_t += a * grad_f
                    along = wp.dot(grad_f, d)
                    d_lo += (one - u) * along
                    d_hi += u * along
                    if want_vol != 0:
                        w = vol_weight * h
                        gx0 = one - fx
                        gy0 = one - fy
                        gz0 = one - fz
                        if wp.static(labelled):
                            wp.atomic_add(vol_grad, i0, j0, k0, w * gx0 * gy0 * gz0 * w000)
                            wp.atomic_add(vol_grad, i1, j0, k0, w * fx * gy0 * gz0 * w100)
                            wp.atomic_add(vol_grad, i0, j1, k0, w * gx0 * fy * gz0 * w010)
                            wp.atomic_add(vol_grad, i1, j1, k0, w * fx * fy * gz0 * w110)
                            wp.atomic_add(vol_grad, i0, j0, k1, w * gx0 * gy0 * fz * w001)
                            wp.atomic_add(vol_grad, i1, j0, k1, w * fx * gy0 * fz * w101)
                            wp.atomic_add(vol_grad, i0, j1, k1, w * gx0 * fy * fz * w011)
                            wp.atomic_add(vol_grad, i1, j1, k1, w * fx * fy * fz * w111)
                        else:
                            wp.atomic_add(vol_grad, i0, j0, k0, w * gx0 * gy0 * gz0)
                            wp.atomic_add(vol_grad, i1, j0, k0, w * fx * gy0 * gz0)
                            wp.atomic_add(vol_grad, i0, j1, k0, w * gx0 * fy * gz0)
                            wp.atomic_add(vol_grad, i1, j1, k0, w * fx * fy * gz0)
                            wp.atomic_add(vol_grad, i0, j0, k1, w * gx0 * gy0 * fz)
                            wp.atomic_add(vol_grad, i1, j0, k1, w * fx * gy0 * fz)
                            wp.atomic_add(vol_grad, i0, j1, k1, w * gx0 * fy * fz)
                            wp.atomic_add(vol_grad, i1, j1, k1, w * fx * fy * fz)
            gs = zero3
            gt = zero3
            if wp.static(with_grads):
                es, et = plane_param_grads(axis_s, a_s, d)
                xs, xt = plane_param_grads(axis_e, a_e, d)
                gs = (xs - es) * inv_count * total + h * (g_s + d_lo * es + d_hi * xs)
                gt = (xt - et) * inv_count * total + h * (g_t + d_lo * et + d_hi * xt)
            return h * total, gs, gt

        return march

    return make_march(False, False), make_march(True, False), make_march(False, True), make_march(True, True)
