"""The pose / ray backward from the Jacobian stored in the forward (no second traversal), against the re-traversing
adjoint and float64 finite differences; and which of the two backwards runs when."""

import pytest
import torch

import warp_drr
from warp_drr import _runtime

from .helpers import diagonal_affine, oblique_affine, random_rays, rotation, smooth_volume

SHAPE = (10, 12, 9)


def pose_backward(mode: str, max_bytes: int | None = None):
    limit = {} if max_bytes is None else {"jacobian_max_bytes": max_bytes}
    return warp_drr.settings.override(pose_backward=mode, **limit)


def launched_kernels():
    """The names of the kernels launched inside the block, in order."""
    return _runtime.launches_seen()


def block_volume(shape=SHAPE, dtype=torch.float64):
    """Piecewise constant: nested boxes of different values (jumps at many voxel faces)."""
    v = torch.zeros(shape, dtype=dtype)
    v[2:8, 3:9, 1:7] = 1.0
    v[4:6, 5:7, 3:5] = 2.5
    v[0, :, :] += 0.3  # a face slab on the volume's border
    return v


def project_grads(vol, affine, s, t, w, method, mode):
    with pose_backward(mode):
        ss, tt = s.clone().requires_grad_(), t.clone().requires_grad_()
        out = warp_drr.project(vol, affine, ss, tt, method=method, samples_per_voxel=3.0)
        (w * out).sum().backward()
    return out.detach(), ss.grad, tt.grad


def special_rays(affine, shape, dtype=torch.float64):
    """Rays along each axis through voxel centres, on voxel faces (grazing), along voxel edges, and oblique ones
    that pass exactly through voxel corners."""
    n = torch.tensor(shape, dtype=dtype)
    s_idx, t_idx = [], []
    for axis in range(3):
        for offset in (0.0, 0.5, 0.25):  # centre, face (grazing), and in between
            for edge in (False, True):
                p = (n - 1) / 2 + offset
                if edge:
                    p = p.clone()
                    p[(axis + 1) % 3] = torch.floor(p[(axis + 1) % 3]) + 0.5  # on a face of the other axis too
                a, b = p.clone(), p.clone()
                a[axis], b[axis] = -3.0, n[axis] + 2.0
                s_idx.append(a)
                t_idx.append(b)
    # oblique rays through voxel corners (index-space corners sit at half-integers)
    s_idx.append(torch.tensor([-0.5, -0.5, -0.5], dtype=dtype) - 2.0)
    t_idx.append(n - 0.5 + 2.0)
    s_idx.append(torch.tensor([-2.5, 1.5, 0.5], dtype=dtype))
    t_idx.append(torch.tensor([n[0] + 1.5, 1.5 + 0.37 * (n[0] + 4.0), n[2] - 1.5], dtype=dtype))
    s, t = torch.stack(s_idx), torch.stack(t_idx)
    to_world = lambda p: p @ affine[:3, :3].T + affine[:3, 3]  # noqa: E731
    return to_world(s), to_world(t)


