"""The global stage before fine registration (mvreg.register.global_search): recovery from outside the local
stage's capture range, determinism, batched scores against single renders, tied groups, options."""

import dataclasses
import json

import pytest
import torch

from mvreg import metrics as M
from mvreg import register as R
from mvreg.register import global_search as GS
from mvreg.register import RegistrationProblem
from mvreg.register.global_search import CandidateScorer, candidate_offsets, global_search, translation_grid
from mvreg.sampling import volume_center

from .test_register import _clean_problem

# The local stage: multiscale NCC (5 px windows at 32²), StepLR, the best iterate, 90 iterations (at 60 a
# recovered view is still between 0.3 and 3.5 mm, by rounding: a float64 sum for a float32 one moves it).
def _search(problem, model, cfg):
    """The global stage of ``cfg`` alone."""
    return global_search(problem, model, cfg.global_search, cfg.local.similarity)


LOCAL = {"local.iterations": 90, "local.similarity.measure": "mncc", "local.similarity.patch_size": 5, "local.optimizer.lr_rot": 3e-3, "local.optimizer.lr_trans": 3.0, "local.optimizer.schedule": "step", "local.return_best": True}  # fmt: skip
GLOBAL = {"global_search.candidates": 32, "global_search.keep": 3, "global_search.rounds": 3, "global_search.rot_deg": 8.0, "global_search.trans_mm": 40.0, "global_search.scale": 2}  # fmt: skip


def far_start(mm: float):
    """One pair of clean 32² targets, both views started ``mm`` off along the camera's column axis."""
    scene, vol, _eps, T, targets = _clean_problem(1, 1)
    center = volume_center(tuple(scene.hu.shape), scene.affine)
    offset = torch.tensor([0.0, 0.0, 0.0, mm, 0.0, 0.0], dtype=torch.float64)
    T0 = R.PoseModel.independent(T, center).poses(offset.expand(1, 2, 6))
    return scene, vol, T, targets, T0, center


@pytest.fixture(scope="module")
def far():
    """70 mm off (at 60 mm the local stage alone recovers one machine's float rounding and not another's: too
    close to its capture range)."""
    return far_start(70.0)


def _mtre(scene, T, T_hat):
    return M.pose_errors(T.reshape(-1, 4, 4), T_hat.reshape(-1, 4, 4), scene.points.cpu(), scene.detector)[
        "mtre_3d_mm"
    ]


def test_global_stage_recovers_a_start_the_local_stage_alone_cannot(far):
    scene, vol, T, targets, T0, center = far
    assert (_mtre(scene, T, T0) > 69).all()
    local = R.register(vol, scene.affine, scene.detector, targets, R.PoseModel.independent(T0, center),
                       R.register_preset("paper", {**LOCAL}))  # fmt: skip
    alone = _mtre(scene, T, local.T_world_from_cam)
    assert alone.max() > 20.0, alone  # a local optimum: outside the local stage's capture range
    cfg = R.register_preset("paper", {**LOCAL, **GLOBAL})
    res = R.register(vol, scene.affine, scene.detector, targets, R.PoseModel.independent(T0, center), cfg)
    both = _mtre(scene, T, res.T_world_from_cam)
    assert both.max() < 1.5, both
    assert res.status == [["ok", "ok"]]
    # reported against the given starts, with every track and the one each view kept
    torch.testing.assert_close(res.T_initial, T0)
    gs = res.global_search
    assert gs["score"].shape == (3, 1, 2) and gs["T_world_from_cam"].shape == (3, 1, 2, 4, 4)
    assert (gs["score"][0] >= gs["score_initial"]).all() and (gs["score"][:-1] >= gs["score"][1:]).all()
    torch.testing.assert_close(gs["chosen"], gs["similarity"].argmax(0))
    torch.testing.assert_close(res.similarity, gs["similarity"].amax(0))
    assert gs["candidates"] == 32 + 2 * 3 * 32
    assert res.iterations == [3 * LOCAL["local.iterations"]] and res.time_s > gs["time_s"] > 0
    doc = res.group_json(0)
    assert doc["views"][1]["global_search"]["chosen_track"] == int(gs["chosen"][0, 1])
    json.dumps(doc)


