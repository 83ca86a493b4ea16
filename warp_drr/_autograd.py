"""torch.autograd.Functions around the Warp kernels: honour needs_input_grad, pick the backward, launch
through the runtime (_runtime.py: on torch's current stream, CPU thread chunks).

Inputs arrive validated and in kernel layout: a volume ``(X, Y, Z)`` (any strides) and a ``(4, 4)`` index <- world
matrix, plus either source/target *rows* ``(M, 3)`` with a broadcast rule ``(rep, count)`` — ray ``n`` reads row
``(n // rep) % count`` (``ProjectFunction``, see ``functional.project``) — or poses and intrinsics from which the
kernel makes each pixel's ray (``RenderFunction``, see ``module.DRR``). Outputs are one line integral per ray.
A forward reads the settings in force (``warp_drr.settings``) once and its backward runs under the same.
"""

import warnings
from dataclasses import dataclass

import torch
from torch.autograd.function import once_differentiable

from . import settings
from ._runtime import (
    camera_struct,
    kernels,
    launch,
    segments_struct,
    vec3i,
    volume_arg,
    volume_struct,
    wp_arg,
    wp_arg_or_none,
)
from ._textures import choose_layout
from .camera import camera_points
from .settings import Settings


@dataclass(frozen=True)
class RayPlan:
    """How the flattened ray index maps onto the source and target rows."""

    num_rays: int
    src_rep: int
    src_count: int
    tgt_rep: int
    tgt_count: int
    method: str
    samples_per_voxel: float
    grid_h: int = 1  # rays form groups of grid_h x grid_w pixels (the last two broadcast dims)
    grid_w: int = 1


# Launch tuning (warp_drr.settings), read once per forward and kept for its backward.


def _fast_axis(tuning: Settings, volume: torch.Tensor) -> int:
    """The volume axis with the smallest memory stride (ignoring axes of size 1); -1 disables lane mapping."""
    if not tuning.adaptive_lanes:
        return -1
    strides = [st if n > 1 else float("inf") for st, n in zip(volume.stride(), volume.shape)]
    return int(min(range(3), key=lambda a: strides[a]))


def _use_jacobian(tuning: Settings, grad_enabled: bool, want_vol: bool, want_geometry: bool, num_rays: int,
                  width: int, dtype: torch.dtype) -> bool:
    """Whether the forward stores the rays' Jacobian for the pose / ray backward (Settings.pose_backward)."""
    if tuning.pose_backward == "traverse" or not grad_enabled or want_vol or not want_geometry:
        return False
    return num_rays * width * dtype.itemsize <= tuning.jacobian_max_bytes


def _pixel_tile(tuning: Settings, device: torch.device) -> int:
    return tuning.cuda_pixel_tile if device.type == "cuda" else 0


