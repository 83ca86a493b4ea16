"""DRR module and Detector: conventions made executable (pixel order, axes, project_points, intrinsics)."""

import pytest
import torch

import warp_drr

from .helpers import rotation, smooth_volume


def _scene(method="siddon", size=(20, 16)):
    vol = smooth_volume((16, 18, 14), torch.float32)
    affine = torch.diag(torch.tensor([2.0, 1.5, 2.5, 1.0], dtype=torch.float64))
    affine[:3, 3] = torch.tensor([-15.0, -12.75, -16.25], dtype=torch.float64)
    det = warp_drr.Detector(size[0], size[1], sdd=500.0, row_spacing=3.0, col_spacing=2.5, cx=9.0, cy=8.5)
    return warp_drr.DRR(vol, affine, det, method=method), vol, affine, det


def _pose(angle=0.3, axis=(0.1, 0.05, 1.0), source=(2.0, -1.0, -250.0), dtype=torch.float32):
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = rotation(axis, angle)
    T[:3, 3] = torch.tensor(source, dtype=torch.float64)
    return T.to(dtype)


def _side_view():
    """Camera looking along world +x with image rows along world +z (the volume's fastest memory axis)."""
    T = torch.eye(4)
    # Columns are the camera axes in world: x -> world -y, y (rows) -> world -z, z (view) -> world +x.
    T[:3, :3] = torch.tensor([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    T[:3, 3] = torch.tensor([-250.0, 1.0, -2.0])
    return T


@pytest.mark.parametrize("view", ["front", "side"])
def test_forward_shape_and_rays_follow_the_conventions(view):
    drr, vol, affine, det = _scene()
    if view == "front":
        T = torch.stack([_pose(0.1), _pose(-0.2, source=(0.0, 8.0, -240.0))])
    else:
        T = torch.stack([_side_view(), _side_view() @ _pose(0.1, source=(0.0, 0.0, 0.0))])
    img = drr(T)
    assert img.shape == (2, 1, det.height, det.width) and img.dtype == torch.float32
    assert (img > 0).float().mean() > 0.5  # the volume fills most of the view
    # Rays built by hand from docs/conventions.md.
    rows, cols = torch.meshgrid(torch.arange(det.height), torch.arange(det.width), indexing="ij")
    cam = torch.stack([(cols - det.cx) * det.col_spacing, (rows - det.cy) * det.row_spacing,
                       torch.full(rows.shape, det.sdd)], -1).double()
    for b in range(2):
        Tb = T[b].double()
        targets = cam @ Tb[:3, :3].T + Tb[:3, 3]
        expected = warp_drr.project(vol.double(), affine, Tb[:3, 3].expand_as(targets), targets)
        torch.testing.assert_close(img[b, 0].double(), expected, rtol=1e-5, atol=1e-4)


def test_batch_equals_single_renders():
    drr, *_ = _scene()
    T = torch.stack([_pose(a) for a in (0.0, 0.2, -0.4)])
    batch = drr(T)
    for b in range(3):
        torch.testing.assert_close(batch[b : b + 1], drr(T[b : b + 1]))


def test_columns_follow_camera_x_and_rows_camera_y():
    """A bright blob at camera +x appears to the right (higher column), at camera +y lower (higher row)."""
    affine = torch.eye(4, dtype=torch.float64)
    affine[:3, 3] = -10.0
    det = warp_drr.Detector(41, 41, sdd=400.0, row_spacing=1.0, col_spacing=1.0)
    T = _pose(0.0, source=(0.0, 0.0, -200.0))[None]  # camera axes = world axes, volume centre at depth 200
    peaks = []
    for blob in [(slice(15, 18), slice(9, 12), slice(9, 12)), (slice(9, 12), slice(15, 18), slice(9, 12))]:
        vol = torch.zeros(21, 21, 21)
        vol[blob] = 1.0
        img = warp_drr.DRR(vol, affine, det)(T)[0, 0]
        idx = torch.arange(41, dtype=img.dtype)
        peaks.append((float((img.sum(1) * idx).sum() / img.sum()), float((img.sum(0) * idx).sum() / img.sum())))
    (r1, c1), (r2, c2) = peaks  # centres of mass (row, column)
    assert c1 > 30 and abs(r1 - 20) < 0.01  # x blob (world x = 6 mm, magnified 2x): right of centre, same row
    assert r2 > 30 and abs(c2 - 20) < 0.01  # y blob: below centre, same column


def test_project_points_lands_on_the_rendering_pixel():
    drr, vol, affine, det = _scene()
    T = _pose(0.25, dtype=torch.float64)[None]
    r, c = 5, 11
    cam_point = torch.tensor([(c - det.cx) * det.col_spacing, (r - det.cy) * det.row_spacing, det.sdd],
                             dtype=torch.float64) * 0.6
    world = cam_point @ T[0, :3, :3].T + T[0, :3, 3]
    uv = drr.project_points(T, world[None])
    assert uv.shape == (1, 1, 2)
    torch.testing.assert_close(uv[0, 0], torch.tensor([float(c), float(r)], dtype=torch.float64))
    # (B, N, 3) points, one set per pose
    uv2 = drr.project_points(T.expand(2, 4, 4), world.expand(2, 3, 3))
    assert uv2.shape == (2, 3, 2)


def test_per_pose_intrinsics():
    drr, _, _, det = _scene()
    T = torch.stack([_pose(0.1), _pose(0.3)])
    K = det.K.float().expand(2, 3, 3).clone()
    torch.testing.assert_close(drr(T, K=K), drr(T))
    K[1, 0, 2] += 3.0  # principal point 3 columns right: the image moves 3 columns right
    shifted = drr(T, K=K)
    torch.testing.assert_close(shifted[1, 0, :, 3:], drr(T)[1, 0, :, :-3], rtol=1e-5, atol=1e-4)


def test_detector_K_round_trip_and_fov():
    det = warp_drr.Detector(30, 40, sdd=1020.0, row_spacing=0.8, col_spacing=0.5, cx=19.0, cy=14.0)
    K = det.K
    assert K[0, 0] == pytest.approx(1020.0 / 0.5) and K[1, 1] == pytest.approx(1020.0 / 0.8)
    back = warp_drr.Detector.from_K(K, 30, 40, sdd=1020.0)
    assert back == det
    square = warp_drr.Detector.from_fov(256, 512.0, 1020.0)
    assert square.row_spacing == square.col_spacing == 2.0 and square.cx == 127.5


def test_set_volume_and_float64_poses():
    drr, vol, _, _ = _scene()
    T = _pose(0.2)[None]
    base = drr(T)
    drr.set_volume(vol * 2)
    torch.testing.assert_close(drr(T), 2 * base)
    assert drr(T.double()).dtype == torch.float64


def test_pose_gradient_flows_to_the_pose_tensor():
    drr, *_ = _scene("trilinear")
    T = _pose(0.2)[None].clone().requires_grad_()
    drr(T).mean().backward()
    assert T.grad is not None and torch.isfinite(T.grad).all() and T.grad.abs().sum() > 0


@pytest.mark.parametrize("method", ["siddon", "trilinear"])
def test_render_pose_gradient_matches_project_path_and_finite_differences(method):
    """The in-kernel ray generation's pose gradient equals autograd through rays() + project(), and FD."""
    vol = smooth_volume((12, 14, 10), torch.float64)
    affine = torch.diag(torch.tensor([2.0, 1.5, 2.5, 1.0], dtype=torch.float64))
    affine[:3, 3] = torch.tensor([-11.0, -9.75, -11.25], dtype=torch.float64)
    det = warp_drr.Detector(6, 5, sdd=300.0, row_spacing=6.0, col_spacing=7.0, cx=2.2, cy=2.6)
    drr = warp_drr.DRR(vol, affine, det, method=method, check=False)
    T = torch.stack([_pose(0.2, dtype=torch.float64, source=(1.0, -2.0, -150.0)),
                     _pose(-0.1, dtype=torch.float64, source=(-3.0, 1.0, -140.0))]).requires_grad_()
    w = torch.rand(2, 1, 6, 5, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    (drr(T) * w).sum().backward()
    T2 = T.detach().clone().requires_grad_()
    sources, targets = drr.rays(T2)
    image = warp_drr.project(vol, affine, sources, targets, method=method)
    (image[:, None] * w).sum().backward()
    torch.testing.assert_close(T.grad, T2.grad, rtol=1e-9, atol=1e-9)
    assert torch.autograd.gradcheck(lambda P: drr(P), (T.detach().clone().requires_grad_(),), eps=1e-6,
                                    atol=1e-5, rtol=1e-4)


def test_render_volume_gradient_matches_project_path():
    vol = smooth_volume((12, 14, 10), torch.float64)
    affine = torch.diag(torch.tensor([2.0, 1.5, 2.5, 1.0], dtype=torch.float64))
    affine[:3, 3] = -10.0
    det = warp_drr.Detector(8, 7, sdd=300.0, row_spacing=5.0, col_spacing=5.0)
    drr = warp_drr.DRR(vol, affine, det)
    T = _pose(0.2, dtype=torch.float64, source=(1.0, -2.0, -150.0))[None]
    drr.volume.requires_grad_()
    drr(T).square().sum().backward()
    v = vol.detach().clone().requires_grad_()
    s, t = drr.rays(T)
    warp_drr.project(v, affine, s, t).square().sum().backward()
    torch.testing.assert_close(drr.volume.grad, v.grad)


def test_module_dtype_casts_keep_rendering():
    drr, *_ = _scene()
    T = _pose(0.2)[None]
    expected = drr(T)
    drr.double()  # casts the volume and cached buffers to float64
    torch.testing.assert_close(drr(T.double()).float(), expected, rtol=1e-5, atol=1e-4)
    drr.float()
    torch.testing.assert_close(drr(T), expected)