def test_global_search_is_deterministic_under_its_seed_and_batch_invariant(far):
    scene, vol, T, targets, T0, center = far
    cfg = R.register_preset("paper", {**LOCAL, **GLOBAL, "global_search.candidates": 16, "global_search.rounds": 2})
    args = (vol, scene.affine, scene.detector)
    one = _search(RegistrationProblem(*args, targets), R.PoseModel.independent(T0, center), cfg)
    again = _search(RegistrationProblem(*args, targets), R.PoseModel.independent(T0, center), cfg)
    torch.testing.assert_close(one.T_world_from_cam, again.T_world_from_cam, atol=0, rtol=0)
    torch.testing.assert_close(one.score, again.score, atol=0, rtol=0)
    other = _search(RegistrationProblem(*args, targets), R.PoseModel.independent(T0, center), cfg.with_settings({"global_search.seed": 1}))
    assert not torch.equal(other.T_world_from_cam, one.T_world_from_cam)
    # a group searched beside another ends as it does alone (the offsets are shared by every group)
    T2 = torch.cat([T0, T0.flip(1)])
    pair = _search(RegistrationProblem(*args, torch.cat([targets, targets.flip(1)])), R.PoseModel.independent(T2, center), cfg)
    torch.testing.assert_close(pair.T_world_from_cam[:, :1], one.T_world_from_cam, atol=1e-9, rtol=0)
    torch.testing.assert_close(pair.score[:, :1], one.score, atol=1e-6, rtol=0)
    # the offsets: zero first, then the seeded Sobol set at the asked spread, a new set per round
    a, b = candidate_offsets(256, 5.0, 30.0, seed=3, rounds=2)
    assert a.shape == (256, 6) and a[0].abs().max() == 0 and not torch.equal(a[1:], b[1:])
    assert torch.allclose(a[1:, 3:].std(0), torch.full((3,), 30.0, dtype=torch.float64), rtol=0.15)
    assert torch.allclose(a[1:, :3].std(0), torch.full((3,), 5.0 * torch.pi / 180, dtype=torch.float64), rtol=0.15)
    torch.testing.assert_close(candidate_offsets(256, 5.0, 30.0, seed=3, rounds=2)[1], b, atol=0, rtol=0)


@pytest.mark.parametrize("fit_bone", [False, True])
def test_batched_candidate_scores_equal_single_renders(far, fit_bone):
    import warp_drr

    from mvreg.preprocess import border_mask, resize, resize_detector

    scene, vol, _T, targets, T0, center = far
    cfg = R.Similarity("mncc", patch_size=5, border=0.1, fit_bone=fit_bone)
    offs = candidate_offsets(5, 6.0, 30.0, seed=0)[0]
    cands = R.PoseModel.independent(T0.expand(5, 2, 4, 4), center).poses(offs[:, None].expand(5, 2, 6))  # (5, 2)
    flat = targets.reshape(2, 1, 32, 32)
    bone = R.registration_bone(scene) if fit_bone else None
    labels = bone.to(torch.uint8) if fit_bone else None
    batched = CandidateScorer(RegistrationProblem(vol, scene.affine, scene.detector, targets), flat, cfg, 2, labels)(cands)  # (5, 2)
    det = resize_detector(scene.detector, 16, 16)
    kw = {"labels": labels, "channels": (0, 1)} if fit_bone else {}
    drr = warp_drr.DRR(vol, scene.affine, det, method="siddon", check=False, **kw)
    mask = border_mask(16, 16, 0.1)
    for c in range(5):
        for j in range(2):
            tgt = resize(flat[j : j + 1], (16, 16))
            with torch.no_grad():
                img = drr(cands[c, j : j + 1].float())
                if fit_bone:
                    img = R.bone_fit(tgt, mask)(img)[0]
                want = R.similarity_target(tgt, "mncc", 3, 0.5, mask)(img)
            torch.testing.assert_close(batched[c, j], want[0].double(), atol=1e-5, rtol=0)


def test_global_search_of_a_tied_group_moves_its_views_together():
    scene, vol, eps, _T, targets = _clean_problem(1, 3)
    d = eps - eps[:, :1]
    eps_hat = eps + torch.tensor([0.05, -0.04, 0.03, 25.0, -20.0, 15.0], dtype=torch.float64)
    A, B = scene.T_world_from_iso, scene.view_references(2)
    pm = R.PoseModel.tied_from_twists(eps_hat, A, B, d)
    cfg = R.register_preset("paper", {"global_search.candidates": 12, "global_search.keep": 2, "global_search.rounds": 2, "global_search.scale": 2})
    found = _search(RegistrationProblem(vol, scene.affine, scene.detector, targets), pm, cfg)
    assert found.model.tied and found.model.shape == (2, 2)
    # a group's score is its views' mean; the views stay tied through the known twists
    assert torch.equal(found.score[..., 0], found.score[..., 1])
    back = R.PoseModel.tied_from_poses(found.T_world_from_cam.reshape(2, 2, 4, 4), A, B, d.repeat(2, 1, 1))
    torch.testing.assert_close(back.poses(back.x0), found.T_world_from_cam.reshape(2, 2, 4, 4), atol=1e-6, rtol=0)
    res = R.register(vol, scene.affine, scene.detector, targets, pm,
                     cfg.with_settings({"local.iterations": 10, "mode": "joint"}))  # fmt: skip
    assert res.global_search["chosen"][0, 0] == res.global_search["chosen"][0, 1]


