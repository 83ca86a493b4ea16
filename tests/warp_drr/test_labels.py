"""Structure-wise rendering: ``DRR(..., labels=L, channels=[...])`` against masked-volume renders, its gradients,
and the errors for bad label volumes and channel lists."""

import pytest
import torch

import warp_drr

from .helpers import rotation, smooth_volume

SHAPE = (12, 14, 10)


def _scene(dtype=torch.float64, seed=0):
    vol = smooth_volume(SHAPE, dtype)
    gen = torch.Generator().manual_seed(seed)
    # Blocky structures (labels 0..3) plus a sprinkle of label 5, so rays cross many label boundaries.
    i, j, k = torch.meshgrid(*[torch.arange(n) for n in SHAPE], indexing="ij")
    labels = (i >= 5).long() + 2 * (j >= 7).long()
    labels[torch.rand(SHAPE, generator=gen) < 0.1] = 5
    affine = torch.diag(torch.tensor([2.0, 1.5, 2.5, 1.0], dtype=torch.float64))
    affine[:3, 3] = torch.tensor([-11.0, -9.75, -11.25], dtype=torch.float64)
    det = warp_drr.Detector(6, 5, sdd=300.0, row_spacing=6.0, col_spacing=7.0, cx=2.2, cy=2.6)
    return vol, labels, affine, det


def _poses(dtype=torch.float64):
    T = torch.eye(4, dtype=torch.float64).repeat(2, 1, 1)
    T[0, :3, :3] = rotation((0.1, 0.05, 1.0), 0.2)
    T[0, :3, 3] = torch.tensor([1.0, -2.0, -150.0])
    T[1, :3, :3] = rotation((0.3, 1.0, 0.2), 1.1)
    T[1, :3, 3] = T[1, :3, :3] @ torch.tensor([-3.0, 1.0, -140.0], dtype=torch.float64)
    return T.to(dtype)


@pytest.mark.parametrize("method", warp_drr.METHODS)
def test_default_channels_are_all_labels_and_add_up_to_the_unlabelled_render(method):
    vol, labels, affine, det = _scene()
    drr = warp_drr.DRR(vol, affine, det, method=method, labels=labels)
    assert drr.channels == (0, 1, 2, 3, 5)
    T = _poses()
    image = drr(T)
    plain = warp_drr.DRR(vol, affine, det, method=method)(T)
    assert image.shape == (2, 5, 6, 5) and plain.shape == (2, 1, 6, 5)
    assert (plain > 1.0).float().mean() > 0.5  # the rays do cross the volume
    torch.testing.assert_close(image.sum(dim=1, keepdim=True), plain, rtol=1e-12, atol=1e-11)
    assert all((image[:, c] != 0).any() for c in range(5))  # every structure shows up somewhere


@pytest.mark.parametrize("method", warp_drr.METHODS)
def test_each_channel_is_the_render_of_the_masked_volume(method):
    vol, labels, affine, det = _scene()
    channels = [5, 2, 0]  # output order is the order asked for
    drr = warp_drr.DRR(vol, affine, det, method=method, labels=labels.to(torch.uint8), channels=channels)
    T = _poses()
    image = drr(T)
    assert image.shape == (2, 3, 6, 5)
    for c, label in enumerate(channels):
        masked = warp_drr.DRR(vol * (labels == label), affine, det, method=method)(T)
        torch.testing.assert_close(image[:, c : c + 1], masked, rtol=1e-12, atol=1e-11)


@pytest.mark.parametrize("method", warp_drr.METHODS)
def test_float32_and_float16_storage_match_the_masked_render(method):
    vol, labels, affine, det = _scene(torch.float32)
    T = _poses(torch.float32)
    drr = warp_drr.DRR(vol, affine, det, method=method, labels=labels, channels=[1, 3])
    image = drr(T)
    for c, label in enumerate([1, 3]):
        masked = warp_drr.DRR(vol * (labels == label), affine, det, method=method)(T)
        torch.testing.assert_close(image[:, c : c + 1], masked, rtol=1e-5, atol=1e-5)
    half = drr.half()(T)  # the channel map is an integer buffer: a module cast leaves it alone
    torch.testing.assert_close(half, image, rtol=2e-3, atol=2e-2)


