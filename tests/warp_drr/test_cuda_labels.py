"""Structure-wise rendering on CUDA: the same channels and gradients as the CPU kernels, and the channels add up
to the single-channel CUDA render."""

import pytest
import torch

import warp_drr

from .test_labels import _poses, _scene

pytestmark = pytest.mark.cuda


@pytest.mark.warp_cpu  # compares with the CPU kernels
@pytest.mark.parametrize("method", warp_drr.METHODS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_cuda_channels_and_gradients_match_cpu(method, dtype):
    vol, labels, affine, det = _scene(dtype)
    channels = [5, 0, 2]
    w = torch.randn(2, 3, 6, 5, dtype=dtype, generator=torch.Generator().manual_seed(3))
    results = {}
    for device in ("cpu", "cuda"):
        drr = warp_drr.DRR(vol.clone().to(device), affine, det, method=method, labels=labels.to(device),
                           channels=channels)
        drr.volume.requires_grad_()
        T = _poses(dtype).to(device).requires_grad_()
        image = drr(T)
        (image * w.to(device)).sum().backward()
        results[device] = [x.detach().cpu() for x in (image, T.grad, drr.volume.grad)]
    tol = dict(rtol=1e-4, atol=1e-4) if dtype == torch.float32 else dict(rtol=1e-10, atol=1e-10)
    for name, cpu, cuda in zip(("image", "pose gradient", "volume gradient"), results["cpu"], results["cuda"]):
        held = tol
        if name == "pose gradient" and dtype == torch.float32:
            # a sum over every pixel's float32 contributions, in another order on each device: held to 1e-4 of
            # the largest entry, as the single-channel CUDA test does (an entry near zero has no relative scale)
            held = dict(rtol=0, atol=1e-4 * float(cpu.abs().max()))
        torch.testing.assert_close(cuda, cpu, **held, msg=lambda m, n=name: f"{n}: {m}")


@pytest.mark.parametrize("method", warp_drr.METHODS)
def test_cuda_channels_add_up_to_the_unlabelled_render(method):
    vol, labels, affine, det = _scene(torch.float32)
    vol, labels = vol.cuda(), labels.cuda()
    T = _poses(torch.float32).cuda()
    image = warp_drr.DRR(vol, affine, det, method=method, labels=labels)(T)
    plain = warp_drr.DRR(vol, affine, det, method=method)(T)
    torch.testing.assert_close(image.sum(dim=1, keepdim=True), plain, rtol=1e-5, atol=1e-5)
