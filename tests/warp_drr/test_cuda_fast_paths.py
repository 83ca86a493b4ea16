"""CUDA side of the fast paths: the Jacobian pose backward, pixel tiles, 16-bit storage and recorded launches agree
with the CPU kernels and with the re-traversing adjoint, also inside a captured CUDA graph."""

import pytest
import torch

import warp_drr
from warp_drr import _checks

from .helpers import smooth_volume
from .test_cuda import _poses, needs_warp_cpu
from .test_jacobian_backward import block_volume, launched_kernels, pose_backward

pytestmark = pytest.mark.cuda


def pixel_tile(tile: int):
    return warp_drr.settings.override(cuda_pixel_tile=tile)


def _drr(vol, method="siddon", height=37, width=29, **kwargs):
    affine = torch.diag(torch.tensor([2.0, 2.0, 2.0, 1.0], dtype=torch.float64))
    affine[:3, 3] = -(torch.tensor(vol.shape, dtype=torch.float64) - 1.0)
    det = warp_drr.Detector(height, width, sdd=600.0, row_spacing=3.0, col_spacing=3.3)
    return warp_drr.DRR(vol, affine, det, method=method, **kwargs)


def _render_grad(drr, T, w, mode="auto"):
    with pose_backward(mode):
        Tp = T.clone().requires_grad_()
        img = drr(Tp)
        (img * w).sum().backward()
    return img.detach(), Tp.grad


@needs_warp_cpu
@pytest.mark.parametrize("method", warp_drr.METHODS)
@pytest.mark.parametrize("volume_kind", ["smooth", "block"])
def test_jacobian_pose_backward_cuda_equals_cpu_and_retraversal(method, volume_kind):
    vol = smooth_volume((20, 24, 18)) if volume_kind == "smooth" else block_volume((20, 24, 18))
    T = _poses("cpu", torch.float64)
    w = torch.rand(T.shape[0], 1, 37, 29, dtype=torch.float64, generator=torch.Generator().manual_seed(5))
    img_cpu, g_cpu = _render_grad(_drr(vol, method), T, w)
    drr = _drr(vol, method).cuda()
    with launched_kernels() as names:
        img_j, g_j = _render_grad(drr, T.cuda(), w.cuda())
    assert names == ["render_forward_jacobian"]
    img_t, g_t = _render_grad(drr, T.cuda(), w.cuda(), "traverse")
    scale = float(g_cpu.abs().max())
    torch.testing.assert_close(img_j.cpu(), img_cpu, rtol=1e-10, atol=1e-10 * float(img_cpu.abs().max()))
    torch.testing.assert_close(g_j.cpu(), g_cpu, rtol=1e-9, atol=1e-9 * scale)
    torch.testing.assert_close(g_j, g_t, rtol=1e-9, atol=1e-9 * scale)


@pytest.mark.parametrize("tile", [8, 16])
@pytest.mark.parametrize("method", warp_drr.METHODS)
def test_pixel_tiles_give_the_row_mapping_results(tile, method):
    """Same images and gradients whatever the thread mapping, on sizes that are not multiples of the tile."""
    vol = smooth_volume((20, 24, 18)).float().cuda()
    drr = _drr(vol, method)
    T = _poses("cuda")
    w = torch.rand(T.shape[0], 1, 37, 29, device="cuda")
    with pixel_tile(0):
        rows = [_render_grad(drr, T, w, mode) for mode in ("auto", "traverse")]
        labelled = _drr(vol, method, labels=(vol > 0.6).to(torch.int32))
        lab_rows = labelled(T)
    with pixel_tile(tile):
        tiles = [_render_grad(drr, T, w, mode) for mode in ("auto", "traverse")]
        lab_tiles = labelled(T)
    for (img_r, g_r), (img_t, g_t) in zip(rows, tiles):
        torch.testing.assert_close(img_t, img_r, rtol=0, atol=0)
        torch.testing.assert_close(g_t, g_r, rtol=1e-5, atol=1e-5 * float(g_r.abs().max()))
    torch.testing.assert_close(lab_tiles, lab_rows, rtol=0, atol=0)


