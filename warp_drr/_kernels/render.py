"""Kernels of the detector renders: each pixel's ray made in the kernel from its pose and intrinsics (the
camera functions), the single-channel forward, its backward and the forward that also stores each pixel's pose
Jacobian, and the labelled (per-structure) forward and backward (see rays.py).
"""

import warp as wp


def make_camera_funcs(geo: dict, Volume, Camera, scalar) -> dict:
    """``pixel_for_thread`` (the thread mapping: rows or tiles) and ``camera_ray`` (a pixel's world segment)
    for one dtype; ``geo`` from geometry.make_geometry(scalar)."""
    vec3 = geo["vec3"]
    mat33 = wp.types.matrix(shape=(3, 3), dtype=scalar)
    tiny = geo["tiny"]
    index_direction = geo["index_direction"]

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

    return {"pixel_for_thread": pixel_for_thread, "camera_ray": camera_ray}


def make_render_kernels(seg: dict, cam: dict, Volume, Camera, scalar) -> dict:
    """``render_forward``, ``render_forward_jacobian`` and ``render_backward`` for one dtype; ``seg`` from
    segments.make_segment_funcs, ``cam`` from make_camera_funcs."""
    segment_value = seg["segment_value"]
    segment_grads = seg["segment_grads"]
    segment_value_jacobian = seg["segment_value_jacobian"]
    store3 = seg["store3"]
    pixel_for_thread = cam["pixel_for_thread"]
    camera_ray = cam["camera_ray"]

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

    return {
        "render_forward": render_forward,
        "render_forward_jacobian": render_forward_jacobian,
        "render_backward": render_backward,
    }


def make_label_kernels(seg: dict, cam: dict, Volume, Camera, scalar) -> dict:
    """``render_labels_forward`` and ``render_labels_backward`` (C channels in one traversal per pixel) for
    one dtype; ``seg`` and ``cam`` as make_render_kernels takes them."""
    label_segment_value = seg["label_segment_value"]
    label_segment_grads = seg["label_segment_grads"]
    store3 = seg["store3"]
    pixel_for_thread = cam["pixel_for_thread"]
    camera_ray = cam["camera_ray"]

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
    }
