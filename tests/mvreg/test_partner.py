"""The verification score (mvreg.register.verify) and the partner stage: a temporal view left far off starts
again from its partner view's registered pose; the status never calls an unverified view ok."""

import json

import pytest
import torch

from mvreg import register as R
from mvreg.sampling import volume_center

from .test_global_search import LOCAL, _mtre
from .test_register import _clean_problem


@pytest.fixture(scope="module")
def temporal():
    """One temporal pair of clean 32² targets: view 1 is view 0 moved 2° and 10 mm (two frames near one view);
    view 0 starts 6 mm off, view 1 200 mm off (a regressor's gross error)."""
    scene, vol, _eps, T, _tg = _clean_problem(1, 1)
    center = volume_center(tuple(scene.hu.shape), scene.affine)
    near = torch.tensor([0.0, 0.035, 0.0, 10.0, 0.0, 0.0], dtype=torch.float64)
    T = torch.stack([T[0, 0], R.PoseModel.independent(T[:, :1], center).poses(near.view(1, 1, 6))[0, 0]])[None]
    with torch.no_grad():
        targets = scene.drr(T.reshape(2, 4, 4).float()).reshape(1, 2, 1, 32, 32)
    offsets = torch.tensor([[[0.0, 0.0, 0.0, 6.0, 0.0, 0.0], [0.0, 0.0, 0.0, 200.0, 0.0, 0.0]]], dtype=torch.float64)
    T0 = R.PoseModel.independent(T, center).poses(offsets)
    return scene, vol, T, targets, T0, center


# the verdict comes from the verification score, not from how far a view moved: a view started 200 mm off
# that is recovered moves 200 mm (max_move_mm would flag the very views the partner stage saves)
VERIFY = {"checks.verify_below": 0.9, "checks.max_move_mm": 0}


def _run(temporal, settings):
    scene, vol, T, targets, T0, center = temporal
    cfg = R.register_preset("paper", {**LOCAL, **settings})
    return R.register(vol, scene.affine, scene.detector, targets, R.PoseModel.independent(T0, center), cfg)


def test_a_view_200_mm_off_starts_again_from_its_partner_and_is_recovered(temporal):
    scene, _vol, T, _tg, T0, _c = temporal
    assert _mtre(scene, T, T0)[1] > 150
    alone = _run(temporal, VERIFY)
    err = _mtre(scene, T, alone.T_world_from_cam)
    assert err[0] < 1.0 and err[1] > 50.0, err  # the far view is lost without its partner...
    assert alone.status == [["ok", "warning"]] and alone.reasons[0][1].startswith("not verified: mncc")
    assert alone.verification[0, 0] >= 0.9 > alone.verification[0, 1]  # ...and the verification says so
    res = _run(temporal, {**VERIFY, "partner.rounds": 1})
    after = _mtre(scene, T, res.T_world_from_cam)
    assert after.max() < 1.5, after
    assert res.status == [["ok", "ok"]] and (res.verification >= 0.9).all()
    pt = res.partner
    assert pt["restarted"].tolist() == [[[False, True]]] and pt["chosen"].tolist() == [[0, 1]]
    # the partner, above the threshold, is left as it was; the result is reported against the given starts
    torch.testing.assert_close(res.T_world_from_cam[0, 0], alone.T_world_from_cam[0, 0], atol=0, rtol=0)
    torch.testing.assert_close(res.T_initial, T0)
    doc = res.group_json(0)
    assert doc["views"][1]["partner"]["chosen_run"] == 1 and doc["views"][0]["partner"]["score_per_run"][1] is None
    json.dumps(doc)
    # deterministic, and a pair restarted in a batch ends as it does alone
    again = _run(temporal, {**VERIFY, "partner.rounds": 1})
    torch.testing.assert_close(again.T_world_from_cam, res.T_world_from_cam, atol=0, rtol=0)
    scene, vol, T, targets, T0, center = temporal
    cfg = R.register_preset("paper", {**LOCAL, **VERIFY, "partner.rounds": 1})
    both = R.register(vol, scene.affine, scene.detector, torch.cat([targets, targets]),
                      R.PoseModel.independent(torch.cat([T, T0]), center), cfg)  # fmt: skip
    assert both.partner["restarted"][0].tolist() == [[False, False], [False, True]]
    torch.testing.assert_close(both.T_world_from_cam[1], res.T_world_from_cam[0], atol=1e-6, rtol=0)


