"""CUDA agrees with the CPU kernels and with the pure-torch reference; the CUDA path stays on torch's stream,
needs no host synchronisation, and survives CUDA graph capture with new inputs on replay."""

import math

import pytest
import torch

import warp_drr
from warp_drr._reference import siddon_reference, trilinear_reference

from .helpers import oblique_affine, random_rays, rotation, smooth_volume

pytestmark = pytest.mark.cuda
SHAPE = (20, 24, 18)
REFERENCE = {"siddon": siddon_reference, "trilinear": trilinear_reference}


# The CPU-vs-CUDA comparisons need Warp's CPU backend (its LLVM compiler ships in the same wheel). Where it is
# missing, tests/conftest.py skips them with the reason, and the CUDA results are still checked against the
# pure-torch reference below.
needs_warp_cpu = pytest.mark.warp_cpu


def _rays(dtype, count=500, seed=31):
    gen = torch.Generator().manual_seed(seed)
    affine = oblique_affine()
    vol = torch.rand(SHAPE, generator=gen, dtype=torch.float64).to(dtype)
    s, t = random_rays(affine, SHAPE, count, gen, dtype=dtype)
    return vol, affine, s, t


@needs_warp_cpu
@pytest.mark.parametrize("method", warp_drr.METHODS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_forward_cpu_equals_cuda(method, dtype):
    vol, affine, s, t = _rays(dtype)
    cpu = warp_drr.project(vol, affine, s, t, method=method)
    gpu = warp_drr.project(vol.cuda(), affine, s.cuda(), t.cuda(), method=method)
    rtol = 1e-5 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(gpu.cpu(), cpu, rtol=rtol, atol=rtol * float(cpu.abs().max()))


@pytest.mark.parametrize("method", warp_drr.METHODS)
def test_cuda_equals_reference(method):
    """Independent of Warp's CPU backend: float64 CUDA renders match the pure-torch twin written from the math."""
    vol, affine, s, t = _rays(torch.float64, count=300)
    ref = REFERENCE[method](vol, affine, s, t)
    gpu = warp_drr.project(vol.cuda(), affine, s.cuda(), t.cuda(), method=method).cpu()
    torch.testing.assert_close(gpu, ref, rtol=1e-9, atol=1e-9 * float(ref.abs().max()))


@needs_warp_cpu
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


@needs_warp_cpu
def test_half_storage_on_cuda():
    vol, affine, s, t = _rays(torch.float32)
    a = warp_drr.project(vol.half().cuda(), affine, s.cuda(), t.cuda())
    b = warp_drr.project(vol.half().float(), affine, s, t)
    torch.testing.assert_close(a.cpu(), b, rtol=1e-5, atol=1e-4)


def _drr(device, method="siddon", dtype=torch.float32):
    vol = smooth_volume((32, 32, 32), dtype)
    affine = torch.diag(torch.tensor([2.0, 2.0, 2.0, 1.0], dtype=torch.float64))
    affine[:3, 3] = -31.0
    det = warp_drr.Detector(48, 40, sdd=600.0, row_spacing=3.0, col_spacing=3.0)
    return warp_drr.DRR(vol, affine, det, method=method, check=False).to(device)


def _looking_along(axis: int, offset_mm: float = 0.0, dtype=torch.float32) -> torch.Tensor:
    """A pose whose rays run along world (= volume) ``axis``, the source 300 mm before the volume's centre, and
    a small roll so no ray is exactly parallel to a voxel plane. Covers each lane order of the kernel."""
    z = torch.zeros(3, dtype=torch.float64)
    z[axis] = 1.0
    x = torch.zeros(3, dtype=torch.float64)
    x[(axis + 1) % 3] = 1.0
    R = torch.stack([x, torch.linalg.cross(z, x), z], dim=1)  # columns: camera x, y, z in world
    R = rotation(z, 0.03) @ rotation(x, 0.02) @ R
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = R
    T[:3, 3] = -300.0 * z + offset_mm * x
    return T.to(dtype)


def _poses(device, dtype=torch.float32):
    """Six poses: rays along each volume axis, each at two in-plane offsets."""
    return torch.stack([_looking_along(a, off, dtype) for a in range(3) for off in (-4.0, 5.0)]).to(device)


@needs_warp_cpu
@pytest.mark.parametrize("method", warp_drr.METHODS)
def test_drr_module_cpu_equals_cuda_and_pose_grads(method):
    T = _poses("cpu").requires_grad_()
    cpu_drr, gpu_drr = _drr("cpu", method), _drr("cuda", method)
    img = cpu_drr(T)
    img.square().mean().backward()
    Tg = T.detach().cuda().requires_grad_()
    img_g = gpu_drr(Tg)
    img_g.square().mean().backward()
    torch.testing.assert_close(img_g.cpu(), img.detach(), rtol=1e-5, atol=1e-5 * float(img.detach().abs().max()))
    # float32: both devices trace the same rays with the same float32 steps; they differ by the rounding of
    # fused multiply-adds (CUDA contracts them, LLVM on the CPU may not) and by the order in which the H*W
    # per-pixel terms are summed into each pose entry. 1e-4 of the largest entry covers that; a wrong ray or lane
    # order changes the gradient at the 1e-1 level. float64 below is held to 1e-9.
    scale = float(T.grad.abs().max())
    torch.testing.assert_close(Tg.grad.cpu(), T.grad, rtol=1e-4, atol=1e-4 * scale)


@needs_warp_cpu
@pytest.mark.parametrize("method", warp_drr.METHODS)
def test_drr_module_cpu_equals_cuda_float64(method):
    T = _poses("cpu", torch.float64).requires_grad_()
    cpu_drr, gpu_drr = _drr("cpu", method, torch.float64), _drr("cuda", method, torch.float64)
    img = cpu_drr(T)
    img.square().mean().backward()
    Tg = T.detach().cuda().requires_grad_()
    img_g = gpu_drr(Tg)
    img_g.square().mean().backward()
    torch.testing.assert_close(img_g.cpu(), img.detach(), rtol=1e-10, atol=1e-10 * float(img.detach().abs().max()))
    scale = float(T.grad.abs().max())
    torch.testing.assert_close(Tg.grad.cpu(), T.grad, rtol=1e-9, atol=1e-9 * scale)


@pytest.mark.parametrize("method", warp_drr.METHODS)
def test_drr_module_cuda_equals_reference_along_each_axis(method):
    """The module's in-kernel rays, in every lane order, against the reference on the module's own rays."""
    drr = _drr("cuda", method, torch.float64)
    T = _poses("cuda", torch.float64)
    img = drr(T).cpu()
    s, t = drr.rays(T)
    kwargs = {"samples_per_voxel": drr.samples_per_voxel} if method == "trilinear" else {}
    ref = REFERENCE[method](drr.volume.cpu(), drr.affine.cpu(), s.cpu(), t.cpu(), **kwargs)
    torch.testing.assert_close(img[:, 0], ref, rtol=1e-9, atol=1e-9 * float(ref.abs().max()))
    assert bool((img.amax(dim=(1, 2, 3)) > 1.0).all()), "some view missed the volume"


def test_nondefault_stream_matches_default_stream_without_host_sync():
    drr = _drr("cuda")
    T = _poses("cuda").requires_grad_()
    expected = drr(T)
    expected.mean().backward()
    expected_grad, T.grad = T.grad.clone(), None
    torch.cuda.synchronize()

    stream = torch.cuda.Stream()
    stream.wait_stream(torch.cuda.current_stream())
    torch.cuda.set_sync_debug_mode("error")  # any torch-side host sync in the render raises
    try:
        with torch.cuda.stream(stream):
            img = drr(T)
            img.mean().backward()
            snapshot = img.detach().clone()
    finally:
        torch.cuda.set_sync_debug_mode("default")
    stream.synchronize()  # only that stream's own sync: the results must be complete on it
    torch.testing.assert_close(snapshot, expected.detach(), rtol=0, atol=0)
    torch.testing.assert_close(T.grad, expected_grad, rtol=0, atol=0)


def test_cuda_graph_capture_replays_with_new_poses():
    drr = _drr("cuda")
    captured, fresh = _poses("cuda"), _poses("cuda")
    fresh[:, :3, 3] += torch.tensor([3.0, -2.0, 7.0], device="cuda")  # new poses after capture
    fresh[:, :3, :3] = rotation((0.2, 1.0, -0.3), 0.05).float().cuda() @ fresh[:, :3, :3]
    expected = drr(fresh)
    static_T = captured.clone()
    g = torch.cuda.CUDAGraph()
    stream = torch.cuda.Stream()
    stream.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(stream):
        drr(static_T)  # warm-up outside capture (compiles the kernel)
    torch.cuda.current_stream().wait_stream(stream)
    with torch.cuda.graph(g):
        static_out = drr(static_T)
    g.replay()
    torch.cuda.synchronize()
    torch.testing.assert_close(static_out, drr(captured))
    static_T.copy_(fresh)
    g.replay()
    torch.cuda.synchronize()
    assert not torch.allclose(static_out, drr(captured)), "the replay ignored the new poses"
    torch.testing.assert_close(static_out, expected)


def test_cuda_graph_capture_of_forward_and_backward():
    drr = _drr("cuda")
    captured, fresh = _poses("cuda"), _poses("cuda")
    fresh[:, 0, 3] += 6.0
    ref_T = fresh.clone().requires_grad_()
    drr(ref_T).square().mean().backward()
    static_T = captured.clone().requires_grad_()
    stream = torch.cuda.Stream()
    stream.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(stream):
        for _ in range(2):  # warm-up: kernels compiled, autograd buffers allocated
            static_T.grad = None
            drr(static_T).square().mean().backward()
    torch.cuda.current_stream().wait_stream(stream)
    g = torch.cuda.CUDAGraph()
    static_T.grad = None
    with torch.cuda.graph(g):
        drr(static_T).square().mean().backward()
    with torch.no_grad():
        static_T.copy_(fresh)
    g.replay()
    torch.cuda.synchronize()
    scale = float(ref_T.grad.abs().max())
    assert math.isfinite(scale) and scale > 0
    torch.testing.assert_close(static_T.grad, ref_T.grad, rtol=1e-5, atol=1e-5 * scale)
