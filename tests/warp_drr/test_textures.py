"""Volumes read through Warp's 3D textures: every path gives the array path's images and gradients (Siddon and
exact trilinear read exact texels), the layout is chosen as documented, textures follow their tensors, and the
hardware-filtered ``trilinear_texture`` is what it says. On the CPU Warp samples textures in software, so the
same kernels run here as on a GPU; the CUDA twins of these checks are at the end (``cuda`` marker)."""

import gc

import pytest
import torch

import warp_drr
from warp_drr import _textures, settings
from warp_drr._runtime import launches_seen

from .helpers import oblique_affine, random_rays, rotation

SHAPE = (14, 11, 9)
needs_textures = pytest.mark.skipif(not _textures.textures_available(), reason="this Warp has no 3D textures")
pytestmark = needs_textures


def _scene(dtype=torch.float32, storage=torch.float32, count=400, seed=3):
    gen = torch.Generator().manual_seed(seed)
    affine = oblique_affine()
    vol = (torch.rand(SHAPE, generator=gen, dtype=torch.float64) + 0.1).to(storage)
    s, t = random_rays(affine, SHAPE, count, gen, dtype=dtype)
    return vol, affine, s, t


def _poses_facing_the_volume(affine, batch=1, dtype=torch.float32, device="cpu"):
    """``(batch, 4, 4)`` poses with the source 150 mm before the volume centre, looking along +z."""
    centre = affine[:3, :3] @ (torch.tensor(SHAPE, dtype=torch.float64) - 1) / 2 + affine[:3, 3]
    T = torch.eye(4, dtype=torch.float64).repeat(batch, 1, 1)
    T[:, :3, 3] = centre - torch.tensor([0.0, 0.0, 150.0], dtype=torch.float64)
    return T.to(device=device, dtype=dtype)


def _project_with_grads(vol, affine, s, t, method, reads, **knobs):
    """(values, d/ds, d/dt of sum(values²), the layouts the kernels read) under ``volume_reads=reads``."""
    ss, tt = s.clone().requires_grad_(), t.clone().requires_grad_()
    with settings.override(volume_reads=reads, **knobs), launches_seen(layouts=True) as seen:
        out = warp_drr.project(vol, affine, ss, tt, method=method)
        out.square().sum().backward()
    return out.detach(), ss.grad, tt.grad, {layout for _, layout in seen}


def _assert_rel(a, b, rtol):
    scale = float(b.abs().max())
    assert float((a - b).abs().max()) <= rtol * scale, (float((a - b).abs().max()), scale)


