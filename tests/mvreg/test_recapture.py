"""The recapture stage (mvreg.register.stages.RecaptureStage): a view left below the verification threshold is
searched again on its own, from its own start, after a rotation grid, and keeps the new pose only where its
verification score rises; the grids (translation or rotation) it uses; the body coverage of a view
(mvreg.metrics.body_coverage) and the in-field / out-of-field split of benchmarks/temporal_pairs.py."""

import json
import math

import pytest
import torch

from mvreg import metrics as M
from mvreg import register as R
from mvreg.register.global_search import grid_offsets, offset_grid, translation_grid
from mvreg.sampling import volume_center
from tests._benchmarks import load_benchmark

from .test_global_search import GLOBAL, LOCAL, _mtre
from .test_register import _clean_problem

# the verdict comes from the verification score, not from how far a view moved
VERIFY = {"checks.verify_below": 0.9, "checks.max_move_mm": 0}
# a small recapture grid (5³ rotations 8° apart, ±16°, its 2 best maxima, at half the image size): the 30°
# start below is within the grid's reach plus the global search's spread, and it stays fast on a CPU
RECAPTURE = {"recapture.below": 0.9, "recapture.grid.points": 5, "recapture.grid.keep": 2, "recapture.grid.scale": 2}


@pytest.fixture(scope="module")
def turned():
    """One pair of clean 32² targets: view 0 starts 6 mm off along the camera's column axis, view 1 30° off
    in rotation (about the CT centre: outside the global search's 8° spread)."""
    scene, vol, _eps, T, targets = _clean_problem(1, 1)
    center = volume_center(tuple(scene.hu.shape), scene.affine)
    offsets = torch.tensor([[[0.0, 0.0, 0.0, 6.0, 0.0, 0.0], [math.pi * 30 / 180, 0.0, 0.0, 0.0, 0.0, 0.0]]],
                           dtype=torch.float64)  # fmt: skip
    T0 = R.PoseModel.independent(T, center).poses(offsets)
    return scene, vol, T, targets, T0, center


def _run(turned, settings, T0=None, targets=None):
    scene, vol, T, tg, T0_, center = turned
    T0 = T0_ if T0 is None else T0
    targets = tg if targets is None else targets
    cfg = R.register_preset("paper", {**LOCAL, **GLOBAL, **VERIFY, **settings})
    return R.register(vol, scene.affine, scene.detector, targets, R.PoseModel.independent(T0, center), cfg)


@pytest.fixture(scope="module")
def without(turned):
    return _run(turned, {})


@pytest.fixture(scope="module")
def recaptured(turned):
    return _run(turned, RECAPTURE)


def test_a_view_30_degrees_off_is_lost_without_the_recapture_stage(turned, without):
    scene, _vol, T, _tg, T0, _c = turned
    start = _mtre(scene, T, T0)
    assert start[0] == pytest.approx(6.0, abs=1e-6) and start[1] > 20.0, start
    err = _mtre(scene, T, without.T_world_from_cam)
    assert err[0] < 1.0 and err[1] > 20.0, err  # the global search's spread does not reach 30°...
    assert without.status == [["ok", "warning"]] and without.reasons[0][1].startswith("not verified")
    assert without.verification[0, 0] >= 0.9 > without.verification[0, 1]  # ...and the verification says so
    assert without.recapture is None