def _image_threads(batch: int, plan, tile: int) -> int:
    """Threads of a render launch: one per pixel, or per pixel of the images padded to whole tiles."""
    if tile <= 0:
        return batch * plan.height * plan.width
    return batch * (-(-plan.height // tile) * tile) * (-(-plan.width // tile) * tile)


# project() on CPU orders its rays by where they pass through the volume (see locality_order; the settings'
# order_rays: "cpu", "always" or "never").
_ORDER_MIN_RAYS = 2048  # below this, a launch is too short for cache reuse to pay for the sort


def _wants_order(tuning: Settings, device: torch.device, num_rays: int) -> bool:
    if num_rays < _ORDER_MIN_RAYS or tuning.order_rays == "never":
        return False
    return tuning.order_rays == "always" or device.type == "cpu"


def locality_order(volume: torch.Tensor, inv_affine: torch.Tensor, src_rows, tgt_rows, plan,
                   tuning: Settings | None = None) -> torch.Tensor:
    """A permutation ``(N,)`` int32 of the rays such that consecutive rays pass through neighbouring memory.

    Each ray is keyed by the voxel of its point closest to the volume centre (index space): first by its dominant
    axis, then by that voxel's coordinates on the other two axes, the one with the larger memory stride first.
    Consecutive rays (one CPU thread walks them in order; CUDA lanes run side by side) then step along the
    volume's fastest memory axis and reuse each other's cache lines, whatever order the caller made the rays in.
    The result does not depend on the order: every ray is still integrated once, on its own. ``tuning``: the
    launch's settings (default: those in force).
    """
    tuning = settings.current() if tuning is None else tuning
    keys = torch.empty(plan.num_rays, device=src_rows.device, dtype=torch.int64)
    by_stride = sorted(range(3), key=lambda ax: -volume.stride()[ax])  # major .. minor memory axis
    inputs = [volume_struct(volume, inv_affine), segments_struct(src_rows, tgt_rows, plan), vec3i(by_stride),
              wp_arg(keys)]
    kernel = kernels(plan.method, src_rows.dtype, volume)["project_keys"]
    launch(kernel, plan.num_rays, inputs, volume.device, tuning)
    return torch.argsort(keys, stable=True).to(torch.int32)


def _sum_rows(per_ray: torch.Tensor, rep: int, count: int) -> torch.Tensor:
    """Reduce per-ray gradients (N, 3) to the rows they were read from (count, 3)."""
    outer = per_ray.shape[0] // (rep * count)
    return per_ray.reshape(outer, count, rep, 3).sum(dim=(0, 2))


def _grad_buffers(num_rays: int, volume: torch.Tensor, dtype: torch.dtype, want_rays: bool, want_vol: bool):
    """Per-ray source/target gradient buffers and the volume gradient, or dummies for what is not wanted."""
    device = volume.device
    grads = {"src": None, "tgt": None, "vol": None}
    if want_rays:
        grads["src"] = torch.empty((num_rays, 3), device=device, dtype=dtype)
        grads["tgt"] = torch.empty((num_rays, 3), device=device, dtype=dtype)
        wp_src, wp_tgt = wp_arg(grads["src"]), wp_arg(grads["tgt"])
    else:
        wp_src = wp_tgt = None  # a NULL array: never read (want_rays = 0), and nothing allocated
    if want_vol:
        grads["vol"] = torch.zeros(volume.shape, device=device, dtype=dtype)
        wp_vol = wp_arg(grads["vol"])
    else:
        wp_vol = None
    return grads, [int(want_rays), int(want_vol), wp_src, wp_tgt, wp_vol]


def alert_nondeterministic_volume_grad(device: torch.device) -> None:
    """Honour ``torch.use_deterministic_algorithms``: the CUDA volume gradient is an atomic scatter whose float
    sums depend on thread order. (The CPU scatter runs on one thread in ray order: deterministic.)"""
    if device.type != "cuda" or not torch.are_deterministic_algorithms_enabled():
        return
    message = (
        "warp_drr's volume gradient on CUDA accumulates with atomic adds and does not have a deterministic "
        "implementation, but you set 'torch.use_deterministic_algorithms(True)'. Compute the volume gradient on "
        "CPU, turn determinism off for this call, or pass warn_only=True to torch.use_deterministic_algorithms. "
        "Pose and ray gradients are deterministic."
    )
    if torch.is_deterministic_algorithms_warn_only_enabled():
        warnings.warn(message, UserWarning, stacklevel=3)
    else:
        raise RuntimeError(message)


def _volume_grad_to_storage(grad: torch.Tensor, volume: torch.Tensor) -> torch.Tensor:
    """The volume gradient, accumulated in the rays' dtype, rounded once to the volume's storage dtype (autograd
    requires it). A float16 gradient beyond float16's range raises instead of turning into inf: that check reads
    the gradient (one host synchronisation on CUDA, float16 volumes only)."""
    if grad.dtype == volume.dtype:
        return grad
    out = grad.to(volume.dtype)
    if volume.dtype == torch.float16 and bool((torch.isinf(out) & torch.isfinite(grad)).any()):
        big = float(grad.abs().max())
        raise FloatingPointError(
            f"the volume gradient reaches {big:.3g}, beyond float16's range (max 65504): store the volume in "
            "float32 for its gradient, or scale the loss down"
        )
    return out


def _volume_read(tuning: Settings, volume, inv_affine, method: str, want_vol: bool):
    """``(the kernels' Volume, its layout)`` for a forward: a texture or the array (_textures.choose_layout),
    kept on ``ctx`` so the backward reads what the forward read."""
    layout = choose_layout(tuning, volume, want_vol, linear=method == "trilinear_texture")
    return volume_arg(volume, inv_affine, layout)


def _segment_args(vol_arg, src_rows, tgt_rows, plan: RayPlan) -> list:
    """The leading kernel arguments of the project kernels: volume, rays, samples_per_voxel."""
    return [vol_arg, segments_struct(src_rows, tgt_rows, plan), plan.samples_per_voxel]


def _image_args(vol_arg, poses, intrinsics, plan) -> list:
    """The leading kernel arguments of the render kernels: volume, camera, samples_per_voxel."""
    return [vol_arg, camera_struct(poses, intrinsics, plan), plan.samples_per_voxel]


class ProjectFunction(torch.autograd.Function):
    """Line integrals along segments: ``(volume, index_from_world, src_rows, tgt_rows, plan, grad_enabled) -> (N,)``.

    ``grad_enabled``: the caller's ``torch.is_grad_enabled()`` (inside ``forward`` it is always off); with it,
    ``needs_input_grad`` says whether the forward should store the rays' Jacobian (see
    ``warp_drr.settings.Settings.pose_backward``). The backward runs under the forward's settings.
    """

    @staticmethod
    def forward(ctx, volume, inv_affine, src_rows, tgt_rows, plan: RayPlan, grad_enabled: bool = False):
        device, dtype = volume.device, src_rows.dtype
        tuning = settings.current()
        want_rays = ctx.needs_input_grad[2] or ctx.needs_input_grad[3]
        want_vol = ctx.needs_input_grad[0]
        jacobian = _use_jacobian(tuning, grad_enabled, want_vol, want_rays, plan.num_rays, 6, dtype)
        out = torch.empty(plan.num_rays, device=device, dtype=dtype)
        vol_arg, layout = _volume_read(tuning, volume, inv_affine, plan.method, want_vol)
        inputs = _segment_args(vol_arg, src_rows, tgt_rows, plan)
        order = None
        if _wants_order(tuning, device, plan.num_rays):
            order = locality_order(volume, inv_affine, src_rows, tgt_rows, plan, tuning)
        inputs += [None, wp_arg(out)]
        jac = None
        if jacobian:
            jac = torch.empty((plan.num_rays, 6), device=device, dtype=dtype)
            inputs.append(wp_arg(jac))
        inputs += [plan.grid_h, plan.grid_w, _fast_axis(tuning, volume), wp_arg_or_none(order)]
        name = "project_forward_jacobian" if jacobian else "project_forward"
        launch(kernels(plan.method, dtype, volume, layout)[name], plan.num_rays, inputs, device, tuning)
        if jacobian:
            ctx.save_for_backward(jac)
        else:
            ctx.save_for_backward(volume, inv_affine, src_rows, tgt_rows, order)
            ctx.vol_arg, ctx.layout = vol_arg, layout
        ctx.plan, ctx.jacobian, ctx.tuning = plan, jacobian, tuning
        return out

    @staticmethod
    @once_differentiable  # the backward kernels have no adjoint of their own: double backward raises clearly
    def backward(ctx, grad_out):
        plan: RayPlan = ctx.plan
        want_vol = ctx.needs_input_grad[0]
        want_src, want_tgt = ctx.needs_input_grad[2], ctx.needs_input_grad[3]
        if not (want_vol or want_src or want_tgt):
            return None, None, None, None, None, None
        if ctx.jacobian:
            (jac,) = ctx.saved_tensors
            per_ray = grad_out.to(jac.dtype)[:, None] * jac  # (N, 6): g dI/ds, g dI/dt
            d_src = _sum_rows(per_ray[:, :3], plan.src_rep, plan.src_count) if want_src else None
            d_tgt = _sum_rows(per_ray[:, 3:], plan.tgt_rep, plan.tgt_count) if want_tgt else None
            return None, None, d_src, d_tgt, None, None
        volume, inv_affine, src_rows, tgt_rows, order = ctx.saved_tensors
        dtype = src_rows.dtype
        grad_out = grad_out.to(dtype).contiguous()  # an expanded grad (e.g. of .sum()) has stride 0
        if want_vol:
            alert_nondeterministic_volume_grad(volume.device)
        grads, grad_args = _grad_buffers(plan.num_rays, volume, dtype, want_src or want_tgt, want_vol)
        inputs = _segment_args(ctx.vol_arg, src_rows, tgt_rows, plan)
        inputs += [wp_arg(grad_out), *grad_args, plan.grid_h, plan.grid_w, _fast_axis(ctx.tuning, volume),
                   wp_arg_or_none(order)]
        kernel = kernels(plan.method, dtype, volume, ctx.layout)["project_backward"]
        launch(kernel, plan.num_rays, inputs, volume.device, ctx.tuning, threads_ok=not want_vol)
        d_volume = _volume_grad_to_storage(grads["vol"], volume) if want_vol else None
        d_src = _sum_rows(grads["src"], plan.src_rep, plan.src_count) if want_src else None
        d_tgt = _sum_rows(grads["tgt"], plan.tgt_rep, plan.tgt_count) if want_tgt else None
        return d_volume, None, d_src, d_tgt, None, None


@dataclass(frozen=True)
class ImagePlan:
    """What a detector render needs besides tensors."""

    height: int
    width: int
    sdd: float
    method: str
    samples_per_voxel: float


class RenderFunction(torch.autograd.Function):
    """Detector images: ``(volume, index_from_world, poses (B,4,4), intrinsics (1|B,4), plan, grad_enabled)
    -> (B*H*W,)``.

    Rays are generated in the kernel. Pose gradient, two ways (``Settings.pose_backward``): from the Jacobian
    ``dI/dT[:3, :4]`` each pixel stored in the forward (``d_pose = sum_pixels g * jac``), or from per-ray
    source/target gradients of a second traversal: ``s = o``, ``t = R p + o``  =>  ``dL/do = sum(ds + dt)``,
    ``dL/dR = sum(dt p^T)`` over each image's pixels. ``grad_enabled`` as in ``ProjectFunction``.
    """

    @staticmethod
    def forward(ctx, volume, inv_affine, poses, intrinsics, plan: ImagePlan, grad_enabled: bool = False):
        device, dtype = volume.device, poses.dtype
        tuning = settings.current()
        batch = poses.shape[0]
        num = batch * plan.height * plan.width
        want_vol, want_pose = ctx.needs_input_grad[0], ctx.needs_input_grad[2]
        jacobian = _use_jacobian(tuning, grad_enabled, want_vol, want_pose, num, 12, dtype)
        out = torch.empty(num, device=device, dtype=dtype)
        tile = _pixel_tile(tuning, device)
        vol_arg, layout = _volume_read(tuning, volume, inv_affine, plan.method, want_vol)
        inputs = _image_args(vol_arg, poses, intrinsics, plan) + [None, wp_arg(out)]
        jac = None
        if jacobian:
            jac = torch.empty((num, 12), device=device, dtype=dtype)
            inputs.append(wp_arg(jac))
        inputs += [_fast_axis(tuning, volume), tile]
        name = "render_forward_jacobian" if jacobian else "render_forward"
        kernel = kernels(plan.method, dtype, volume, layout)[name]
        launch(kernel, _image_threads(batch, plan, tile), inputs, device, tuning)
        if jacobian:
            ctx.save_for_backward(jac)
        else:
            ctx.save_for_backward(volume, inv_affine, poses, intrinsics)
            ctx.vol_arg, ctx.layout = vol_arg, layout
        ctx.plan, ctx.jacobian, ctx.batch, ctx.tuning = plan, jacobian, batch, tuning
        return out

    @staticmethod
    @once_differentiable  # the backward kernels have no adjoint of their own: double backward raises clearly
    def backward(ctx, grad_out):
        plan: ImagePlan = ctx.plan
        want_vol, want_pose = ctx.needs_input_grad[0], ctx.needs_input_grad[2]
        if not (want_vol or want_pose):
            return None, None, None, None, None, None
        if ctx.jacobian:
            (jac,) = ctx.saved_tensors
            return None, None, _pose_grad_from_jacobian(grad_out, jac, ctx.batch), None, None, None
        volume, inv_affine, poses, intrinsics = ctx.saved_tensors
        dtype, batch = poses.dtype, poses.shape[0]
        num = batch * plan.height * plan.width
        grad_out = grad_out.to(dtype).contiguous()
        if want_vol:
            alert_nondeterministic_volume_grad(volume.device)
        grads, grad_args = _grad_buffers(num, volume, dtype, want_pose, want_vol)
        tile = _pixel_tile(ctx.tuning, volume.device)
        inputs = _image_args(ctx.vol_arg, poses, intrinsics, plan)
        inputs += [wp_arg(grad_out), *grad_args, _fast_axis(ctx.tuning, volume), tile]
        kernel = kernels(plan.method, dtype, volume, ctx.layout)["render_backward"]
        threads = _image_threads(batch, plan, tile)
        launch(kernel, threads, inputs, volume.device, ctx.tuning, threads_ok=not want_vol)
        d_pose = _pose_grad(grads, poses, intrinsics, plan) if want_pose else None
        d_volume = _volume_grad_to_storage(grads["vol"], volume) if want_vol else None
        return d_volume, None, d_pose, None, None, None


def _pose_grad_from_jacobian(grad_out: torch.Tensor, jac: torch.Tensor, batch: int) -> torch.Tensor:
    """``dL/dT`` ``(B, 4, 4)`` from ``dL/dI`` ``(B*H*W,)`` and the stored ``dI/dT[:3, :4]`` ``(B*H*W, 12)``.

    The sum over a pose's pixels is accumulated in float64 whatever the rays' dtype: near an optimum its terms
    cancel, and a float32 sum's rounding would then depend on how the reduction is split, which on a GPU
    depends on the batch size (a batched matmul picks its kernel by shape), so a pose's gradient would change
    with the other poses rendered beside it. Accumulated in float64, that rounding is ~10⁹ times smaller; the
    float64 copy of a float32 Jacobian is transient (twice its bytes, during the backward)."""
    g = grad_out.to(torch.float64).reshape(batch, 1, -1)
    top = torch.bmm(g, jac.view(batch, -1, 12).to(torch.float64)).to(jac.dtype).view(batch, 3, 4)
    return torch.nn.functional.pad(top, (0, 0, 0, 1))  # the bottom row [0, 0, 0, 1] is not differentiated


class LabelRenderFunction(torch.autograd.Function):
    """Per-structure detector images in one traversal per pixel:
    ``(volume, index_from_world, poses (B,4,4), intrinsics (1|B,4), chan_of (X,Y,Z) int32, channels, plan)
    -> (B*C*H*W,)`` in ``(B, C, H, W)`` order; channel ``c`` integrates the voxels with ``chan_of == c``.

    Backward: one launch for all channels, the gradient of ``sum_c grad_c . image_c`` (see _kernels/siddon.py);
    the pose gradient from per-ray source/target gradients as in ``RenderFunction``.
    """

    @staticmethod
    def forward(ctx, volume, inv_affine, poses, intrinsics, chan_of, channels: int, plan: ImagePlan):
        device, dtype = volume.device, poses.dtype
        per_image = plan.height * plan.width
        num = poses.shape[0] * per_image
        out = torch.zeros(num * channels, device=device, dtype=dtype)  # the kernel accumulates into it
        tuning = settings.current()
        tile = _pixel_tile(tuning, device)
        vol_arg, layout = _volume_read(tuning, volume, inv_affine, plan.method, ctx.needs_input_grad[0])
        inputs = _image_args(vol_arg, poses, intrinsics, plan)
        inputs += [None, wp_arg(chan_of), channels, wp_arg(out), _fast_axis(tuning, volume), tile]
        kernel = kernels(plan.method, dtype, volume, layout)["render_labels_forward"]
        launch(kernel, _image_threads(poses.shape[0], plan, tile), inputs, device, tuning)
        ctx.save_for_backward(volume, inv_affine, poses, intrinsics, chan_of)
        ctx.plan, ctx.channels, ctx.tuning = plan, channels, tuning
        ctx.vol_arg, ctx.layout = vol_arg, layout
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_out):
        volume, inv_affine, poses, intrinsics, chan_of = ctx.saved_tensors
        plan: ImagePlan = ctx.plan
        want_vol, want_pose = ctx.needs_input_grad[0], ctx.needs_input_grad[2]
        if not (want_vol or want_pose):
            return None, None, None, None, None, None, None
        dtype, batch = poses.dtype, poses.shape[0]
        num = batch * plan.height * plan.width
        grad_out = grad_out.to(dtype).contiguous()
        if want_vol:
            alert_nondeterministic_volume_grad(volume.device)
        grads, grad_args = _grad_buffers(num, volume, dtype, want_pose, want_vol)
        tile = _pixel_tile(ctx.tuning, volume.device)
        inputs = _image_args(ctx.vol_arg, poses, intrinsics, plan)
        inputs += [wp_arg(chan_of), ctx.channels, wp_arg(grad_out), *grad_args]
        inputs += [_fast_axis(ctx.tuning, volume), tile]
        kernel = kernels(plan.method, dtype, volume, ctx.layout)["render_labels_backward"]
        threads = _image_threads(batch, plan, tile)
        launch(kernel, threads, inputs, volume.device, ctx.tuning, threads_ok=not want_vol)
        d_pose = None
        if want_pose:
            d_pose = _pose_grad(grads, poses, intrinsics, plan)
        d_volume = _volume_grad_to_storage(grads["vol"], volume) if want_vol else None
        return d_volume, None, d_pose, None, None, None, None


def _pose_grad(grads: dict, poses: torch.Tensor, intrinsics: torch.Tensor, plan: ImagePlan) -> torch.Tensor:
    """``dL/dT`` ``(B, 4, 4)`` from per-ray source/target gradients (see ``RenderFunction``)."""
    batch = poses.shape[0]
    d_src = grads["src"].view(batch, -1, 3)
    d_tgt = grads["tgt"].view(batch, -1, 3)
    points = camera_points(intrinsics, plan.height, plan.width, plan.sdd)  # (1|B, HW, 3)
    d_pose = torch.zeros_like(poses)
    # sums over the pixels in float64, as in _pose_grad_from_jacobian (the same gradient whatever the batch)
    f64 = torch.float64
    d_pose[:, :3, :3] = (d_tgt.transpose(1, 2).to(f64) @ points.expand(batch, -1, -1).to(f64)).to(poses.dtype)
    d_pose[:, :3, 3] = (d_src + d_tgt).sum(dim=1, dtype=f64).to(poses.dtype)
    return d_pose
