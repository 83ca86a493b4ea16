"""Kernels built from a method's traversal: arbitrary segments (``project``) and detector images (``render``).

Every method supplies ``(value, with_grads, labelled_value, labelled_grads)`` traversals with one signature,
``(volume, s, d, samples_per_voxel, vol_grad, vol_weight, want_vol, chan_of, chan_w, base, stride)
-> (S, dS/ds, dS/dt)`` in shifted index space; this module turns them into world-space line integrals
``I = |t_w - s_w| S`` and their world-space gradients, and launches them over rays. The single-channel kernels
pass placeholders (0) for the four label arguments, which only the labelled variants read.

Kernel arguments are bundled by what they describe (structs.py): ``volume`` (a ``Volume``: storage, shape,
strides, index <- world matrix), ``camera`` (a ``Camera``: poses, intrinsics, image size, sdd) for the renders and
``rays`` (``Segments``: source and target rows with their broadcast rules) for ``project``; then the method's
``samples_per_voxel``, the outputs or gradient buffers, and the thread mapping (``fast_axis``, ``tile`` or
``order``, and ``ray_offset``, always last).

``render_labels_*`` render C channels in one traversal per pixel (see siddon.py): ``chan_of`` ``(X, Y, Z)`` int32
maps each voxel to its channel (-1: none); images are ``(B, C, H, W)`` flat, so channel ``c`` of a pixel sits at
``base + c * H * W``.

``render`` kernels generate each pixel's ray from the pose and intrinsics in the kernel, so a render allocates
nothing but its image: pixel ``(row, col)`` of pose ``b`` runs from the source ``o = T[b, :3, 3]`` to
``R ((col - cx) sdd / fx, (row - cy) sdd / fy, sdd) + o``.

Pose backward without a second traversal (``*_forward_jacobian``). The gradient traversal is linear in the
upstream gradient ``g``: ``dL/ds = g dI/ds`` and ``dL/dt = g dI/dt``, where ``dI/ds``, ``dI/dt`` depend on the ray
alone. For Siddon's piecewise-constant volume (siddon.py) they are the jumps of the volume at each boundary
crossing times the derivative of that crossing's parameter (``da/ds_x = (a - 1) / d_x``, ``da/dt_x = -a / d_x``
for a crossing of a plane of axis ``x``), plus the ``S u`` terms of ``I = |t - s| S``; for trilinear the
quadrature's own derivative. So the forward can run the gradient traversal once with ``g = 1`` (no volume scatter)
and store, per ray, its value and that Jacobian; the backward is then ``g * jac`` summed over each pose's pixels:
no traversal, no atomics. A render stores ``dI/dT[:3, :4]`` (12 values): with ``s = o`` and ``t = R pc + o``,
``dI/dR_ij = (dI/dt)_i pc_j`` and ``dI/do = dI/ds + dI/dt``. ``project`` stores ``(dI/ds, dI/dt)`` (6 values).
Costs: the forward does the gradient traversal's extra arithmetic (the accumulators of the jumps) and writes
48 (render) or 24 (project) bytes per ray in float32; the labelled renders and every volume gradient keep the
re-traversing backward (a volume gradient is a scatter over voxels, which no per-ray quantity replaces).

CUDA thread mapping (``tile``): ``0`` maps consecutive threads to image rows (lanes along the image axis best
aligned with the volume's fastest memory axis); ``tile > 0`` maps each run of ``tile * tile`` threads to a square
tile of pixels (images padded to whole tiles; the padding threads return at once), so the rays of one block are
neighbours in both image directions and share cache lines in every direction the rays fan out.
"""

import typing

import warp as wp

from .geometry import make_geometry
from .structs import make_camera, make_segments, make_volume


