"""Kernels built from a method's traversal: arbitrary segments (``project``) and detector images (``render``).

Every method supplies ``(value, with_grads, labelled_value, labelled_grads)`` traversals with one signature,
``(volume, s, d, samples_per_voxel, vol_grad, vol_weight, want_vol, chan_of, chan_w, base, stride)
-> (S, dS/ds, dS/dt)`` in shifted index space; the kernels turn them into world-space line integrals
``I = |t_w - s_w| S`` and their world-space gradients, and launch them over rays. The single-channel kernels
pass placeholders (0) for the four label arguments, which only the labelled variants read.

The kernels come in families, each made by its own factory: segments.py (the per-segment value, gradients
and Jacobian every family calls), project.py (``project_*``: arbitrary segments), render.py (``render_*``:
detector images, and ``render_labels_*``); ``make_kernels`` below builds them all for one method and dtype
pair. This docstring holds what they share: the arguments, the label layout, the Jacobian backward and the
thread mapping.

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

from .geometry import make_geometry
from .project import make_project_kernels
from .render import make_camera_funcs, make_label_kernels, make_render_kernels
from .segments import make_segment_funcs
from .structs import make_camera, make_segments, make_volume


def make_kernels(traversals, scalar, storage, layout="array") -> dict:
    """Every kernel of one method (its ``traversals``) for compute dtype ``scalar``, volume dtype ``storage`` and
    volume ``layout`` (structs.make_volume), by name: the project, render and labelled-render families, sharing
    one set of segment functions, structs and geometry."""
    geo = make_geometry(scalar)
    Volume = make_volume(scalar, storage, layout)
    Camera = make_camera(scalar)
    Segments = make_segments(scalar)
    seg = make_segment_funcs(traversals, geo, Volume, scalar)
    cam = make_camera_funcs(geo, Volume, Camera, scalar)
    return {
        **make_project_kernels(seg, geo, Volume, Segments, scalar),
        **make_render_kernels(seg, cam, Volume, Camera, scalar),
        **make_label_kernels(seg, cam, Volume, Camera, scalar),
    }