@needs_warp_cpu
@pytest.mark.parametrize("dtype", [d for d in (torch.float16, torch.bfloat16) if d in _checks.VOLUME_DTYPES])
def test_16_bit_storage_cuda_equals_cpu(dtype):
    """16-bit storage read the same on both devices: float64 rays agree to float64 rounding, images and
    gradients; float32 rays agree in the images.

    The float32 pose gradient is not compared: these poses look along the volume's axes, so rays pass within
    float32 rounding of voxel edges, where a line integral's derivative jumps (its chord lengths have kinks),
    and each device's rounding picks its own side. The CPU alone shows it: its float32 and float64 gradients
    differ there by up to 1.6e-3 of the largest entry."""
    vol = smooth_volume((20, 24, 18)).float().to(dtype)
    T = _poses("cpu", torch.float64)
    w = torch.rand(T.shape[0], 1, 37, 29, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    img_cpu, g_cpu = _render_grad(_drr(vol), T, w)
    img_gpu, g_gpu = _render_grad(_drr(vol).cuda(), T.cuda(), w.cuda())
    torch.testing.assert_close(img_gpu.cpu(), img_cpu, rtol=1e-10, atol=1e-10 * float(img_cpu.abs().max()))
    torch.testing.assert_close(g_gpu.cpu(), g_cpu, rtol=1e-9, atol=1e-9 * float(g_cpu.abs().max()))
    img32_cpu = _drr(vol)(T.float())
    img32_gpu = _drr(vol).cuda()(T.float().cuda())
    torch.testing.assert_close(img32_gpu.cpu(), img32_cpu, rtol=1e-5, atol=1e-5 * float(img32_cpu.abs().max()))


def test_jacobian_backward_inside_a_cuda_graph_with_new_poses():
    """The registration pattern: render, loss, pose backward captured once, replayed on new poses."""
    drr = _drr(smooth_volume((20, 24, 18)).float().cuda(), check=False)
    captured, fresh = _poses("cuda"), _poses("cuda")
    fresh[:, :3, 3] += torch.tensor([2.0, -3.0, 4.0], device="cuda")
    target = torch.rand(captured.shape[0], 1, 37, 29, device="cuda")
    ref_T = fresh.clone().requires_grad_()
    (drr(ref_T) - target).square().mean().backward()
    static_T = captured.clone().requires_grad_()
    stream = torch.cuda.Stream()
    stream.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(stream):
        for _ in range(2):
            static_T.grad = None
            (drr(static_T) - target).square().mean().backward()
    torch.cuda.current_stream().wait_stream(stream)
    graph = torch.cuda.CUDAGraph()
    static_T.grad = None
    with launched_kernels() as names, torch.cuda.graph(graph):
        (drr(static_T) - target).square().mean().backward()
    assert names == ["render_forward_jacobian"]
    with torch.no_grad():
        static_T.copy_(fresh)
    graph.replay()
    torch.cuda.synchronize()
    scale = float(ref_T.grad.abs().max())
    torch.testing.assert_close(static_T.grad, ref_T.grad, rtol=1e-5, atol=1e-5 * scale)


def test_recorded_launches_follow_new_arguments_on_cuda():
    """Two modules of different volumes and detectors share the kernels: alternating calls re-pack what changed."""
    a = _drr(smooth_volume((20, 24, 18)).float().cuda(), height=16, width=12)
    b = _drr(torch.rand(12, 10, 14, device="cuda"), height=9, width=21)
    T = _poses("cuda")
    first = [a(T).clone(), b(T[:2]).clone()]
    for _ in range(3):
        torch.testing.assert_close(b(T[:2]), first[1], rtol=0, atol=0)
        torch.testing.assert_close(a(T), first[0], rtol=0, atol=0)
    fresh_a = _drr(a.volume.clone(), height=16, width=12)
    torch.testing.assert_close(fresh_a(T), first[0], rtol=0, atol=0)