@pytest.mark.parametrize("method", warp_drr.METHODS)
@pytest.mark.parametrize("volume_kind", ["smooth", "block"])
@pytest.mark.parametrize("ray_kind", ["random", "special"])
def test_project_jacobian_backward_equals_retraversal(method, volume_kind, ray_kind):
    """Same values and same source / target gradients, to float64 rounding, on every kind of ray."""
    gen = torch.Generator().manual_seed(31)
    affine = oblique_affine() if ray_kind == "random" else diagonal_affine((1.0, 1.5, 0.75), (-4.0, 2.0, 1.0))
    vol = smooth_volume(SHAPE) if volume_kind == "smooth" else block_volume()
    if ray_kind == "random":
        s, t = random_rays(affine, SHAPE, 64, gen)
    else:
        s, t = special_rays(affine, SHAPE)
    w = torch.randn(s.shape[0], generator=gen, dtype=torch.float64)
    v_j, ds_j, dt_j = project_grads(vol, affine, s, t, w, method, "auto")
    v_t, ds_t, dt_t = project_grads(vol, affine, s, t, w, method, "traverse")
    assert (v_j > 0).sum() >= s.shape[0] // 4
    torch.testing.assert_close(v_j, v_t, rtol=0, atol=0)
    torch.testing.assert_close(ds_j, ds_t, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(dt_j, dt_t, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("method", warp_drr.METHODS)
def test_project_jacobian_backward_finite_differences(method):
    gen = torch.Generator().manual_seed(32)
    affine = oblique_affine()
    vol = smooth_volume(SHAPE)
    s, t = random_rays(affine, SHAPE, 10, gen)
    s.requires_grad_()
    t.requires_grad_()

    def fn(s_, t_):
        return warp_drr.project(vol, affine, s_, t_, method=method, samples_per_voxel=3.0)

    with pose_backward("auto"), launched_kernels() as names:
        fn(s, t).sum().backward()
    assert names == ["project_forward_jacobian"], names
    with pose_backward("auto"):
        assert torch.autograd.gradcheck(fn, (s, t), eps=1e-6, atol=1e-5, rtol=1e-4, nondet_tol=0.0)


def siddon_block_fd_rays(affine):
    """Oblique rays whose crossings sit far from voxel corners, so a small endpoint shift moves each crossing
    linearly and the block volume's integral is differentiable there."""
    s_idx = torch.tensor([[-3.1, 0.7, 0.3], [0.4, -2.9, 1.1], [1.3, 2.2, -3.3]], dtype=torch.float64)
    t_idx = torch.tensor([[12.3, 10.1, 8.2], [9.7, 14.6, 6.9], [8.2, 9.4, 11.8]], dtype=torch.float64)
    return s_idx @ affine[:3, :3].T + affine[:3, 3], t_idx @ affine[:3, :3].T + affine[:3, 3]


def test_siddon_jacobian_backward_finite_differences_block_volume():
    """Siddon's derivative for a piecewise-constant volume is the sum of jumps times crossing derivatives: away
    from corners the integral is smooth in the endpoints and central differences agree."""
    affine = diagonal_affine((1.0, 1.0, 1.0), (0.0, 0.0, 0.0))
    vol = block_volume()
    s, t = siddon_block_fd_rays(affine)
    _, ds, dt = project_grads(vol, affine, s, t, torch.ones(3, dtype=torch.float64), "siddon", "auto")
    h = 1e-6
    for pts, grad, which in ((s, ds, 0), (t, dt, 1)):
        for r in range(3):
            for ax in range(3):
                plus, minus = pts.clone(), pts.clone()
                plus[r, ax] += h
                minus[r, ax] -= h
                args_p = (plus, t) if which == 0 else (s, plus)
                args_m = (minus, t) if which == 0 else (s, minus)
                fd = (warp_drr.project(vol, affine, *args_p)[r] - warp_drr.project(vol, affine, *args_m)[r]) / (2 * h)
                assert abs(float(fd) - float(grad[r, ax])) < 1e-6, (which, r, ax, float(fd), float(grad[r, ax]))


def camera_poses(count, gen, dtype=torch.float64):
    """Distinct poses looking at the volume from ±20° about an AP view, 400 mm from the centre."""
    Ts = []
    for _ in range(count):
        axis = torch.randn(3, generator=gen, dtype=dtype)
        angle = float(torch.empty(1).uniform_(-0.35, 0.35, generator=gen))
        R = rotation(axis, angle, dtype) @ torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=dtype))
        T = torch.eye(4, dtype=dtype)
        T[:3, :3] = R
        T[:3, 3] = -(R @ torch.tensor([0.0, 0.0, 400.0], dtype=dtype)) + torch.randn(3, generator=gen, dtype=dtype)
        Ts.append(T)
    return torch.stack(Ts)


def render_pose_grad(drr, T, w, mode):
    with pose_backward(mode):
        Tp = T.clone().requires_grad_()
        img = drr(Tp)
        (w * img).sum().backward()
    return img.detach(), Tp.grad


@pytest.mark.parametrize("method", warp_drr.METHODS)
@pytest.mark.parametrize("volume_kind", ["smooth", "block"])
def test_render_jacobian_pose_gradient_equals_retraversal(method, volume_kind):
    gen = torch.Generator().manual_seed(33)
    vol = smooth_volume(SHAPE) if volume_kind == "smooth" else block_volume()
    affine = diagonal_affine((4.0, 3.5, 5.0), (-18.0, -19.25, -20.0))
    det = warp_drr.Detector(13, 11, sdd=800.0, row_spacing=4.0, col_spacing=4.5)
    drr = warp_drr.DRR(vol, affine, det, method=method)
    T = camera_poses(3, gen)
    w = torch.randn(3, 1, 13, 11, generator=gen, dtype=torch.float64)
    img_j, g_j = render_pose_grad(drr, T, w, "auto")
    img_t, g_t = render_pose_grad(drr, T, w, "traverse")
    assert (img_j > 0).float().mean() > 0.2
    torch.testing.assert_close(img_j, img_t, rtol=0, atol=0)
    torch.testing.assert_close(g_j, g_t, rtol=1e-11, atol=1e-11 * float(g_t.abs().max()))
    assert torch.all(g_j[:, 3] == 0)


