"""Views whose X-ray shows no structure (``checks.min_structure``): how much an image shows
(mvreg.preprocess.structure_share), how a group is judged without such views (selection.retry_groups), and a
registration that flags such a view "no structure" and searches it again in no later stage."""

import math

import pytest
import torch

from mvreg import register as R
from mvreg.preprocess import structure_share
from mvreg.register.selection import retry_groups

from .test_recapture import RECAPTURE, VERIFY, turned  # noqa: F401  (the fixture)
from .test_global_search import GLOBAL, LOCAL

# retries by the verification score, as temporal's
RETRY = {"retries.count": 1, "retries.score": "verification", "retries.below": 0.9, "retries.flag": False}


def _noise(shape, seed=0, level=1.0, sigma=0.05):
    g = torch.Generator().manual_seed(seed)
    return level + sigma * torch.randn(shape, generator=g)


def test_noise_keeps_little_of_its_variance_and_anatomy_nearly_all(turned):
    _scene, _vol, _T, targets, _T0, _c = turned
    drr = targets[0, :, 0]  # (2, 32, 32) DRRs of the phantom
    assert (structure_share(drr) > 0.8).all(), structure_share(drr)
    for size, most in ((32, 0.4), (64, 0.15), (256, 0.02)):  # white noise keeps about 1 / k², k = size / 16
        share = structure_share(_noise((3, size, size), seed=size))
        assert share.shape == (3,) and share.dtype == torch.float64
        assert (share < most).all() and (share > 0).all(), (size, share)
    # noise over the DRR does not hide it; a smooth ramp is structure too
    assert float(structure_share(drr[0] + _noise((32, 32), sigma=0.01 * float(drr[0].std())))) > 0.8
    ramp = torch.linspace(0, 1, 64)[None].expand(64, 64)
    assert float(structure_share(ramp)) > 0.99


def test_structure_share_keeps_the_leading_shape_and_handles_degenerate_images():
    x = _noise((2, 3, 1, 48, 48))
    assert structure_share(x).shape == (2, 3, 1)
    assert float(structure_share(torch.ones(32, 32))) == 0.0  # nothing varies: nothing shown
    assert float(structure_share(_noise((8, 8)))) == pytest.approx(1.0)  # under 16 px a cell is one pixel


def test_a_group_is_judged_by_its_other_views():
    score = torch.tensor([[0.95, 0.1], [0.5, 0.97], [0.2, 0.3], [math.nan, 0.99], [0.97, 0.85]],
                         dtype=torch.float64)  # fmt: skip
    skip = torch.tensor([[False, True], [False, False], [True, True], [True, False], [False, True]])
    # each group by its lowest view / tied by its views' mean, the skipped views left out; none left: not run
    assert retry_groups(score, False, 0.9, skip).tolist() == [False, True, False, False, False]
    assert retry_groups(score, True, 0.9, skip).tolist() == [False, True, False, False, False]
    assert retry_groups(score, True, 0.9).tolist() == [True, True, True, True, False]  # without skipping
    assert retry_groups(score, False, 0.9).tolist() == [True, True, True, True, True]
    none = torch.zeros(5, 2, dtype=torch.bool)
    assert torch.equal(retry_groups(score, False, 0.9, none), retry_groups(score, False, 0.9))


def _run(turned, targets, settings):
    scene, vol, _T, _tg, T0, center = turned
    cfg = R.register_preset("paper", {**LOCAL, **GLOBAL, **VERIFY, **RECAPTURE, **RETRY, **settings})
    return R.register(vol, scene.affine, scene.detector, targets, R.PoseModel.independent(T0, center), cfg)


@pytest.fixture(scope="module")
def blank_pair(turned):
    """The pair of ``turned`` with view 1's X-ray replaced by noise around the DRR's mean level."""
    _scene, _vol, _T, targets, _T0, _c = turned
    tg = targets.clone()
    tg[0, 1, 0] = _noise(tg.shape[-2:], seed=1, level=float(tg[0, 1].mean()), sigma=0.05 * float(tg[0, 1].std()))
    return tg


def test_a_blank_view_is_flagged_and_searched_again_by_no_stage(turned, blank_pair):
    res = _run(turned, blank_pair, {"checks.min_structure": 0.5})
    assert res.structure.shape == (1, 2) and res.structure[0, 0] > 0.8 > 0.5 > res.structure[0, 1]
    assert res.status[0][1] == "warning" and "no structure" in res.reasons[0][1], res.reasons
    assert res.status[0][0] == "ok" and res.reasons[0][0] == ""
    assert not res.retries["retried"].any()  # its pair was not run again for it...
    assert res.recapture["searched"].tolist() == [[False, False]]  # ...nor was it searched on its own
    view = res.group_json(0)["views"][1]
    assert view["structure"] == pytest.approx(float(res.structure[0, 1])) and view["status"] == "warning"


def test_without_the_check_the_blank_view_is_searched_again_and_still_not_ok(turned, blank_pair):
    res = _run(turned, blank_pair, {"checks.min_structure": 0.0})
    assert res.retries["retried"].tolist() == [[True]] and res.recapture["searched"][0, 1]
    assert res.status[0][1] == "warning" and "no structure" not in res.reasons[0][1]
    assert res.structure[0, 1] < 0.5  # recorded either way


def test_temporal_checks_for_blank_views_and_the_paper_does_not():
    assert R.register_preset("temporal").checks.min_structure == 0.5
    assert R.register_preset("paper").checks.min_structure == 0.0
    with pytest.raises(ValueError, match="min_structure"):
        R.register_preset("paper", {"checks.min_structure": 1.5})
