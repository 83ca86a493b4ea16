"""CUDA side of the state fixes: no host synchronisation in project(), nothing allocated lazily inside a graph
capture, derived geometry and casts on the device, determinism honoured."""

import pytest
import torch

import warp_drr

from .helpers import oblique_affine, random_rays, smooth_volume

pytestmark = pytest.mark.cuda
SHAPE = (20, 24, 18)


def _rays(count=512, seed=5):
    gen = torch.Generator().manual_seed(seed)
    affine = oblique_affine()
    s, t = random_rays(affine, SHAPE, count, gen, dtype=torch.float32)
    return smooth_volume(SHAPE, torch.float32), affine, s, t


def _drr(device="cuda", affine=None):
    vol = smooth_volume((32, 32, 32), torch.float32)
    if affine is None:
        affine = torch.diag(torch.tensor([2.0, 2.0, 2.0, 1.0], dtype=torch.float64))
        affine[:3, 3] = -31.0
    det = warp_drr.Detector(48, 40, sdd=600.0, row_spacing=3.0, col_spacing=3.0)
    return warp_drr.DRR(vol, affine, det, check=False).to(device)


def _poses(batch, device="cuda"):
    T = torch.eye(4).repeat(batch, 1, 1)
    T[:, 2, 3] = -300.0
    T[:, 0, 3] = torch.linspace(-5, 5, batch)
    return T.to(device)


@pytest.mark.warp_cpu  # compares with the CPU kernels
@pytest.mark.parametrize("affine_device", ["cpu", "cuda"])
def test_project_with_check_false_does_not_synchronise(affine_device):
    vol, affine, s, t = _rays()
    vol, s, t = vol.cuda(), s.cuda(), t.cuda()
    affine = affine.to(affine_device)
    expected = warp_drr.project(vol, affine, s, t)  # first call: compiles, caches the inverse on the device
    torch.cuda.synchronize()
    torch.cuda.set_sync_debug_mode("error")
    try:
        out = [warp_drr.project(vol, affine, s, t, check=False) for _ in range(3)]
    finally:
        torch.cuda.set_sync_debug_mode("default")
    torch.cuda.synchronize()
    for o in out:
        torch.testing.assert_close(o, expected)
    cpu = warp_drr.project(vol.cpu(), affine.cpu(), s.cpu(), t.cpu())
    torch.testing.assert_close(expected.cpu(), cpu, rtol=1e-5, atol=1e-5 * float(cpu.abs().max()))


def test_forward_inside_a_first_capture_allocates_only_its_output():
    """Nothing is created lazily on first use (it would land in the graph's private pool): a forward captured
    with every lazy cache emptied allocates exactly its image."""
    from warp_drr import _autograd

    drr = _drr()
    static_T = _poses(1)
    stream = torch.cuda.Stream()
    stream.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(stream):
        drr(static_T)  # compiles the kernels and derives the module's geometry (documented warm-up)
    torch.cuda.current_stream().wait_stream(stream)
    torch.cuda.synchronize()
    for name in ("_dummies",):  # lazily filled per-device state of earlier versions
        getattr(_autograd, name, {}).clear()
    g = torch.cuda.CUDAGraph()
    with torch.cuda.graph(g):
        before = torch.cuda.memory_allocated()
        static_out = drr(static_T)
        grown = torch.cuda.memory_allocated() - before
    image_bytes = static_out.numel() * static_out.element_size()  # 48 * 40 * 4 = 7680: a multiple of 512
    assert grown == image_bytes
    T2 = _poses(1)
    T2[:, 1, 3] = 7.0
    static_T.copy_(T2)
    g.replay()
    torch.cuda.synchronize()
    torch.testing.assert_close(static_out, drr(T2))


@pytest.mark.warp_cpu  # compares with the CPU kernels
def test_load_state_dict_and_half_cast_on_cuda():
    a = _drr()
    moved = torch.diag(torch.tensor([1.7, 2.1, 1.9, 1.0], dtype=torch.float64))
    moved[:3, 3] = torch.tensor([-20.0, -35.0, -28.0], dtype=torch.float64)
    b = _drr(affine=moved)
    T = _poses(2)
    a.load_state_dict(b.state_dict())
    torch.testing.assert_close(a(T), b(T))
    a.half()
    assert a.affine.dtype == torch.float64 and a.affine.device.type == "cuda" and a.volume.dtype == torch.float16
    ref = warp_drr.DRR(a.volume.cpu(), moved, a.detector)
    torch.testing.assert_close(a(T).cpu(), ref(T.cpu()), rtol=1e-5, atol=1e-4)


def test_deterministic_algorithms_refuse_the_cuda_volume_gradient_only():
    drr = _drr()
    T = _poses(2).requires_grad_()
    previous = torch.are_deterministic_algorithms_enabled()
    torch.use_deterministic_algorithms(True)
    try:
        drr(T).mean().backward()  # pose gradient: per-ray buffers reduced by torch, deterministic
        assert torch.isfinite(T.grad).all()
        drr.volume.requires_grad_()
        with pytest.raises(RuntimeError, match="use_deterministic_algorithms"):
            drr(T.detach()).mean().backward()
    finally:
        torch.use_deterministic_algorithms(previous)
        drr.volume.requires_grad_(False)


def test_half_volume_gradient_overflow_raises_on_cuda():
    drr = _drr().half()
    drr.volume.requires_grad_()
    with pytest.raises(FloatingPointError, match="float16"):
        (drr(_poses(1)) * 1e6).sum().backward()