def test_global_options_and_config_errors():
    p = R.build_parser()
    sets = ["global_search.candidates=16", "global_search.rot_deg=4", "register.global_search.trans_mm=20",
            "global_search.keep=2", "global_search.rounds=4", "global_search.scale=2", "global_search.seed=7"]
    args = p.parse_args(["--init-poses", "x.json", *[a for s in sets for a in ("--set", s)]])
    search = R.register_config_from_args(args).global_search
    assert search == R.GlobalSearch(candidates=16, rounds=4, keep=2, rot_deg=4.0, trans_mm=20.0, scale=2, seed=7)
    assert R.register_config_from_args(p.parse_args(["--init-poses", "x.json", "--preset", "paper"])).global_search is None
    assert R.register_config_from_args(p.parse_args(["--init-poses", "x.json"])).global_search == R.GlobalSearch(
        candidates=64, keep=1, rot_deg=4.0, trans_mm=30.0, scale=2)  # auto on temporal views: temporal's
    assert R.register_preset("paper").global_search is None
    with pytest.raises(ValueError, match="global_search.trans_mm must be float"):
        R.register_config_from_args(p.parse_args(["--init-poses", "x.json", "--set", "global_search.trans_mm=3,4"]))
    with pytest.raises(ValueError, match="unknown key 'noise'; valid keys here: candidates"):
        R.register_config_from_args(p.parse_args(["--init-poses", "x.json", "--set", "global_search.noise=3"]))
    with pytest.raises(ValueError, match="global_search.keep"):
        R.register_preset("paper", {"global_search.candidates": 4, "global_search.keep": 5})
    with pytest.raises(ValueError, match="global_search.candidates"):
        R.register_preset("paper", {"global_search.candidates": -1})
    with pytest.raises(ValueError, match="no spread"):
        R.register_preset("paper", {"global_search.candidates": 8, "global_search.rot_deg": 0.0, "global_search.trans_mm": 0.0})
    with pytest.raises(ValueError, match="global_search.shrink"):
        R.register_preset("paper", {"global_search.shrink": 0.0})


# A start 90 mm and -60 mm off along the camera's column and row axes: far outside the random rounds' spread.
GRID = {"global_search.grid.points": 5, "global_search.grid.spacing_mm": 50.0, "global_search.grid.scale": 2}
GRID_PART = {"points": 5, "spacing_mm": 50.0, "scale": 2}
FEW = {"global_search.candidates": 16, "global_search.keep": 1, "global_search.rounds": 2, "global_search.rot_deg": 3.0, "global_search.trans_mm": 10.0, "global_search.scale": 2}  # fmt: skip


@pytest.fixture(scope="module")
def very_far():
    scene, vol, _eps, T, targets = _clean_problem(1, 1)
    center = volume_center(tuple(scene.hu.shape), scene.affine)
    offset = torch.tensor([0.0, 0.0, 0.0, 90.0, -60.0, 0.0], dtype=torch.float64)
    T0 = R.PoseModel.independent(T, center).poses(offset.expand(1, 2, 6))
    return scene, vol, T, targets, T0, center


def test_translation_grid_recovers_a_start_the_random_rounds_cannot(very_far):
    scene, vol, T, targets, T0, center = very_far
    assert (_mtre(scene, T, T0) > 100).all()
    rounds = R.register(vol, scene.affine, scene.detector, targets, R.PoseModel.independent(T0, center),
                        R.register_preset("paper", {**LOCAL, **FEW}))  # fmt: skip
    assert _mtre(scene, T, rounds.T_world_from_cam).max() > 10.0  # no random offset of 10 mm gets there
    cfg = R.register_preset("paper", {**LOCAL, **FEW, **GRID})
    res = R.register(vol, scene.affine, scene.detector, targets, R.PoseModel.independent(T0, center), cfg)
    assert _mtre(scene, T, res.T_world_from_cam).max() < 1.5
    assert res.global_search["candidates"] == 125 + 16 * 2
    # the start's own score is reported, not the grid's best
    assert (res.global_search["score"][0] > res.global_search["score_initial"]).all()
    again = R.register(vol, scene.affine, scene.detector, targets, R.PoseModel.independent(T0, center), cfg)
    torch.testing.assert_close(again.T_world_from_cam, res.T_world_from_cam, atol=0, rtol=0)


