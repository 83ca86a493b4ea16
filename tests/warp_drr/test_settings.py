"""warp_drr.settings: the tuning knobs are checked, scoped to a with block and to the thread that set them,
and a backward runs under the settings of its forward."""

import threading

import pytest
import torch

import warp_drr
from warp_drr import _runtime
from warp_drr.settings import Settings


def test_defaults_are_the_documented_ones():
    s = warp_drr.settings.current()
    assert s == Settings()
    assert (s.pose_backward, s.jacobian_max_bytes) == ("auto", 2 << 30)
    assert (s.cuda_pixel_tile, s.cuda_block_dim) == (0, 128)
    assert (s.adaptive_lanes, s.order_rays, s.quiet_warp) == (True, "cpu", True)


@pytest.mark.parametrize(
    "knobs, error, words",
    [
        ({"pose_backward": "jacobian"}, ValueError, "pose_backward"),
        ({"order_rays": "sometimes"}, ValueError, "order_rays"),
        ({"cuda_block_dim": 0}, ValueError, "cuda_block_dim"),
        ({"cuda_block_dim": 2048}, ValueError, "cuda_block_dim"),
        ({"cuda_block_dim": 256.0}, TypeError, "cuda_block_dim"),
        ({"cuda_pixel_tile": -8}, ValueError, "cuda_pixel_tile"),
        ({"cuda_pixel_tile": True}, TypeError, "cuda_pixel_tile"),
        ({"jacobian_max_bytes": -1}, ValueError, "jacobian_max_bytes"),
        ({"adaptive_lanes": 1}, TypeError, "adaptive_lanes"),
        ({"quiet_warp": "no"}, TypeError, "quiet_warp"),
        ({"pixel_tile": 8}, TypeError, "no knob 'pixel_tile'"),
    ],
)
def test_a_bad_knob_is_named_before_the_block_runs(knobs, error, words):
    ran = False
    with pytest.raises(error, match=words):
        with warp_drr.settings.override(**knobs):
            ran = True
    assert not ran
    assert warp_drr.settings.current() == Settings()


def test_override_nests_and_restores_however_the_block_ends():
    with warp_drr.settings.override(pose_backward="traverse") as outer:
        assert outer.pose_backward == "traverse"
        with warp_drr.settings.override(jacobian_max_bytes=0) as inner:
            assert (inner.pose_backward, inner.jacobian_max_bytes) == ("traverse", 0)
        assert warp_drr.settings.current() == outer
        with pytest.raises(KeyError):
            with warp_drr.settings.override(order_rays="never"):
                raise KeyError("leaves the block")
        assert warp_drr.settings.current() == outer
    assert warp_drr.settings.current() == Settings()


def test_an_override_is_the_setting_threads_own():
    """Concurrent callers each keep their own settings: a thread sees the defaults, not another's override."""
    seen = {}
    inside = threading.Event()
    release = threading.Event()

    def other():
        inside.wait()
        seen["other"] = warp_drr.settings.current().pose_backward
        release.set()

    thread = threading.Thread(target=other)
    thread.start()
    with warp_drr.settings.override(pose_backward="traverse"):
        inside.set()
        release.wait(10)
        seen["mine"] = warp_drr.settings.current().pose_backward
    thread.join(10)
    assert seen == {"mine": "traverse", "other": "auto"}


def _drr():
    vol = torch.rand(8, 9, 7, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    det = warp_drr.Detector(5, 6, sdd=100.0, row_spacing=2.0, col_spacing=2.0)
    T = torch.eye(4, dtype=torch.float64)[None]
    T[0, :3, 3] = torch.tensor([3.5, 4.0, -40.0])
    return warp_drr.DRR(vol, torch.eye(4, dtype=torch.float64), det), T


def test_the_backward_keeps_the_forwards_settings():
    """The forward decides the backward (``pose_backward``) and hands its settings on: a backward run after
    the block has closed still takes the path its forward chose, and gives the same gradient as the other."""
    drr, T = _drr()
    grads = {}
    paths = {"traverse": ["render_forward", "render_backward"], "auto": ["render_forward_jacobian"]}
    for mode, kernels in paths.items():
        pose = T.clone().requires_grad_()
        with _runtime.launches_seen() as launched:
            with warp_drr.settings.override(pose_backward=mode):
                image = drr(pose)
            image.sum().backward()  # outside the block: the defaults are in force again
        assert launched == kernels, mode
        grads[mode] = pose.grad
    torch.testing.assert_close(grads["auto"], grads["traverse"], rtol=1e-10, atol=1e-12)


def test_launches_seen_collects_only_inside_its_block():
    drr, T = _drr()
    with torch.no_grad():
        with _runtime.launches_seen() as outer:
            drr(T)
            with _runtime.launches_seen() as inner:
                drr(T)
        drr(T)
    assert outer == ["render_forward", "render_forward"] and inner == ["render_forward"]