def test_the_recapture_stage_recovers_a_view_30_degrees_off(turned, without, recaptured):
    scene, _vol, T, _tg, T0, _c = turned
    res = recaptured
    err = _mtre(scene, T, res.T_world_from_cam)
    assert err.max() < 1.5, err
    assert res.status == [["ok", "ok"]] and res.reasons == [["", ""]]
    assert (res.verification >= 0.9).all()
    # only the view below the threshold was searched again; the verified one is left bit for bit as it was
    rc = res.recapture
    assert rc["searched"].tolist() == [[False, True]] and rc["won"].tolist() == [[False, True]]
    assert rc["score"].shape == (2, 1, 2) and rc["score"].dtype == torch.float64
    assert math.isnan(rc["score"][1, 0, 0]) and not math.isnan(rc["score"][1, 0, 1])
    torch.testing.assert_close(rc["score"][0], without.verification, atol=1e-12, rtol=0)  # before
    assert rc["score"][1, 0, 1] > rc["score"][0, 0, 1]  # kept because it rose
    torch.testing.assert_close(rc["score"][1, 0, 1], res.verification[0, 1], atol=1e-9, rtol=0)
    torch.testing.assert_close(res.T_world_from_cam[0, 0], without.T_world_from_cam[0, 0], atol=0, rtol=0)
    torch.testing.assert_close(res.T_initial, T0)  # reported against the given starts
    # the recapture's iterations and time are added to the run's
    assert res.iterations[0] > without.iterations[0] and res.time_s > 0
    doc = res.group_json(0)
    v0, v1 = doc["views"][0]["recapture"], doc["views"][1]["recapture"]
    assert v0 == {"searched": False, "score_before": pytest.approx(float(rc["score"][0, 0, 0])),
                  "score_after": None, "kept": False}  # fmt: skip
    assert v1["searched"] and v1["kept"] and v1["score_after"] > v1["score_before"]
    json.loads(json.dumps(doc, allow_nan=False))


def test_the_recapture_stage_is_deterministic(turned, recaptured):
    again = _run(turned, RECAPTURE)
    torch.testing.assert_close(again.T_world_from_cam, recaptured.T_world_from_cam, atol=0, rtol=0)
    assert again.recapture["won"].tolist() == recaptured.recapture["won"].tolist()


def test_a_view_recaptured_in_a_batch_ends_as_it_does_alone(turned, recaptured):
    """Each searched view is a one-view group of its own: a pair beside another (here one started at the
    truth, which is not searched) ends as it does alone."""
    _scene, _vol, T, targets, T0, _c = turned
    both = _run(turned, RECAPTURE, T0=torch.cat([T, T0]), targets=torch.cat([targets, targets]))
    assert both.recapture["searched"].tolist() == [[False, False], [False, True]]
    assert both.recapture["won"].tolist() == [[False, False], [False, True]]
    assert both.status == [["ok", "ok"], ["ok", "ok"]]
    torch.testing.assert_close(both.T_world_from_cam[1], recaptured.T_world_from_cam[0], atol=1e-6, rtol=0)


def test_the_recapture_config_and_its_options():
    with pytest.raises(ValueError, match="recapture stage .* needs a global search"):
        R.register_preset("paper", {**VERIFY, "recapture.grid.points": 5})  # no global search
    with pytest.raises(ValueError, match="recapture stage .* independent views"):
        R.register_preset("paper", {**GLOBAL, **VERIFY, "recapture.grid.points": 5, "mode": "joint"})
    with pytest.raises(ValueError, match="recapture.below must be a verification score"):
        R.Recapture(below=1.5)
    # its own threshold: the status threshold (checks.verify_below) may be off
    assert R.register_preset("paper", {**GLOBAL, "recapture.grid.points": 5}).recapture.below == 0.82
    cfg = R.register_preset("paper", {**GLOBAL, **VERIFY, **RECAPTURE})
    grid = R.Grid(axes="rotation", points=5, spacing_deg=8.0, scale=2, keep=2)
    assert cfg.recapture == R.Recapture(below=0.9, grid=grid)
    assert "views verified below 0.9 searched again after a rotation grid of 5³ (8°, 1/2, 2 maxima)" in cfg.describe(False)
    # the temporal preset's default: a 7³ rotation grid 8° apart, its 4 best maxima; recapture=none removes it
    temporal = R.register_preset("temporal")
    assert temporal.recapture == R.Recapture(below=0.9) and temporal.checks.verify_below == 0.9
    assert temporal.checks.verify_measure == "gc"  # the recapture stage's score is the verification's
    assert temporal.retries.below == 0.9 and temporal.retries.score == "verification" and not temporal.retries.flag
    assert temporal.drr.pyramid
    assert R.Recapture().grid == R.Grid(axes="rotation", points=7, spacing_deg=8.0, keep=4)
    said = temporal.describe(False)
    assert "views verified below 0.9 searched again after a rotation grid" in said and "verified by gc >= 0.9" in said
    assert "the views still below it not flagged" in said
    assert R.register_preset("temporal", {"recapture": "none"}).recapture is None
    p = R.build_parser()
    args = p.parse_args(["--init-poses", "x.json", "--preset", "temporal", "--set", "recapture=none"])
    assert R.register_config_from_args(args).recapture is None
    assert R.register_preset("paper").recapture is None  # the paper's setting: no recapture