def test_translation_grid_is_chunk_and_batch_invariant_and_keeps_a_group_tied(very_far, monkeypatch):
    scene, vol, T, targets, T0, center = very_far
    cfg = R.register_preset("paper", {**LOCAL, **FEW, **GRID})
    args = (vol, scene.affine, scene.detector)
    one = _search(RegistrationProblem(*args, targets), R.PoseModel.independent(T0, center), cfg)
    monkeypatch.setattr(GS, "GRID_PIXELS_PER_RENDER", 3 * 2 * 16 * 16)  # 3 candidates per render
    chunked = _search(RegistrationProblem(*args, targets), R.PoseModel.independent(T0, center), cfg)
    torch.testing.assert_close(chunked.T_world_from_cam, one.T_world_from_cam, atol=1e-9, rtol=0)
    T2 = torch.cat([T0, T0.flip(1)])
    pair = _search(RegistrationProblem(*args, torch.cat([targets, targets.flip(1)])), R.PoseModel.independent(T2, center),
                         cfg)
    torch.testing.assert_close(pair.T_world_from_cam[:, :1], one.T_world_from_cam, atol=1e-9, rtol=0)
    # a tied pair (the joint mode): one translation for both views, its score their mean; recovered with the
    # grid, lost without it
    s2, vol2, eps, _T, tgt2 = _clean_problem(1, 3)
    d = eps - eps[:, :1]
    start = eps + torch.tensor([0.0, 0.0, 0.0, 80.0, 0.0, -70.0], dtype=torch.float64)
    pm = R.PoseModel.tied_from_twists(start, s2.T_world_from_iso, s2.view_references(2), d)
    found = _search(RegistrationProblem(vol2, s2.affine, s2.detector, tgt2), pm, cfg)
    assert torch.equal(found.score[..., 0], found.score[..., 1])
    truth = s2.poses(eps)
    for grid, worst in ((False, 50.0), (True, 1.5)):
        joint = cfg.with_settings({"mode": "joint", "global_search.grid": GRID_PART if grid else None})
        res = R.register(vol2, s2.affine, s2.detector, tgt2, pm, joint)
        err = _mtre(s2, truth, res.T_world_from_cam)
        assert (err < worst).all() if grid else (err > worst).all(), (grid, err)


def test_translation_grid_offsets_options_and_errors():
    g = translation_grid(3, 20.0)
    assert g.shape == (27, 6) and g[:, :3].abs().max() == 0 and g[13].abs().max() == 0
    assert sorted(set(g[:, 3].tolist())) == [-20.0, 0.0, 20.0] and len({tuple(r) for r in g.tolist()}) == 27
    with pytest.raises(ValueError, match="odd"):
        translation_grid(4, 20.0)
    p = R.build_parser()
    argv = ["--init-poses", "x.json", "--preset", "rig", "--set", "register.global_search.grid.points=7",
            "--set", "register.global_search.grid.spacing_mm=40", "--set", "global_search.grid.scale=8"]  # fmt: skip
    cfg = R.register_config_from_args(p.parse_args(argv))
    assert cfg.global_search.grid == R.Grid(points=7, spacing_mm=40.0, scale=8)
    assert R.register_preset("rig").global_search.grid is None and R.register_preset("paper").global_search is None
    bad_configs = (({"points": 4}, "odd"), ({"points": 1}, "odd"),
                   ({"spacing_mm": 0.0}, "spacing"), ({"scale": 0}, "the grid's scale"))  # fmt: skip
    for bad, match in bad_configs:
        with pytest.raises(ValueError, match=match):
            R.Grid(**bad)
    # a grid is the global stage's first round: giving one creates the global stage around it
    made = R.register_preset("paper", {"global_search.grid.points": 5})
    assert made.global_search == R.GlobalSearch(grid=R.Grid(points=5))


