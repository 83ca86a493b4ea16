"""Cross-view hypotheses (mvreg.register.hypotheses): each view's start chosen among every view's estimate
through the views' known relation — the relation's algebra, the disagreement in mm, the choice by similarity
(independent and joint), and the options."""

import json

import pytest
import torch

from mvreg import metrics as M
from mvreg import register as R
from mvreg.register.hypotheses import choose_twists, disagreement_mm, implied_twists

from .test_register import _clean_problem, sim_dir  # noqa: F401 (a fixture)

# a gross error of one view's estimate: 12° about each axis, 40 mm along each
FAR = torch.tensor([0.2, -0.2, 0.2, 40.0, -40.0, 40.0], dtype=torch.float64)
NEAR = torch.tensor([0.01, -0.01, 0.01, 2.0, -2.0, 2.0], dtype=torch.float64)


@pytest.fixture(scope="module")
def pair():
    """Two groups of clean 32² temporal views and their known twists; in group 0 view 1's estimate is far off
    and view 0's close, in group 1 the other way round."""
    scene, vol, eps, T, targets = _clean_problem(2, 1)
    eps_hat = eps.clone()
    eps_hat[0, 0] += NEAR
    eps_hat[0, 1] += FAR
    eps_hat[1, 0] += FAR
    eps_hat[1, 1] += NEAR
    return scene, vol, eps, T, targets, eps_hat, eps - eps[:, :1]


def _mtre(scene, T, T_hat):
    return M.pose_errors(T.reshape(-1, 4, 4), T_hat.reshape(-1, 4, 4), scene.points.cpu(), scene.detector)[
        "mtre_3d_mm"
    ].view(T.shape[:2])


def test_implied_twists_carry_each_estimate_through_the_relation():
    gen = torch.Generator().manual_seed(0)
    eps = torch.randn(3, 2, 6, generator=gen, dtype=torch.float64)
    d = torch.randn(3, 2, 6, generator=gen, dtype=torch.float64)
    hyp = implied_twists(eps, d)
    assert hyp.shape == (3, 2, 2, 6) and hyp.dtype == torch.float64
    torch.testing.assert_close(torch.diagonal(hyp, dim1=1, dim2=2).permute(0, 2, 1), eps)  # own estimates
    # view i's twist implied by view j: the shared twist j implies (ε̂_j − d_j), plus view i's own offset
    for i in range(2):
        for j in range(2):
            torch.testing.assert_close(hyp[:, i, j], eps[:, j] - d[:, j] + d[:, i])
    # a fixed rig (d = 0): every view of a group takes view j's twist as the shared patient pose
    rig = implied_twists(eps)
    torch.testing.assert_close(rig[:, 0], rig[:, 1])
    torch.testing.assert_close(rig[:, 0, 1], eps[:, 1])


def test_disagreement_is_the_3d_distance_between_hypotheses(pair):
    scene, _vol, eps, _T, _targets, _eps_hat, d = pair
    # consistent estimates (the truth) disagree by nothing
    T_true = scene.poses(implied_twists(eps, d))
    gap = disagreement_mm(T_true, scene.points.cpu())
    assert gap.shape == (2, 2, 2) and gap.abs().max() < 1e-6
    # a camera moved by t in the world (mm) sees every point moved by |t|
    move = torch.eye(4, dtype=torch.float64)
    move[:3, 3] = torch.tensor([3.0, 4.0, 0.0], dtype=torch.float64)
    shifted = T_true.clone()
    shifted[:, :, 1] = move @ T_true[:, :, 1]  # each view as view 1's estimate would imply it
    gap = disagreement_mm(shifted, scene.points.cpu())
    torch.testing.assert_close(gap[:, 0, 1], torch.full((2,), 5.0, dtype=torch.float64), atol=1e-6, rtol=0)
    torch.testing.assert_close(gap[:, 1, 0], torch.full((2,), 5.0, dtype=torch.float64), atol=1e-6, rtol=0)
    assert torch.diagonal(gap, dim1=1, dim2=2).abs().max() == 0
    with pytest.raises(ValueError, match="T_hyp"):
        disagreement_mm(T_true[:, 0], scene.points.cpu())
    with pytest.raises(ValueError, match="points"):
        disagreement_mm(T_true, torch.zeros(0, 3))