def test_the_verification_check_and_its_options():
    paper = R.register_preset("paper")
    assert paper.checks.verify_below == -1 and paper.partner is None  # the paper's setting: no check
    p = R.build_parser()
    cfg = R.register_config_from_args(p.parse_args(["--init-poses", "x.json", "--set", "checks.verify_below=0.6",
                                                    "--set", "partner.rounds=2"]))  # fmt: skip
    assert cfg.checks.verify_below == 0.6 and cfg.partner == R.Partner(rounds=2)
    assert "restarted from their partner's pose" in cfg.describe(False) and "verified by gc >= 0.6" in cfg.describe(False)
    with pytest.raises(ValueError, match="needs a verification threshold"):
        R.register_preset("paper", {"partner.rounds": 1})
    with pytest.raises(ValueError, match="independent views"):
        R.register_preset("paper", {"partner.rounds": 1, "checks.verify_below": 0.5, "mode": "joint"})
    with pytest.raises(ValueError, match="verify_below must be a similarity"):
        R.Checks(verify_below=2.0)
    with pytest.raises(ValueError, match="verify_measure"):
        R.Checks(verify_measure="ssim")


def test_the_command_line_exits_3_when_a_view_is_flagged(tmp_path):
    """A flagged view (a warning: implausible or not verified) is never a plain success: exit status 3."""
    from mvreg.register.cli import EXIT_STATUS, main

    assert EXIT_STATUS == {"ok": 0, "failed": 1, "warning": 3}
    from .test_register import _simulate

    sim = _simulate(tmp_path / "sim", 32, 32)
    base = ["--images", str(sim / "view0.npy"), str(sim / "view1.npy"), "--detector", str(sim / "detector.json"),
            "--init-poses", str(sim / "init.json"), "--phantom-shape", "32", "--iterations", "2", "--device", "cpu",
            "--preset", "paper"]  # fmt: skip
    out = tmp_path / "r.json"
    # every view is held to an impossible verification score: each is flagged, and the exit says so
    assert main([*base, "--set", "checks.verify_below=1", "--out", str(out)]) == 3
    doc = json.loads(out.read_text())
    assert doc["status"] == "warning" and all(v["reason"].startswith("not verified") or "not verified" in v["reason"]
                                              for v in doc["views"])  # fmt: skip
    assert all("verification_score" in v for v in doc["views"])



def test_the_default_on_temporal_views_flags_a_view_left_far_off_and_exits_non_zero(tmp_path):
    """The users' default for temporal views (``--preset auto`` = ``temporal``): a view whose start is far beyond
    what its search reaches is retried, ends below the verification threshold (gradient correlation) and is
    flagged — never ``ok`` — and the command's exit status says so; its partner, started 9 mm off, is ``ok``.
    Clean X-rays: on this smooth 32³ phantom noise, not edges, dominates the gradients of noisy ones (gc 0.25-0.45
    even at the true pose, docs/registration.md)."""
    from mvreg.register.cli import main

    from .test_register import _simulate

    sim = _simulate(tmp_path / "sim", 48, 32, clean=True)
    T = torch.tensor(json.loads((sim / "init.json").read_text())["T_world_from_cam"], dtype=torch.float64)
    T0 = T.clone()
    T0[1, :3, 3] += torch.tensor([120.0, -90.0, 60.0], dtype=torch.float64)  # view 1: ~160 mm off
    (sim / "far.json").write_text(json.dumps({"T_world_from_cam": T0.tolist()}))
    out = tmp_path / "r.json"
    argv = ["--images", str(sim / "view0.npy"), str(sim / "view1.npy"), "--detector", str(sim / "detector.json"),
            "--init-poses", str(sim / "far.json"), "--true-poses", str(sim / "truth.json"), "--phantom-shape", "32",
            "--iterations", "30", "--set", "global_search.candidates=8", "--set", "global_search.rounds=1",
            "--device", "cpu", "--out", str(out)]  # fmt: skip
    rc = main(argv)
    doc = json.loads(out.read_text())
    assert doc["preset"] == "temporal" and rc in (1, 3), (rc, doc["status"])
    near, far = doc["views"]
    assert far["status"] != "ok" and far["verification_score"] < 0.9 and "not verified: gc" in far["reason"], far
    assert near["status"] == "ok" and near["verification_score"] >= 0.9, near
    assert far["retries"]["still_below_threshold"] is True and len(far["retries"]["similarity_per_run"]) == 3