def make_kernels(traversals, scalar, storage) -> dict:
    traverse_value, traverse_grads, traverse_label_value, traverse_label_grads = traversals
    geo = make_geometry(scalar)
    Volume = make_volume(scalar, storage)
    Camera = make_camera(scalar)
    Segments = make_segments(scalar)
    vec3 = geo["vec3"]
    mat33 = wp.types.matrix(shape=(3, 3), dtype=scalar)
    tiny = geo["tiny"]
    source_of = geo["source_of"]
    target_of = geo["target_of"]
    to_index = geo["to_index"]
    index_grad_to_world = geo["index_grad_to_world"]
    ray_for_thread = geo["ray_for_thread"]
    index_direction = geo["index_direction"]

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

    # ---- project: arbitrary segments --------------------------------------------------------------------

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

    # ---- render: detector images from poses -------------------------------------------------------------

    @wp.func
    def rotation_of(poses: wp.array3d(dtype=scalar), b: int):
        return mat33(
            poses[b, 0, 0], poses[b, 0, 1], poses[b, 0, 2],
            poses[b, 1, 0], poses[b, 1, 1], poses[b, 1, 2],
            poses[b, 2, 0], poses[b, 2, 1], poses[b, 2, 2],
        )

    @wp.func
    def pixel_for_thread(tid: int, camera: Camera, volume: Volume, fast_axis: int, tile: int):
        """(pose, row, col, valid) of a thread.

        ``tile > 0``: threads cover square ``tile x tile`` pixel tiles, one after another (row-major tiles,
        row-major within a tile); the images are padded to whole tiles and padding threads are not ``valid``.
        A CUDA block then holds rays that are neighbours in both image directions and read the same cache lines.
        ``tile == 0``: rows of the image, with lanes along the image axis best aligned with the fastest memory
        axis of the volume (see geometry.ray_for_thread), judged from the camera axes in index space.
        """
        height = camera.height
        width = camera.width
        valid = bool(True)
        if tile > 0:
            tiles_x = (width + tile - 1) // tile
            tiles_y = (height + tile - 1) // tile
            per_tile = tile * tile
            per_image = tiles_x * tiles_y * per_tile
            b = tid // per_image
            local = tid - b * per_image
            t = local // per_tile
            w = local - t * per_tile
            ty = t // tiles_x
            row = ty * tile + w // tile
            col = (t - ty * tiles_x) * tile + w % tile
            valid = row < height and col < width
            return b, row, col, valid
        per_image = height * width
        b = tid // per_image
        local = tid - b * per_image
        row = local // width
        col = local - row * width
        if fast_axis >= 0 and height > 1 and width > 1:
            R = rotation_of(camera.poses, b)
            cam_x = vec3(R[0, 0], R[1, 0], R[2, 0])
            cam_y = vec3(R[0, 1], R[1, 1], R[2, 1])
            ix = index_direction(volume.index_from_world, cam_x)
            iy = index_direction(volume.index_from_world, cam_y)
            col_align = wp.abs(ix[fast_axis]) / (wp.length(ix) + tiny)
            row_align = wp.abs(iy[fast_axis]) / (wp.length(iy) + tiny)
            if row_align > col_align:
                row = local % height
                col = local // height
        return b, row, col, valid

    @wp.func
    def camera_ray(camera: Camera, b: int, row: int, col: int):
        """World source ``o``, world target ``t = R pc + o`` and camera-frame pixel point ``pc`` of pixel
        (row, col) of pose b."""
        poses = camera.poses
        intrinsics = camera.intrinsics
        sdd = camera.sdd
        k = b
        if intrinsics.shape[0] == 1:
            k = 0
        pc = vec3(
            (scalar(col) - intrinsics[k, 2]) * sdd / intrinsics[k, 0],
            (scalar(row) - intrinsics[k, 3]) * sdd / intrinsics[k, 1],
            sdd,
        )
        o = vec3(poses[b, 0, 3], poses[b, 1, 3], poses[b, 2, 3])
        t = vec3(
            poses[b, 0, 0] * pc[0] + poses[b, 0, 1] * pc[1] + poses[b, 0, 2] * pc[2] + o[0],
            poses[b, 1, 0] * pc[0] + poses[b, 1, 1] * pc[1] + poses[b, 1, 2] * pc[2] + o[1],
            poses[b, 2, 0] * pc[0] + poses[b, 2, 1] * pc[1] + poses[b, 2, 2] * pc[2] + o[2],
        )
        return o, t, pc

    @wp.kernel(enable_backward=False, module="unique")
    def render_forward(
        volume: Volume,
        camera: Camera,
        samples_per_voxel: scalar,
        dummy_grad: wp.array3d(dtype=scalar),
        out: wp.array(dtype=scalar),
        fast_axis: int,
        tile: int,
        ray_offset: int,
    ):
        b, row, col, valid = pixel_for_thread(wp.tid() + ray_offset, camera, volume, fast_axis, tile)
        if not valid:
            return
        s_w, t_w, pc = camera_ray(camera, b, row, col)
        ray = (b * camera.height + row) * camera.width + col
        out[ray] = segment_value(volume, s_w, t_w, samples_per_voxel, dummy_grad, 0, 0, 0, 0)

    @wp.kernel(enable_backward=False, module="unique")
    def render_forward_jacobian(
        volume: Volume,
        camera: Camera,
        samples_per_voxel: scalar,
        dummy_grad: wp.array3d(dtype=scalar),
        out: wp.array(dtype=scalar),
        jac: wp.array2d(dtype=scalar),
        fast_axis: int,
        tile: int,
        ray_offset: int,
    ):
        """out[ray] = I and jac[ray] = dI/dT[:3, :4] row-major (12 values), T = T_world_from_cam of the ray's pose.

        With ``s = o`` and ``t = R pc + o``: ``dI/dR_ij = (dI/dt)_i pc_j`` and ``dI/do = dI/ds + dI/dt``, so the
        pose gradient of a loss is ``sum over the image's pixels of g * jac`` (one batched matrix product).
        """
        b, row, col, valid = pixel_for_thread(wp.tid() + ray_offset, camera, volume, fast_axis, tile)
        if not valid:
            return
        s_w, t_w, pc = camera_ray(camera, b, row, col)
        ray = (b * camera.height + row) * camera.width + col
        value, ds_w, dt_w = segment_value_jacobian(volume, s_w, t_w, samples_per_voxel, dummy_grad)
        out[ray] = value
        for i in range(3):
            jac[ray, 4 * i + 0] = dt_w[i] * pc[0]
            jac[ray, 4 * i + 1] = dt_w[i] * pc[1]
            jac[ray, 4 * i + 2] = dt_w[i] * pc[2]
            jac[ray, 4 * i + 3] = ds_w[i] + dt_w[i]

    @wp.kernel(enable_backward=False, module="unique")
    def render_backward(
        volume: Volume,
        camera: Camera,
        samples_per_voxel: scalar,
        grad_out: wp.array(dtype=scalar),
        want_rays: int,
        want_vol: int,
        grad_src: wp.array2d(dtype=scalar),
        grad_tgt: wp.array2d(dtype=scalar),
        grad_vol: wp.array3d(dtype=scalar),
        fast_axis: int,
        tile: int,
        ray_offset: int,
    ):
        b, row, col, valid = pixel_for_thread(wp.tid() + ray_offset, camera, volume, fast_axis, tile)
        if not valid:
            return
        s_w, t_w, pc = camera_ray(camera, b, row, col)
        ray = (b * camera.height + row) * camera.width + col
        ds_w, dt_w = segment_grads(volume, s_w, t_w, samples_per_voxel, grad_out[ray], grad_vol, want_vol, 0, 0, 0, 0)
        if want_rays != 0:
            store3(grad_src, ray, ds_w)
            store3(grad_tgt, ray, dt_w)

    @wp.kernel(enable_backward=False, module="unique")
    def render_labels_forward(
        volume: Volume,
        camera: Camera,
        samples_per_voxel: scalar,
        dummy_grad: wp.array3d(dtype=scalar),
        chan_of: wp.array3d(dtype=wp.int32),
        channels: int,
        out: wp.array(dtype=scalar),
        fast_axis: int,
        tile: int,
        ray_offset: int,
    ):
        """out (B, C, H, W) flat, zeroed by the caller: each pixel's channels accumulate along its one traversal."""
        b, row, col, valid = pixel_for_thread(wp.tid() + ray_offset, camera, volume, fast_axis, tile)
        if not valid:
            return
        s_w, t_w, pc = camera_ray(camera, b, row, col)
        per_image = camera.height * camera.width
        base = b * channels * per_image + row * camera.width + col
        label_segment_value(volume, s_w, t_w, samples_per_voxel, dummy_grad, chan_of, out, base, per_image)

    @wp.kernel(enable_backward=False, module="unique")
    def render_labels_backward(
        volume: Volume,
        camera: Camera,
        samples_per_voxel: scalar,
        chan_of: wp.array3d(dtype=wp.int32),
        channels: int,
        grad_out: wp.array(dtype=scalar),
        want_rays: int,
        want_vol: int,
        grad_src: wp.array2d(dtype=scalar),
        grad_tgt: wp.array2d(dtype=scalar),
        grad_vol: wp.array3d(dtype=scalar),
        fast_axis: int,
        tile: int,
        ray_offset: int,
    ):
        """Gradients of sum over channels of grad_out (B, C, H, W) x image, per ray as render_backward's."""
        b, row, col, valid = pixel_for_thread(wp.tid() + ray_offset, camera, volume, fast_axis, tile)
        if not valid:
            return
        s_w, t_w, pc = camera_ray(camera, b, row, col)
        per_image = camera.height * camera.width
        ray = (b * camera.height + row) * camera.width + col
        base = b * channels * per_image + row * camera.width + col
        ds_w, dt_w = label_segment_grads(
            volume, s_w, t_w, samples_per_voxel, scalar(1.0), grad_vol, want_vol, chan_of, grad_out, base, per_image
        )
        if want_rays != 0:
            store3(grad_src, ray, ds_w)
            store3(grad_tgt, ray, dt_w)

    return {
        "render_labels_forward": render_labels_forward,
        "render_labels_backward": render_labels_backward,
        "project_forward": project_forward,
        "project_backward": project_backward,
        "project_keys": project_keys,
        "render_forward": render_forward,
        "render_forward_jacobian": render_forward_jacobian,
        "project_forward_jacobian": project_forward_jacobian,
        "render_backward": render_backward,
    }