def test_each_view_starts_from_the_estimate_that_scores_best(pair):
    scene, vol, eps, T, targets, eps_hat, d = pair
    cfg = R.register_preset("paper", {"global_search.scale": 2})
    choice = choose_twists(vol, scene.affine, scene.detector, targets, eps_hat, scene.poses, cfg, offsets=d)
    assert choice.score.shape == (2, 2, 2)
    # the far view of each group starts from its partner's estimate, the near one keeps its own: by the
    # similarity alone, and the starts are the partner's estimate carried through the relation
    assert choice.chosen.tolist() == [[0, 0], [1, 1]]
    hyp = implied_twists(eps_hat, d)
    torch.testing.assert_close(choice.eps_start[0, 1], hyp[0, 1, 0])
    torch.testing.assert_close(choice.eps_start[1, 0], hyp[1, 0, 1])
    before = _mtre(scene, T, scene.poses(eps_hat))
    after = _mtre(scene, T, scene.poses(choice.eps_start))
    assert before[0, 1] > 40 and before[1, 0] > 40, before
    assert after.max() < 8, after
    # deterministic, and a group scored in a batch chooses as it would alone
    # consistent estimates (the truth) imply the same pose twice: the tie keeps each view's own estimate
    tie = choose_twists(vol, scene.affine, scene.detector, targets, eps, scene.poses, cfg, offsets=d)
    assert torch.equal(tie.score[..., 0], tie.score[..., 1])
    assert tie.chosen.tolist() == [[0, 1], [0, 1]]
    again = choose_twists(vol, scene.affine, scene.detector, targets[1:], eps_hat[1:], scene.poses, cfg,
                          offsets=d[1:])  # fmt: skip
    assert torch.equal(again.chosen, choice.chosen[1:])
    torch.testing.assert_close(again.score, choice.score[1:], atol=1e-6, rtol=0)


def test_joint_groups_start_from_one_shared_hypothesis(pair):
    scene, vol, _eps, T, targets, eps_hat, d = pair
    cfg = R.register_preset("paper", {"global_search.scale": 2, "mode": "joint"})
    choice = choose_twists(vol, scene.affine, scene.detector, targets, eps_hat, scene.poses, cfg, offsets=d,
                           mode="joint")  # fmt: skip
    # three hypotheses per group (view 0's, view 1's, their mean), the group's mean score, one choice each
    assert choice.score.shape == (2, 2, 3)
    assert torch.equal(choice.score[:, 0], choice.score[:, 1])
    assert choice.chosen.tolist() == [[0, 0], [1, 1]]  # the near view's estimate beats a mean with the far
    # consistent estimates (the truth): all three hypotheses are one pose, and the tie keeps the views' mean
    tie = choose_twists(vol, scene.affine, scene.detector, targets, _eps, scene.poses, cfg, offsets=d,
                        mode="joint")  # fmt: skip
    assert tie.chosen.tolist() == [[2, 2], [2, 2]]
    start = choice.eps_start - d
    torch.testing.assert_close(start[:, 0], start[:, 1])  # the views stay tied
    T0 = scene.poses(choice.eps_start)
    pm = R.PoseModel.for_scene(scene, T0, mode="joint", twists=d, eps_hat=choice.eps_start)
    assert _mtre(scene, T, pm.initial_poses()).max() < 8