@pytest.mark.parametrize("method", warp_drr.METHODS)
def test_pose_and_volume_gradients_match_the_masked_renders(method):
    """d/dT and d/dV of sum_c <w_c, image_c> equal the sums over the masked-volume renders' gradients."""
    vol, labels, affine, det = _scene()
    channels = [0, 3, 5]
    w = torch.randn(2, 3, 6, 5, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    drr = warp_drr.DRR(vol.clone(), affine, det, method=method, labels=labels, channels=channels)
    drr.volume.requires_grad_()
    T = _poses().requires_grad_()
    (drr(T) * w).sum().backward()

    T_ref = _poses().requires_grad_()
    v_grad = torch.zeros_like(vol)
    for c, label in enumerate(channels):
        mask = labels == label
        render = warp_drr.DRR(vol * mask, affine, det, method=method)
        render.volume.requires_grad_()
        (render(T_ref)[:, 0] * w[:, c]).sum().backward()
        v_grad += mask * render.volume.grad  # chain rule through volume * mask
    assert T.grad.abs().sum() > 0
    torch.testing.assert_close(T.grad, T_ref.grad, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(drr.volume.grad, v_grad, rtol=1e-10, atol=1e-12)
    assert (drr.volume.grad[labels == 1] == 0).all()  # voxels of structures not rendered get no gradient


@pytest.mark.parametrize("method", warp_drr.METHODS)
def test_pose_gradient_finite_differences(method):
    vol, labels, affine, det = _scene()
    drr = warp_drr.DRR(vol, affine, det, method=method, labels=labels, channels=[2, 1], check=False)
    w = torch.randn(2, 2, 6, 5, dtype=torch.float64, generator=torch.Generator().manual_seed(2))

    def fn(P):
        return (drr(P) * w).sum(dim=(2, 3))

    assert torch.autograd.gradcheck(fn, (_poses().requires_grad_(),), eps=1e-6, atol=1e-5, rtol=1e-4)


def test_labelled_module_follows_device_moves_and_state_dict():
    vol, labels, affine, det = _scene()
    drr = warp_drr.DRR(vol, affine, det, labels=labels, channels=[3, 1])
    state = drr.state_dict()
    assert state["channel_of_voxel"].dtype == torch.int32
    other = warp_drr.DRR(vol, affine, det, labels=labels, channels=[1, 3])  # same structures, swapped order
    other.load_state_dict(state)
    T = _poses()
    torch.testing.assert_close(other(T), drr(T), rtol=0, atol=0)
    drr.set_volume(torch.rand(6, 6, 6, dtype=torch.float64))
    with pytest.raises(ValueError, match=r"labels have shape \(12, 14, 10\) but its volume now has shape \(6, 6, 6\)"):
        drr(T)


@pytest.mark.parametrize(
    "labels, channels, error, message",
    [
        ("list", None, TypeError, "labels must be a torch.Tensor"),
        ("float", None, TypeError, "labels must hold integer labels"),
        ("shape", None, ValueError, r"labels has shape \(12, 14, 9\) but the volume has shape \(12, 14, 10\)"),
        ("negative", None, ValueError, r"labels holds negative labels \(min -1\)"),
        ("ok", [], ValueError, "channels is empty"),
        ("ok", [1, 1], ValueError, r"channels lists label\(s\) \[1\] more than once"),
        ("ok", [1, 7], ValueError, r"channels asks for label\(s\) \[7\] absent from the label volume"),
        ("ok", [1.0], TypeError, "channels must hold integer labels"),
        ("ok", "12", TypeError, "channels must be a sequence of integer labels"),
        ("many", None, ValueError, "channels asks for 300 channels, more than 256"),
        (None, [1], ValueError, "channels needs labels"),
    ],
)
def test_bad_labels_and_channels_name_the_problem(labels, channels, error, message):
    vol, good, affine, det = _scene()
    bad = {
        "list": good.tolist(),
        "float": good.double(),
        "shape": good[..., :9],
        "negative": good - 1,
        "ok": good,
        "many": torch.arange(vol.numel()).reshape(SHAPE) % 300,
        None: None,
    }[labels]
    with pytest.raises(error, match=message):
        warp_drr.DRR(vol, affine, det, labels=bad, channels=channels)


def test_labels_on_another_device_are_refused():
    vol, labels, affine, det = _scene()
    with pytest.raises(ValueError, match="labels is on meta but the volume is on cpu"):
        warp_drr.DRR(vol, affine, det, labels=torch.zeros(SHAPE, dtype=torch.long, device="meta"))


def test_bool_mask_renders_the_masked_structure():
    vol, labels, affine, det = _scene()
    mask = labels == 2
    drr = warp_drr.DRR(vol, affine, det, labels=mask, channels=[1])
    T = _poses()
    torch.testing.assert_close(drr(T), warp_drr.DRR(vol * mask, affine, det)(T), rtol=1e-12, atol=1e-11)


def test_all_channels_render_in_one_launch_forward_and_backward():
    from warp_drr import _runtime

    vol, labels, affine, det = _scene()
    drr = warp_drr.DRR(vol, affine, det, labels=labels)
    T = _poses().requires_grad_()
    with _runtime.launches_seen() as launched:
        drr(T).sum().backward()
    assert launched == ["render_labels_forward", "render_labels_backward"]


@pytest.mark.parametrize("dtype", [torch.uint8, torch.bool, torch.int16, torch.int64])
def test_present_labels_and_the_channel_map_agree_with_a_sort(dtype):
    # the counting / comparing fast paths (uint8 and bool labels, a few channels) against unique + a lookup
    from warp_drr import _checks

    gen = torch.Generator().manual_seed(3)
    top = 2 if dtype == torch.bool else 12
    labels = torch.randint(0, top, (9, 7, 5), generator=gen).to(dtype)
    labels.view(-1)[0] = top - 1  # the largest label present
    assert _checks.present_labels(labels) == [int(v) for v in torch.unique(labels).tolist()]
    present = _checks.present_labels(labels)
    for channels in (present[::-1][:3], present):  # a few channels (fast path), and all of them (12 > 8)
        lut = {c: k for k, c in enumerate(channels)}
        expect = torch.tensor([lut.get(int(v), -1) for v in labels.reshape(-1)], dtype=torch.int32)
        got = _checks.channel_map(labels, channels)
        assert got.dtype == torch.int32 and got.is_contiguous() and got.shape == labels.shape
        assert torch.equal(got.reshape(-1), expect)
