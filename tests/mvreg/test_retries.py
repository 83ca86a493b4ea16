"""Retries of fine registration (RegisterConfig.retries): the groups whose final similarity stays below
retry_below run the global and local stages again, re-seeded and widened; the similarity alone decides."""

import json

import pytest
import torch

from mvreg import register as R
from mvreg.register.selection import retry_groups

from .test_global_search import GLOBAL, LOCAL, _mtre, far_start


@pytest.fixture(scope="module")
def far():
    """Both views 60 mm off: with the narrow global stage below, view 1 ends in a local optimum."""
    return far_start(60.0)


# A global stage too narrow for a start 60 mm off: view 1 ends in a local optimum (similarity ~0.46).
NARROW = {**GLOBAL, "global_search.candidates": 16, "global_search.keep": 1, "global_search.rot_deg": 0.5,
          "global_search.trans_mm": 2.0}  # fmt: skip
RETRY = {"retries.count": 1, "retries.widen": 16.0, "retries.below": 0.99}  # the retry searches 8°, 32 mm


def _register(far, T0=None, targets=None, **cfg):  # cfg: settings by path, over LOCAL and NARROW
    scene, vol, _T, tg, start, center = far
    T0 = start if T0 is None else T0
    model = R.PoseModel.independent(T0, center)
    conf = R.register_preset("paper", {**LOCAL, **{**NARROW, **cfg}})
    return R.register(vol, scene.affine, scene.detector, tg if targets is None else targets, model, conf)


def test_a_retry_recovers_the_view_a_narrow_global_stage_left_in_a_local_optimum(far):
    scene, _vol, T, _tg, T0, _c = far
    once = _register(far)
    err = _mtre(scene, T, once.T_world_from_cam)
    assert err[1] > 10.0 and once.similarity[0, 1] < 0.9, (err, once.similarity)  # stuck
    assert once.retries is None
    res = _register(far, **RETRY)
    after = _mtre(scene, T, res.T_world_from_cam)
    assert after.max() < 1.5, after
    rt = res.retries
    assert rt["retried"].tolist() == [[True]] and rt["similarity"].shape == (2, 1, 2)
    # run 0 is the first run, unchanged; each view keeps its better run, by similarity alone
    torch.testing.assert_close(rt["similarity"][0], once.similarity.double(), atol=0, rtol=0)
    torch.testing.assert_close(rt["chosen"], rt["similarity"].argmax(0))
    torch.testing.assert_close(res.similarity.double(), rt["similarity"].amax(0))
    torch.testing.assert_close(res.T_world_from_cam[0, 0], once.T_world_from_cam[0, 0], atol=0, rtol=0)
    assert res.iterations == [2 * LOCAL["local.iterations"]] and res.status == [["ok", "ok"]]
    torch.testing.assert_close(res.T_initial, T0)
    doc = res.group_json(0)
    want = {"chosen_run": 1, "similarity_per_run": rt["similarity"][:, 0, 1].tolist(),
            "still_below_threshold": False}  # fmt: skip
    assert doc["views"][1]["retries"] == want
    json.dumps(doc)


def test_groups_above_the_threshold_are_not_retried_and_a_batch_retries_each_as_alone(far):
    scene, _vol, T, targets, T0, _c = far
    # retry_below -1: nothing is below it; the result is the first run's, to the last bit
    none = _register(far, **{"retries.count": 2, "retries.below": -1.0})
    once = _register(far)
    torch.testing.assert_close(none.T_world_from_cam, once.T_world_from_cam, atol=0, rtol=0)
    assert not none.retries["retried"].any() and none.retries["similarity"][1:].isnan().all()
    assert (none.retries["chosen"] == 0).all()
    # a group started at the truth (similarity ~1) beside the stuck one: only the stuck one runs again, and it
    # ends as it does alone (the global stage shares its offsets across groups)
    alone = _register(far, **RETRY)
    both = _register(far, T0=torch.cat([T, T0]), targets=torch.cat([targets, targets]), **RETRY)
    assert both.retries["retried"].tolist() == [[False, True]]
    torch.testing.assert_close(both.T_world_from_cam[1], alone.T_world_from_cam[0], atol=1e-6, rtol=0)
    assert _mtre(scene, T, both.T_world_from_cam[:1]).max() < 0.5