@pytest.mark.parametrize("method", warp_drr.METHODS)
@pytest.mark.parametrize("pose_backward", ["auto", "traverse"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_texture_reads_equal_array_reads(method, pose_backward, dtype):
    """The issue's exactness bar: texture and array paths agree to 1e-6 relative (they read the same values, so
    here they agree to the last bit but for the compiler's choices), forward, Jacobian and re-traversing
    backward, float32 and float64 rays through a float32 volume."""
    vol, affine, s, t = _scene(dtype)
    array = _project_with_grads(vol, affine, s, t, method, "array", pose_backward=pose_backward)
    texture = _project_with_grads(vol, affine, s, t, method, "texture", pose_backward=pose_backward)
    assert array[3] == {"array"} and texture[3] == {"texture"}
    for a, b in zip(texture[:3], array[:3]):
        _assert_rel(a, b, 1e-6)


def test_half_volume_reads_its_float16_texels_exactly():
    vol, affine, s, t = _scene(storage=torch.float16)
    array = _project_with_grads(vol, affine, s, t, "siddon", "array")
    texture = _project_with_grads(vol, affine, s, t, "siddon", "texture")
    assert texture[3] == {"texture"}
    for a, b in zip(texture[:3], array[:3]):
        _assert_rel(a, b, 1e-6)


def test_drr_renders_and_labels_through_a_texture_equal_the_array():
    vol, affine, _, _ = _scene()
    labels = (torch.arange(vol.numel()).reshape(SHAPE) % 3).to(torch.int32)
    det = warp_drr.Detector(height=12, width=10, sdd=300.0, row_spacing=3.0, col_spacing=3.0)
    centre = affine[:3, :3] @ (torch.tensor(SHAPE, dtype=torch.float64) - 1) / 2 + affine[:3, 3]
    T = torch.eye(4, dtype=torch.float64).repeat(3, 1, 1)
    for b in range(3):
        T[b, :3, :3] = rotation((0.2, 1.0, 0.1 * b), 0.4 * b)
        T[b, :3, 3] = centre - T[b, :3, :3] @ torch.tensor([0.0, 0.0, 150.0], dtype=torch.float64)
    T = T.float()
    for module in (warp_drr.DRR(vol, affine, det), warp_drr.DRR(vol, affine, det, labels=labels)):
        images = {}
        for reads in ("array", "texture"):
            pose = T.clone().requires_grad_()
            with settings.override(volume_reads=reads), launches_seen(layouts=True) as seen:
                img = module(pose)
                img.square().sum().backward()
            assert {layout for _, layout in seen} == {reads}
            assert float(img.amax()) > 0 and float(pose.grad.abs().amax()) > 0  # the rays cross the volume
            images[reads] = (img.detach(), pose.grad)
        for a, b in zip(images["texture"], images["array"]):
            _assert_rel(a, b, 1e-6)


def test_volume_gradient_reads_the_array_and_auto_reads_the_array():
    vol, affine, s, t = _scene()
    v = vol.clone().requires_grad_()
    with settings.override(volume_reads="texture"), launches_seen(layouts=True) as seen:
        warp_drr.project(v, affine, s, t).sum().backward()
    assert {layout for _, layout in seen} == {"array"}  # textures hold values, not gradients
    assert v.grad is not None and float(v.grad.abs().sum()) > 0
    with launches_seen(layouts=True) as seen:  # auto reads the array
        warp_drr.project(vol, affine, s, t)
    assert {layout for _, layout in seen} == {"array"}


def test_texture_follows_in_place_edits_and_dies_with_its_tensor():
    vol, affine, s, t = _scene()
    with settings.override(volume_reads="texture"):
        before = warp_drr.project(vol, affine, s, t)
        held = _textures.cached_textures()
        vol.mul_(2.0)  # a new version: the next read makes a new texture
        after = warp_drr.project(vol, affine, s, t)
    _assert_rel(after, 2.0 * before, 1e-6)
    assert held >= 1
    del vol
    gc.collect()
    assert _textures.cached_textures() == held - 1


def test_volumes_textures_cannot_hold_read_the_array():
    vol, affine, s, t = _scene(dtype=torch.float64, storage=torch.float64)
    with settings.override(volume_reads="texture"), launches_seen(layouts=True) as seen:
        warp_drr.project(vol, affine, s, t)
    assert {layout for _, layout in seen} == {"array"}  # no float64 texels


def test_trilinear_texture_matches_trilinear_on_the_cpu_and_refuses_what_it_cannot_do():
    """Warp's CPU sampler interpolates with full-precision weights, so here the method equals exact trilinear to
    rounding; on a GPU its weights are 8-bit (bounded under the cuda marker below)."""
    vol, affine, s, t = _scene()
    exact = _project_with_grads(vol, affine, s, t, "trilinear", "auto")
    hw = _project_with_grads(vol, affine, s, t, "trilinear_texture", "array")  # the method overrides volume_reads
    assert hw[3] == {"texture_linear"}
    for a, b in zip(hw[:3], exact[:3]):
        _assert_rel(a, b, 1e-5)
    with pytest.raises(ValueError, match="volume's gradient"):
        warp_drr.project(vol.clone().requires_grad_(), affine, s, t, method="trilinear_texture")
    with pytest.raises(ValueError, match="float32 or float16 texels"):
        warp_drr.project(vol.double(), affine, s.double(), t.double(), method="trilinear_texture")
    with pytest.raises(ValueError, match="trilinear_texture"):
        warp_drr.project(vol, affine, s, t, method="texture")


def test_trilinear_texture_labelled_renders_are_exact_trilinears():
    vol, affine, _, _ = _scene()
    labels = (torch.arange(vol.numel()).reshape(SHAPE) % 2).to(torch.int32)
    det = warp_drr.Detector(height=8, width=8, sdd=300.0, row_spacing=3.0, col_spacing=3.0)
    T = _poses_facing_the_volume(affine)
    images = {}
    for method in ("trilinear", "trilinear_texture"):
        with launches_seen(layouts=True) as seen:
            images[method] = warp_drr.DRR(vol, affine, det, method=method, labels=labels)(T)
        images[method + "/layouts"] = {layout for _, layout in seen}
    assert images["trilinear_texture/layouts"] == {"texture_linear"}
    assert float(images["trilinear"].amax()) > 0
    _assert_rel(images["trilinear_texture"], images["trilinear"], 1e-6)


def test_volume_reads_knob_is_validated():
    with pytest.raises(ValueError, match="volume_reads"):
        with settings.override(volume_reads="textures"):
            pass


# ----------------------------------------------------------------------------------------------------------------
# CUDA: the same bars on the GPU's texture units, and the hardware filter's error
# ----------------------------------------------------------------------------------------------------------------


@pytest.mark.cuda
@pytest.mark.parametrize("method", warp_drr.METHODS)
@pytest.mark.parametrize("pose_backward", ["auto", "traverse"])
def test_cuda_texture_reads_equal_array_reads(method, pose_backward):
    vol, affine, s, t = _scene()
    vol, s, t = vol.cuda(), s.cuda(), t.cuda()
    array = _project_with_grads(vol, affine, s, t, method, "auto", pose_backward=pose_backward)
    texture = _project_with_grads(vol, affine, s, t, method, "texture", pose_backward=pose_backward)
    assert array[3] == {"array"} and texture[3] == {"texture"}  # auto reads the array (faster where measured)
    for a, b in zip(texture[:3], array[:3]):
        _assert_rel(a, b, 1e-6)


@pytest.mark.cuda
def test_cuda_hardware_filter_error_is_bounded_by_its_8_bit_weights():
    """Each hardware sample is off the exact interpolant by at most the weight quantum (1/256) times the local
    contrast, per axis: over a ray the relative error of the integral of a [0.1, 1.1] volume stays well under
    3 x 1/256 x contrast / mean; the gradient is the exact interpolant's."""
    vol, affine, s, t = _scene(count=2000)
    vol, s, t = vol.cuda(), s.cuda(), t.cuda()
    exact = _project_with_grads(vol, affine, s, t, "trilinear", "array")
    hw = _project_with_grads(vol, affine, s, t, "trilinear_texture", "auto")
    assert hw[3] == {"texture_linear"}
    rel = float((hw[0] - exact[0]).abs().max() / exact[0].abs().max())
    assert rel < 3.0 / 256, rel


@pytest.mark.cuda
def test_cuda_graph_capture_reads_the_texture_made_before_it():
    vol, affine, _, _ = _scene()
    vol = vol.cuda()
    det = warp_drr.Detector(height=16, width=16, sdd=300.0, row_spacing=3.0, col_spacing=3.0)
    drr = warp_drr.DRR(vol, affine, det, check=False)
    T = _poses_facing_the_volume(affine, batch=2, device="cuda")
    side = torch.cuda.Stream()
    side.wait_stream(torch.cuda.current_stream())
    with settings.override(volume_reads="texture"):
        with torch.cuda.stream(side):
            eager = drr(T)  # makes the texture
        torch.cuda.current_stream().wait_stream(side)
        graph = torch.cuda.CUDAGraph()
        with launches_seen(layouts=True) as seen, torch.cuda.graph(graph):
            captured = drr(T)
    assert {layout for _, layout in seen} == {"texture"}
    graph.replay()
    torch.cuda.synchronize()
    with settings.override(volume_reads="array"):
        _assert_rel(captured, drr(T), 1e-6)
    _assert_rel(eager, captured, 1e-6)


@pytest.mark.cuda
def test_cuda_graph_capture_without_a_texture_reads_the_array():
    """No texture can be made inside a capture (it allocates and copies): the capture reads the array instead."""
    vol, affine, _, _ = _scene(seed=11)
    vol = vol.cuda()
    det = warp_drr.Detector(height=16, width=16, sdd=300.0, row_spacing=3.0, col_spacing=3.0)
    drr = warp_drr.DRR(vol, affine, det, check=False)
    T = _poses_facing_the_volume(affine, device="cuda")
    with settings.override(volume_reads="array"):
        expected = drr(T)  # compiles the kernels outside the capture; makes no texture
    with settings.override(volume_reads="texture"):
        graph = torch.cuda.CUDAGraph()
        with launches_seen(layouts=True) as seen, torch.cuda.graph(graph):
            captured = drr(T)
    assert {layout for _, layout in seen} == {"array"}
    graph.replay()
    torch.cuda.synchronize()
    _assert_rel(captured, expected, 1e-6)