def test_hypothesis_errors_and_options(pair):
    scene, vol, _eps, _T, targets, eps_hat, d = pair
    cfg = R.RegisterConfig()
    with pytest.raises(ValueError, match="NaN"):
        implied_twists(torch.full((1, 2, 6), float("nan")))
    with pytest.raises(ValueError, match=r"\(G, N, 6\)"):
        implied_twists(torch.zeros(2, 6))
    with pytest.raises(ValueError, match="offsets"):
        implied_twists(eps_hat, d[:, :1])
    with pytest.raises(ValueError, match="groups"):
        choose_twists(vol, scene.affine, scene.detector, targets[:1], eps_hat, scene.poses, cfg, offsets=d)
    with pytest.raises(ValueError, match="mode"):
        choose_twists(vol, scene.affine, scene.detector, targets, eps_hat, scene.poses, cfg, mode="tied")
    with pytest.raises(ValueError, match="hypotheses"):
        R.register_preset("paper", {"hypotheses": "partner"})
    p = R.build_parser()
    assert R.register_config_from_args(p.parse_args(["--init-poses", "x.json"])).hypotheses == "own"
    args = p.parse_args(["--init-poses", "x.json", "--hypotheses", "cross"])
    assert R.register_config_from_args(args).hypotheses == "cross"


# ----------------------------------------------------------------------------------------------------------
# the command lines
# ----------------------------------------------------------------------------------------------------------


def test_register_cli_records_the_hypotheses(sim_dir, tiny_models, tmp_path, capsys):
    base = ["--images", str(sim_dir / "view0.npy"), str(sim_dir / "view1.npy"), "--preset", "paper", "--iterations", "2",
            "--device", "cpu", "--hypotheses", "cross"]  # fmt: skip
    # temporal views: their relation is the known twists
    out = tmp_path / "t.json"
    assert R.main(base + ["--checkpoint", str(tiny_models["cross"]), "--twists", str(sim_dir / "truth.json"),
                          "--out", str(out)]) in (0, 1)  # fmt: skip
    views = json.loads(out.read_text())["views"]
    for i, v in enumerate(views):
        h = v["hypotheses"]
        assert h["start_hypothesis"] in (0, 1) and len(h["scores"]) == 2 and h["disagreement_mm"][i] == 0
        assert len(v["twist_regressor"]) == 6  # the regressor's own estimate, whichever start was chosen
    # a fixed PA + LAT rig in joint mode: three hypotheses per group (both views' and their mean), one choice
    out = tmp_path / "f.json"
    fixed = ["--checkpoint", str(tiny_models["fixed"]), "--preset", "paper", "--mode", "joint",
             "--out", str(out)]  # fmt: skip
    assert R.main(base + fixed) in (0, 1, 3)
    views = json.loads(out.read_text())["views"]
    assert len(views[0]["hypotheses"]["scores"]) == 3
    assert views[0]["hypotheses"]["start_hypothesis"] == views[1]["hypotheses"]["start_hypothesis"]
    # without the views' relation, or without a regressor, there is nothing to choose among
    assert R.main(base + ["--checkpoint", str(tiny_models["cross"]), "--out", str(out)]) == 2
    assert "relation" in capsys.readouterr().err
    given = ["--init-poses", str(sim_dir / "init.json"), "--detector", str(sim_dir / "detector.json")]
    assert R.main(base + given + ["--out", str(out)]) == 2
    assert "--checkpoint" in capsys.readouterr().err


def test_evaluate_records_each_views_start_hypothesis(tiny_models, tmp_path, capsys):
    from mvreg import evaluate as E

    out = tmp_path / "ev"
    assert E.main(["--cross", str(tiny_models["cross"]), "--pairs", "2", "--preset", "paper", "--iterations", "2",
                   "--device", "cpu", "--hypotheses", "cross", "--out", str(out)]) == 0  # fmt: skip
    fine = [r for r in json.loads((out / "results.json").read_text())["views"] if r["stage"] == "fine"]
    assert len(fine) == 4
    assert all(r["start_hypothesis"] in (0, 1) and r["disagreement_mm"] > 0 for r in fine)
    assert E.main(["--init-noise", "3,15", "--pairs", "1", "--hypotheses", "cross", "--out", str(out)]) == 2
    assert "--init-noise" in capsys.readouterr().err
    assert "cross-view hypotheses (oracle twists)" in json.loads((out / "results.json").read_text())[
        "registration_by_method"]["cross-view"]