def test_a_group_still_below_the_threshold_after_its_retries_is_a_warning_that_says_so(far):
    scene, _vol, T, targets, T0, _c = far
    # a retry as narrow as the first run cannot leave the optimum: the stuck view stays below and is flagged,
    # the group at the truth beside it is not
    res = _register(far, T0=torch.cat([T, T0]), targets=torch.cat([targets, targets]),
                    **{"retries.count": 1, "retries.widen": 1.0, "retries.below": 0.99})  # fmt: skip
    assert _mtre(scene, T, res.T_world_from_cam[1:]).max() > 10.0
    assert res.retries["still_below"].tolist() == [[False, False], [False, True]]
    assert not any("low final similarity" in why for why in res.reasons[0])
    # independent views: each view by its own similarity (view 0 converged, view 1 stuck)
    assert res.similarity[1, 0] >= 0.99 > res.similarity[1, 1]
    assert res.status[1] == ["ok", "warning"] and res.reasons[1][0] == ""
    why = res.reasons[1][1]
    assert why.startswith("low final similarity: ")
    assert f"{float(res.similarity[1, 1]):.3f} (this view)" in why
    assert "retries.below = 0.99 after 1 retries" in why
    assert res.group_json(1)["status"] == "warning"
    assert [v["retries"]["still_below_threshold"] for v in res.group_json(1)["views"]] == [False, True]
    # without retries nothing is flagged for its similarity
    assert _register(far).status == [["ok", "ok"]]
    # retries.flag off (a registration whose status is its verification's): the same runs, nothing flagged
    quiet = _register(far, T0=torch.cat([T, T0]), targets=torch.cat([targets, targets]),
                      **{"retries.count": 1, "retries.widen": 1.0, "retries.below": 0.99, "retries.flag": False})  # fmt: skip
    torch.testing.assert_close(quiet.T_world_from_cam, res.T_world_from_cam, atol=0, rtol=0)
    assert quiet.retries["still_below"].tolist() == [[False, False], [False, True]]
    assert quiet.status[0] == res.status[0] and quiet.status[1] == ["ok", "ok"]
    assert not any("low final similarity" in why for group in quiet.reasons for why in group)


def test_retry_groups_tied_by_the_mean_independent_by_the_worst_view():
    s = torch.tensor([[0.95, 0.70], [0.95, 0.90], [float("nan"), 0.99]])
    assert retry_groups(s, tied=True, below=0.85).tolist() == [True, False, True]
    assert retry_groups(s, tied=False, below=0.85).tolist() == [True, False, True]
    assert retry_groups(s, tied=False, below=0.92).tolist() == [True, True, True]
    assert retry_groups(s, tied=True, below=0.8).tolist() == [False, False, True]


def test_retry_options_and_config_errors():
    p = R.build_parser()
    args = p.parse_args(["--init-poses", "x.json", "--preset", "global", "--retries", "2",
                         "--set", "register.retries.below=0.8", "--set", "register.retries.widen=3"])  # fmt: skip
    cfg = R.register_config_from_args(args)
    assert cfg.retries == R.Retries(count=2, below=0.8, widen=3.0)
    assert R.register_preset("paper").retries is None
    with pytest.raises(ValueError, match="need a global search"):
        R.register_preset("paper", {"retries.count": 1})
    with pytest.raises(ValueError, match="retries.count must be"):
        R.register_preset("paper", {"global_search.candidates": 8, "retries.count": -1})
    with pytest.raises(ValueError, match="retries.below"):
        R.register_preset("paper", {"global_search.candidates": 8, "retries.count": 1, "retries.below": 1.5})
    with pytest.raises(ValueError, match="retries.widen"):
        R.register_preset("paper", {"global_search.candidates": 8, "retries.count": 1, "retries.widen": 0.5})


def test_retries_under_auto_wait_for_the_views_kind_and_fail_where_the_preset_has_no_global_stage():
    # auto is rig (fixed views) or temporal (temporal views): both have the global stage; paper has none
    from mvreg.register.options import check_register_options

    p = R.build_parser()
    auto = p.parse_args(["--init-poses", "x.json", "--retries", "2"])  # rig (fixed views) has the global stage
    assert check_register_options(auto).retries.count == 2
    assert R.register_config_from_args(auto, fixed=True).retries.count == 2
    assert R.register_config_from_args(auto, fixed=False).retries.count == 2  # temporal views: temporal's
    with pytest.raises(ValueError, match="need a global search"):
        check_register_options(p.parse_args(["--init-poses", "x.json", "--preset", "paper", "--retries", "2"]))


def test_retries_by_the_verification_score(far):
    """``retries.score = "verification"``: the threshold holds each view's verification score at its final pose
    (here gradient correlation), not its similarity; the better run is still the higher similarity."""
    from mvreg.register.problem import RegistrationProblem
    from mvreg.register.verify import Verifier

    scene, vol, T, targets, T0, _c = far
    by_gc = {**RETRY, "retries.score": "verification", "checks.verify_measure": "gc"}
    once = _register(far)
    problem = RegistrationProblem(vol, scene.affine, scene.detector, targets, "siddon")
    gc = Verifier(problem, R.register_preset("paper", {**LOCAL, **NARROW}).local.similarity,
                  R.Checks(verify_measure="gc"))(once.T_world_from_cam)  # fmt: skip
    assert gc.min() < 0.99  # the stuck view
    res = _register(far, **by_gc)
    assert res.retries["retried"].tolist() == [[True]]
    assert _mtre(scene, T, res.T_world_from_cam).max() < 1.5
    # its last scores are the verification's at the final poses
    final = Verifier(problem, R.register_preset("paper", {**LOCAL, **NARROW}).local.similarity,
                     R.Checks(verify_measure="gc"))(res.T_world_from_cam)  # fmt: skip
    torch.testing.assert_close(res.retries["score"], final)
    # a threshold every view's gc passes: nothing is retried, the first run stands to the last bit
    low = float(gc.min()) - 0.01
    none = _register(far, **{**by_gc, "retries.below": low})
    assert not none.retries["retried"].any()
    torch.testing.assert_close(none.T_world_from_cam, once.T_world_from_cam, atol=0, rtol=0)
    assert "retries below verification" in R.register_preset("paper", {**LOCAL, **NARROW, **by_gc}).describe(False)
    with pytest.raises(ValueError, match="retries.score"):
        R.Retries(score="truth")
