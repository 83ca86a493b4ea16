"""CPU and CUDA agree; the CUDA path stays on torch's stream and needs no host synchronisation."""

import pytest
import torch

import warp_drr

from .helpers import oblique_affine, random_rays, smooth_volume

pytestmark = pytest.mark.cuda
SHAPE = (20, 24, 18)


def _rays(dtype, count=500, seed=31):
    gen = torch.Generator().manual_seed(seed)
    affine = oblique_affine()
    vol = torch.rand(SHAPE, generator=gen, dtype=torch.float64).to(dtype)
    s, t = random_rays(affine, SHAPE, count, gen, dtype=dtype)
    return vol, affine, s, t


@pytest.mark.parametrize("method", warp_drr.METHODS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_forward_cpu_equals_cuda(method, dtype):
    vol, affine, s, t = _rays(dtype)
    cpu = warp_drr.project(vol, affine, s, t, method=method)
    gpu = warp_drr.project(vol.cuda(), affine, s.cuda(), t.cuda(), method=method)
    rtol = 1e-5 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(gpu.cpu(), cpu, rtol=rtol, atol=rtol * float(cpu.abs().max()))


@pytest.mark.parametrize("method", warp_drr.METHODS)
def test_gradients_cpu_equals_cuda(method):
    vol, affine, s, t = _rays(torch.float64, count=200)
    vol = smooth_volume(SHAPE)
    w = torch.rand(200, dtype=torch.float64)
    out = {}
    for device in ("cpu", "cuda"):
        v, ss, tt = (x.to(device).clone().requires_grad_() for x in (vol, s, t))
        (warp_drr.project(v, affine, ss, tt, method=method) * w.to(device)).sum().backward()
        out[device] = [x.grad.cpu() for x in (v, ss, tt)]
    for a, b in zip(out["cpu"], out["cuda"]):
        torch.testing.assert_close(b, a, rtol=1e-9, atol=1e-9 * float(a.abs().max()))


def test_half_storage_on_cuda():
    vol, affine, s, t = _rays(torch.float32)
    a = warp_drr.project(vol.half().cuda(), affine, s.cuda(), t.cuda())
    b = warp_drr.project(vol.half().float(), affine, s, t)
    torch.testing.assert_close(a.cpu(), b, rtol=1e-5, atol=1e-4)


def _drr(device, method="siddon"):
    vol = smooth_volume((32, 32, 32), torch.float32)
    affine = torch.diag(torch.tensor([2.0, 2.0, 2.0, 1.0], dtype=torch.float64))
    affine[:3, 3] = -31.0
    det = warp_drr.Detector(48, 40, sdd=600.0, row_spacing=3.0, col_spacing=3.0)
    return warp_drr.DRR(vol, affine, det, method=method, check=False).to(device)


def _poses(batch, device):
    T = torch.eye(4).repeat(batch, 1, 1)
    T[:, 2, 3] = -300.0
    T[:, 0, 3] = torch.linspace(-5, 5, batch)
    return T.to(device)


@pytest.mark.parametrize("method", warp_drr.METHODS)
def test_drr_module_cpu_equals_cuda_and_pose_grads(method):
    T = _poses(3, "cpu").requires_grad_()
    cpu_drr, gpu_drr = _drr("cpu", method), _drr("cuda", method)
    img = cpu_drr(T)
    img.square().mean().backward()
    Tg = T.detach().cuda().requires_grad_()
    img_g = gpu_drr(Tg)
    img_g.square().mean().backward()
    torch.testing.assert_close(img_g.cpu(), img.detach(), rtol=1e-5, atol=1e-4)
    torch.testing.assert_close(Tg.grad.cpu(), T.grad, rtol=1e-3, atol=1e-5)


def test_no_host_sync_with_check_false_and_nondefault_stream():
    drr = _drr("cuda")
    T = _poses(4, "cuda").requires_grad_()
    expected = drr(T).detach()
    stream = torch.cuda.Stream()
    stream.wait_stream(torch.cuda.current_stream())
    torch.cuda.set_sync_debug_mode("error")
    try:
        with torch.cuda.stream(stream):
            img = drr(T)
            img.mean().backward()
    finally:
        torch.cuda.set_sync_debug_mode("default")
    torch.cuda.current_stream().wait_stream(stream)
    torch.cuda.synchronize()
    torch.testing.assert_close(img.detach(), expected)
    assert torch.isfinite(T.grad).all()


def test_cuda_graph_capture_of_forward():
    drr = _drr("cuda")
    T = _poses(2, "cuda")
    expected = drr(T)
    static_T = T.clone()
    g = torch.cuda.CUDAGraph()
    stream = torch.cuda.Stream()
    stream.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(stream):
        drr(static_T)  # warm-up outside capture (compiles, allocates dummies)
    torch.cuda.current_stream().wait_stream(stream)
    with torch.cuda.graph(g):
        static_out = drr(static_T)
    static_T.copy_(T)
    g.replay()
    torch.cuda.synchronize()
    torch.testing.assert_close(static_out, expected)