def test_grids_of_translations_or_rotations():
    g = offset_grid(3, 0.1, "rotation")
    assert g.shape == (27, 6) and g.dtype == torch.float64
    assert g[13].abs().max() == 0  # the start at the centre
    assert g[:, 3:].abs().max() == 0  # no translation
    assert set(g[:, :3].flatten().tolist()) == {-0.1, 0.0, 0.1}
    assert len({tuple(r) for r in g[:, :3].tolist()}) == 27  # every combination once
    t = offset_grid(3, 5.0)  # translation by default
    assert t[:, :3].abs().max() == 0 and set(t[:, 3:].flatten().tolist()) == {-5.0, 0.0, 5.0}
    torch.testing.assert_close(translation_grid(5, 20.0), offset_grid(5, 20.0, "translation"), atol=0, rtol=0)
    with pytest.raises(ValueError, match="axes"):
        offset_grid(3, 0.1, "spin")
    with pytest.raises(ValueError, match="odd number"):
        offset_grid(4, 0.1, "rotation")
    # a Grid's offsets: degrees for a rotation grid, mm for a translation one
    torch.testing.assert_close(grid_offsets(R.Grid(axes="rotation", points=3, spacing_deg=10.0)),
                               offset_grid(3, math.radians(10.0), "rotation"), atol=0, rtol=0)  # fmt: skip
    torch.testing.assert_close(grid_offsets(R.Grid(points=3, spacing_mm=7.0)), translation_grid(3, 7.0),
                               atol=0, rtol=0)  # fmt: skip
    # a rotation grid reaches at most 90° from its centre: (points - 1) / 2 x spacing_deg
    assert grid_offsets(R.Grid(axes="rotation", points=7, spacing_deg=30.0))[:, :3].abs().max() == pytest.approx(
        math.pi / 2)
    with pytest.raises(ValueError, match="spacing_deg"):
        R.Grid(axes="rotation", points=7, spacing_deg=31.0)  # 93°
    with pytest.raises(ValueError, match="spacing_deg"):
        R.Grid(axes="rotation", points=3, spacing_deg=0.0)
    with pytest.raises(ValueError, match="axes"):
        R.Grid(axes="spin")
    assert R.Grid(points=25, spacing_mm=10.0).points == 25  # a translation grid ignores spacing_deg
    assert R.Grid().describe() == "a translation grid of 11³ (50 mm, 1/4, 1 maxima)"
    assert R.Grid(axes="rotation", points=7, spacing_deg=8.0, keep=4).describe() == (
        "a rotation grid of 7³ (8°, 1/4, 4 maxima)")  # fmt: skip


def test_body_coverage_at_the_true_poses_and_out_of_the_field():
    scene, _vol, _eps, T, _tg = _clean_problem(1, 1)
    cover = M.body_coverage(scene.hu, scene.affine, scene.detector, T)
    assert cover.shape == T.shape[:-2] == (1, 2) and cover.dtype == torch.float64
    assert ((cover > 0.5) & (cover <= 1)).all(), cover  # measured 1.0 and 0.97
    assert (cover >= M.IN_FIELD_COVERAGE).all()
    # 5 m along the camera's column axis: nothing of the body on the detector
    far = T.clone()
    far[..., :3, 3] += 5000.0 * T[..., :3, 0]
    assert M.body_coverage(scene.hu, scene.affine, scene.detector, far).tolist() == [[0.0, 0.0]]
    # any leading shape; a pixel needs min_mm of body on its ray
    stack = torch.stack([T, far])  # (2, 1, 2, 4, 4)
    both = M.body_coverage(scene.hu, scene.affine, scene.detector, stack, size=16)
    assert both.shape == (2, 1, 2) and both[1].abs().max() == 0 and (both[0] > 0.5).all()
    flat = M.body_coverage(scene.hu, scene.affine, scene.detector, T[0])
    assert flat.shape == (2,)
    torch.testing.assert_close(flat, cover[0], atol=0, rtol=0)
    assert M.body_coverage(scene.hu, scene.affine, scene.detector, T, min_mm=1e6).abs().max() == 0


