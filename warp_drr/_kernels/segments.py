"""Line integrals along one segment and their endpoint gradients, from a method's traversals: the
``@wp.func``s that every kernel family (project.py, render.py) calls once it knows a ray's world endpoints
(see rays.py).
"""

import typing

import warp as wp


def make_segment_funcs(traversals, geo: dict, Volume, scalar) -> dict:
    """``segment_value``, ``segment_grads``, their labelled twins, ``segment_value_jacobian`` and ``store3``
    for one dtype; ``traversals`` as rays.make_kernels takes them, ``geo`` from geometry.make_geometry(scalar),
    ``Volume`` from structs.make_volume."""
    traverse_value, traverse_grads, traverse_label_value, traverse_label_grads = traversals
    vec3 = geo["vec3"]
    to_index = geo["to_index"]
    index_grad_to_world = geo["index_grad_to_world"]

    def make_segment_value(traverse):
        @wp.func
        def segment_value(
            volume: Volume,
            s_w: vec3,
            t_w: vec3,
            samples_per_voxel: scalar,
            dummy_grad: wp.array3d(dtype=scalar),
            chan_of: typing.Any,
            chan_w: typing.Any,
            base: int,
            stride: int,
        ):
            """I; labelled: adds each channel's I to chan_w (vol_weight = |t - s| scales what is emitted)."""
            length = wp.length(t_w - s_w)
            result = scalar(0.0)
            if length > scalar(0.0):
                inv_affine = volume.index_from_world
                s = to_index(inv_affine, s_w)
                d = to_index(inv_affine, t_w) - s
                total, gs, gt = traverse(
                    volume, s, d, samples_per_voxel, dummy_grad, length, 0, chan_of, chan_w, base, stride
                )
                result = length * total
            return result

        return segment_value

    segment_value = make_segment_value(traverse_value)
    label_segment_value = make_segment_value(traverse_label_value)

    def make_segment_grads(traverse):
        @wp.func
        def segment_grads(
            volume: Volume,
            s_w: vec3,
            t_w: vec3,
            samples_per_voxel: scalar,
            g: scalar,
            grad_vol: wp.array3d(dtype=scalar),
            want_vol: int,
            chan_of: typing.Any,
            chan_w: typing.Any,
            base: int,
            stride: int,
        ):
            """g * (dI/ds_w, dI/dt_w); scatters g * dI/dV into grad_vol when want_vol. Labelled: I is
            sum_c chan_w[c] I_c (pass g = 1)."""
            diff = t_w - s_w
            length = wp.length(diff)
            ds_w = vec3(scalar(0.0), scalar(0.0), scalar(0.0))
            dt_w = vec3(scalar(0.0), scalar(0.0), scalar(0.0))
            if length > scalar(0.0):
                inv_affine = volume.index_from_world
                s = to_index(inv_affine, s_w)
                d = to_index(inv_affine, t_w) - s
                total, gs, gt = traverse(
                    volume, s, d, samples_per_voxel, grad_vol, g * length, want_vol, chan_of, chan_w, base, stride
                )
                # I = |t - s| S:  dI/ds = -S u + |t - s| M^T dS/ds_index,  u = (t - s) / |t - s|
                u = diff / length
                ds_w = g * (-total * u + length * index_grad_to_world(inv_affine, gs))
                dt_w = g * (total * u + length * index_grad_to_world(inv_affine, gt))
            return ds_w, dt_w

        return segment_grads

    segment_grads = make_segment_grads(traverse_grads)
    label_segment_grads = make_segment_grads(traverse_label_grads)

    @wp.func
    def segment_value_jacobian(
        volume: Volume,
        s_w: vec3,
        t_w: vec3,
        samples_per_voxel: scalar,
        dummy_grad: wp.array3d(dtype=scalar),
    ):
        """(I, dI/ds_w, dI/dt_w) from one traversal: the forward value and its endpoint Jacobian, so a pose
        backward needs no second traversal (the gradient traversal's sums with g = 1, no volume scatter)."""
        diff = t_w - s_w
        length = wp.length(diff)
        value = scalar(0.0)
        ds_w = vec3(scalar(0.0), scalar(0.0), scalar(0.0))
        dt_w = vec3(scalar(0.0), scalar(0.0), scalar(0.0))
        if length > scalar(0.0):
            inv_affine = volume.index_from_world
            s = to_index(inv_affine, s_w)
            d = to_index(inv_affine, t_w) - s
            total, gs, gt = traverse_grads(volume, s, d, samples_per_voxel, dummy_grad, length, 0, 0, 0, 0, 0)
            u = diff / length
            value = length * total
            ds_w = -total * u + length * index_grad_to_world(inv_affine, gs)
            dt_w = total * u + length * index_grad_to_world(inv_affine, gt)
        return value, ds_w, dt_w

    @wp.func
    def store3(out: wp.array2d(dtype=scalar), row: int, v: vec3):
        out[row, 0] = v[0]
        out[row, 1] = v[1]
        out[row, 2] = v[2]

    return {
        "segment_value": segment_value,
        "label_segment_value": label_segment_value,
        "segment_grads": segment_grads,
        "label_segment_grads": label_segment_grads,
        "segment_value_jacobian": segment_value_jacobian,
        "store3": store3,
    }
