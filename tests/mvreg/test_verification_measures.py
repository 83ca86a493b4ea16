"""The verification's measures and size (mvreg.register.similarity "mncc_fg", Checks.verify_size): the window
term of "mncc_fg" is the mean over the windows where the DRR has contrast, and the verification can score at a
fixed size whatever the working size."""

import pytest
import torch

from mvreg import register as R
from mvreg.register.similarity import FOREGROUND_VARIANCE, similarity_target
from mvreg.register.verify import Verifier, verify_factor

from .test_register import _clean_problem


def _images(seed=0, H=24, W=24):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(2, 1, H, W, generator=g, dtype=torch.float64)


def test_mncc_fg_is_mncc_where_the_drr_has_contrast_everywhere():
    target, moving = _images(0), _images(1)
    a = similarity_target(target, "mncc", patch_size=5)(moving)
    b = similarity_target(target, "mncc_fg", patch_size=5)(moving)
    torch.testing.assert_close(a, b, atol=1e-12, rtol=0)


def test_mncc_fg_counts_only_the_windows_where_the_drr_shows_something():
    target, moving = _images(2), _images(3)
    moving[..., :, 12:] = 0.0  # the right half of the DRR is air: no contrast there
    p, w = 5, 0.5
    fg = similarity_target(target, "mncc_fg", patch_size=p, patch_weight=w)(moving)
    glob = similarity_target(target, "ncc")(moving)
    # the window term by hand: the windows' NCC (as mncc computes it) averaged over those with DRR contrast
    local_all = (similarity_target(target, "mncc", patch_size=p, patch_weight=1.0)(moving))  # mean over all windows
    zt = (target - target.mean((-1, -2), keepdim=True)) / target.std((-1, -2), unbiased=False, keepdim=True)
    zm = (moving - moving.mean((-1, -2), keepdim=True)) / moving.std((-1, -2), unbiased=False, keepdim=True)
    box = lambda x: torch.nn.functional.avg_pool2d(x, p, stride=1)  # noqa: E731
    vm = (box(zm * zm) - box(zm) ** 2).clamp_min(0)
    vt = (box(zt * zt) - box(zt) ** 2).clamp_min(0)
    ncc = (box(zm * zt) - box(zm) * box(zt)) / torch.sqrt((vm + 1e-5) * (vt + 1e-5))
    keep = vm > FOREGROUND_VARIANCE
    assert 0 < keep.float().mean() < 0.8  # some windows are air
    by_hand = (ncc * keep).flatten(1).sum(1) / keep.flatten(1).sum(1)
    torch.testing.assert_close(fg, (1 - w) * glob + w * by_hand, atol=1e-9, rtol=0)
    torch.testing.assert_close(local_all, ncc.flatten(1).mean(1), atol=1e-9, rtol=0)
    # air windows pull mncc towards 0; mncc_fg judges the DRR by what it shows
    assert (fg.abs() >= similarity_target(target, "mncc", patch_size=p)(moving).abs() - 1e-12).all()
    # a DRR with no contrast anywhere: no window counts, the window term is 0
    flat = torch.zeros_like(moving)
    assert torch.isfinite(similarity_target(target, "mncc_fg", patch_size=p)(flat)).all()


def test_the_verification_scores_at_its_size_and_takes_its_measure():
    scene, vol, _eps, T, targets = _clean_problem(1, 1)  # 32² targets
    problem = R.RegistrationProblem(vol, scene.affine, scene.detector, targets)
    assert verify_factor(problem, R.Checks()) == 1
    assert verify_factor(problem, R.Checks(verify_size=16)) == 2 and verify_factor(problem, R.Checks(verify_size=64)) == 1
    sim = R.Similarity("mncc", patch_size=5)
    full = Verifier(problem, sim, R.Checks())(T)
    half = Verifier(problem, sim, R.Checks(verify_size=16))(T)
    # at the truth: a render at 16² samples pixel centres, the target is averaged down, hence not 1
    assert full.shape == half.shape == (1, 2) and (full > 0.99).all() and (half > 0.9).all()
    assert not torch.equal(full, half)  # another render, another score
    fg = Verifier(problem, sim, R.Checks(verify_measure="mncc_fg"))(T)
    assert (fg > 0.99).all()
    with pytest.raises(ValueError, match="verify_size"):
        R.Checks(verify_size=-1)
    with pytest.raises(ValueError, match="verify_measure"):
        R.Checks(verify_measure="ssim")
    cfg = R.register_preset("temporal", {"checks.verify_measure": "mncc_fg", "checks.verify_size": 128})
    assert (cfg.checks.verify_measure, cfg.checks.verify_size) == ("mncc_fg", 128)