def test_temporal_pairs_reports_the_views_in_the_field_apart():
    tp = load_benchmark("temporal_pairs")
    cut = tp.IN_FIELD_COVERAGE
    assert cut == M.IN_FIELD_COVERAGE == 0.1
    assert tp.in_field({"body_coverage": cut}) and not tp.in_field({"body_coverage": 0.0999})
    assert tp.in_field({})  # records without the measure count as in the field
    # (mTRE, status, verification, body coverage or None): 4 in the field, 2 out of it
    fine = [(0.2, "ok", 0.95, 0.9), (0.5, "warning", 0.85, 0.5), (30.0, "ok", 0.92, 0.8),
            (2.0, "ok", 0.93, None), (50.0, "warning", 0.4, 0.05), (80.0, "ok", 0.91, 0.0)]  # fmt: skip
    recs = []
    for k, (e, st, v, cov) in enumerate(fine):
        r = {"stage": "fine", "counted": True, "pair": k // 2, "mtre_3d_mm": e, "status": st,
             "verification_score": v, "wall_per_pair_s": 2.0}  # fmt: skip
        if cov is not None:
            r["body_coverage"] = cov
        recs.append(r)
    recs += [{**r, "stage": "coarse", "mtre_3d_mm": 50.0, "status": "ok"} for r in recs]
    recs.append({**recs[0], "counted": False, "body_coverage": 0.0, "status": "warning"})  # not counted
    row = tp.variant_row("x", ["--preset", "temporal"], recs, 9.0)
    assert (row["views"], row["flagged"], row["over_10mm_ok"], row["under_1mm_flagged"]) == (6, 2, 2, 1)
    f, o = row["in_field"], row["out_of_field"]
    assert (f["views"], f["flagged"], f["over_10mm_ok"], f["under_1mm_flagged"]) == (4, 1, 1, 1)
    assert f["fine"]["n"] == 4 and f["fine"]["median"] == pytest.approx(1.25)
    assert f["fine"]["under_1mm_pct"] == pytest.approx(50.0)
    assert f["fine"]["over_10mm_pct"] == pytest.approx(25.0)
    sweep = {s["threshold"]: s for s in f["sweep"]}
    at = sweep[0.9]
    assert (at["over_10mm"], at["over_10mm_passed"], at["under_1mm_flagged"]) == (1, 1, 1)
    assert o == {"views": 2, "flagged": 1}
    table = tp.format_tables([row], [])
    assert "views in the field" in table and "of them flagged" in table and ">= 0.1 of the detector" in table
    # every view out of the field: nothing in it to measure, the table says so with dashes
    out = [{**r, "body_coverage": 0.0} for r in recs]
    empty = tp.variant_row("y", [], out, 1.0)
    assert empty["in_field"]["views"] == 0 and empty["in_field"]["fine"]["median"] is None
    assert empty["in_field"]["over_10mm_ok"] == empty["in_field"]["under_1mm_flagged"] == 0
    assert empty["out_of_field"] == {"views": 6, "flagged": 2}
    assert "views in the field" in tp.format_tables([row, empty], [])


def test_the_result_times_each_stage_in_order(without, recaptured):
    # stage_s: the setup, each stage that ran (named by its class), then the checks; wall seconds, all of them
    assert list(without.stage_s) == ["setup", "global", "checks"]
    assert list(recaptured.stage_s) == ["setup", "global", "recapture", "checks"]
    for res in (without, recaptured):
        assert all(isinstance(s, float) and s >= 0.0 for s in res.stage_s.values())
        assert res.stage_s["global"] > 0.0
    # the recapture stage searched a view again (a global search and local stages): more than the checks cost
    assert recaptured.stage_s["recapture"] > recaptured.stage_s["checks"]
    assert recaptured.group_json(0)["stage_s"] == recaptured.stage_s