def test_render_jacobian_pose_gradient_finite_differences():
    gen = torch.Generator().manual_seed(34)
    vol = smooth_volume(SHAPE)
    affine = diagonal_affine((4.0, 3.5, 5.0), (-18.0, -19.25, -20.0))
    det = warp_drr.Detector(7, 9, sdd=800.0, row_spacing=5.0, col_spacing=5.0)
    drr = warp_drr.DRR(vol, affine, det, check=False)
    T = camera_poses(2, gen)
    w = torch.randn(2, 1, 7, 9, generator=gen, dtype=torch.float64)
    _, grad = render_pose_grad(drr, T, w, "auto")
    h = 1e-6
    for b in range(2):
        for i in range(3):
            for j in range(4):
                plus, minus = T.clone(), T.clone()
                plus[b, i, j] += h
                minus[b, i, j] -= h
                with torch.no_grad():
                    fd = ((w * drr(plus)).sum() - (w * drr(minus)).sum()) / (2 * h)
                assert abs(float(fd) - float(grad[b, i, j])) < 1e-5 * (1 + abs(float(fd))), (b, i, j)


def test_which_backward_runs():
    """Pose gradient only: one traversal (the Jacobian forward). Volume gradient, no grad mode, a Jacobian over
    the memory cap, "traverse", or a labelled render: the plain forward, and a second traversal when asked."""
    gen = torch.Generator().manual_seed(35)
    vol = smooth_volume(SHAPE)
    affine = diagonal_affine((4.0, 3.5, 5.0), (-18.0, -19.25, -20.0))
    det = warp_drr.Detector(6, 5, sdd=800.0, row_spacing=5.0, col_spacing=5.0)
    T = camera_poses(2, gen)

    def run(mode="auto", max_bytes=None, volume_grad=False, **drr_kwargs):
        v = vol.clone().requires_grad_(volume_grad)
        drr = warp_drr.DRR(v, affine, det, **drr_kwargs)
        if volume_grad:
            drr.volume = v  # keep the leaf: DRR stores the volume as a buffer
        Tp = T.clone().requires_grad_()
        with pose_backward(mode, max_bytes), launched_kernels() as names:
            drr(Tp).sum().backward()
        return names

    assert run() == ["render_forward_jacobian"]
    assert run(mode="traverse") == ["render_forward", "render_backward"]
    assert run(max_bytes=2 * 6 * 5 * 12 * 8 - 1) == ["render_forward", "render_backward"]
    assert run(max_bytes=2 * 6 * 5 * 12 * 8) == ["render_forward_jacobian"]
    assert run(volume_grad=True) == ["render_forward", "render_backward"]
    labels = (vol > vol.median()).to(torch.int64)
    assert run(labels=labels) == ["render_labels_forward", "render_labels_backward"]
    drr = warp_drr.DRR(vol, affine, det)
    with torch.no_grad(), launched_kernels() as names:
        drr(T.clone().requires_grad_())
    assert names == ["render_forward"]


def test_jacobian_backward_float32_matches_float64():
    gen = torch.Generator().manual_seed(36)
    vol = smooth_volume((24, 20, 16))
    affine = diagonal_affine((2.0, 2.0, 2.5), (-23.0, -19.0, -18.75))
    det = warp_drr.Detector(16, 16, sdd=800.0, row_spacing=3.0, col_spacing=3.0)
    T = camera_poses(2, gen)
    w = torch.randn(2, 1, 16, 16, generator=gen, dtype=torch.float64)
    _, g64 = render_pose_grad(warp_drr.DRR(vol, affine, det), T, w, "auto")
    _, g32 = render_pose_grad(warp_drr.DRR(vol.float(), affine, det), T.float(), w.float(), "auto")
    torch.testing.assert_close(g32.double(), g64, rtol=0, atol=1e-4 * float(g64.abs().max()))