def test_grid_maxima_are_separate_peaks_best_first_then_the_best_other_points():
    n = 5
    axis = torch.arange(n, dtype=torch.float64)
    x = torch.stack(torch.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)

    def bump(at, height):
        return height * torch.exp(-((x - torch.tensor(at, dtype=torch.float64)) ** 2).sum(1))

    one = bump((0, 0, 0), 1.0) + bump((3, 3, 3), 2.0)  # two peaks; (3, 3, 3) the higher
    two = bump((4, 0, 2), 1.0)  # one peak: its best neighbours follow it
    score = torch.stack([one, two], 1)[..., None]  # (125, G=2, N=1)
    score[7, 1, 0] = float("nan")
    idx = GS.grid_maxima(score, n, 3)
    assert idx.shape == (3, 2, 1)
    assert [tuple(x[i].tolist()) for i in idx[:2, 0, 0]] == [(3, 3, 3), (0, 0, 0)]
    assert tuple(x[idx[0, 1, 0]].tolist()) == (4, 0, 2)
    assert abs(float((x[idx[1, 1, 0]] - x[idx[0, 1, 0]]).abs().sum()) - 1) < 1e-9  # a neighbour, not a peak
    assert int(GS.grid_maxima(score, n, 125)[-1, 1, 0]) == 7  # NaN last
    with pytest.raises(ValueError, match="centres"):
        GS.grid_maxima(score, n, 0)


def test_grid_keep_refines_every_maximum_and_the_retry_grid_only_runs_for_pairs_below(very_far):
    scene, vol, T, targets, T0, center = very_far
    start = R.PoseModel.independent(T0, center)
    cfg = R.register_preset("paper", {**LOCAL, **FEW, **GRID, "global_search.grid.keep": 2})
    res = R.register(vol, scene.affine, scene.detector, targets, start, cfg)
    assert _mtre(scene, T, res.T_world_from_cam).max() < 1.5
    assert res.global_search["candidates"] == 125 + 2 * 16 * 2  # both maxima searched by both rounds
    assert res.global_search["similarity"].shape == (2, 1, 2)
    assert res.global_search["score"].shape == (2, 1, 2)
    # the retry grid: the first run (no grid) is lost, the retry with the grid recovers it
    retry = R.register_preset("paper", {**LOCAL, **FEW, "retries.grid.spacing_mm": 50.0, "retries.grid.scale": 2, "retries.count": 1, "retries.below": 0.999, "retries.widen": 1.0, "retries.grid.points": 5})  # fmt: skip
    res = R.register(vol, scene.affine, scene.detector, targets, start, retry)
    assert _mtre(scene, T, res.T_world_from_cam).max() < 1.5
    assert res.retries["retried"].tolist() == [[True]] and res.retries["chosen"].tolist() == [[1, 1]]
    first = res.retries["similarity"][0]
    assert (res.similarity.double().cpu() > first).all()
    # beside a group started at the truth (above the threshold: not retried) it ends as it does alone
    both = R.register(vol, scene.affine, scene.detector, torch.cat([targets, targets]),
                      R.PoseModel.independent(torch.cat([T, T0]), center), retry)  # fmt: skip
    assert both.retries["retried"].tolist() == [[False, True]]
    torch.testing.assert_close(both.T_world_from_cam[1], res.T_world_from_cam[0], atol=1e-6, rtol=0)


def test_grid_keep_and_retry_grid_options_and_errors():
    p = R.build_parser()
    argv = ["--init-poses", "x.json", "--preset", "rig", "--set", "retries.grid.keep=3",
            "--set", "register.retries.grid.points=9"]  # fmt: skip
    cfg = R.register_config_from_args(p.parse_args(argv))
    assert (cfg.retries.grid.keep, cfg.retries.grid.points, cfg.global_search.grid) == (3, 9, None)
    bad_configs = (({"keep": 0}, "the grid's keep must"), ({"points": 3, "keep": 28}, "27 points"),
                   ({"points": 4}, "odd"))  # fmt: skip
    for bad, match in bad_configs:
        with pytest.raises(ValueError, match=match):
            R.Grid(**bad)
    with pytest.raises(ValueError, match="27 points"):
        R.register_preset("rig", {"retries.grid.points": 3, "retries.grid.keep": 28})
    # --retries 0 turns rig's retries off, its retry grid with them
    argv = ["--init-poses", "x.json", "--preset", "rig", "--retries", "0"]
    off = R.register_config_from_args(p.parse_args(argv))
    assert off.retries is None
    assert "translation grid" not in off.describe(True)
    assert "a translation grid of 11³" in R.register_preset("rig").describe(True)
