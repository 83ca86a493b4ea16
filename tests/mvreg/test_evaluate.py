"""The evaluation: pair sampling, simulation, aggregation into the paper's tables, and a tiny end-to-end run."""

import json
import math

import pytest
import torch

from mvreg import evaluate as E
from mvreg import se3
from mvreg.simulate import xrays as simulate_xrays
from mvreg.register import register_preset
from mvreg.sampling import volume_center


def test_aggregate_and_tables_by_hand():
    rows = []
    for ct, vals in (("CT1", [0.5, 1.5]), ("CT2", [0.2, 0.4, 3.0, 0.9])):
        for j, v in enumerate(vals):
            for method in ("single-view (baseline)", "cross-view"):
                k = 2.0 if method.startswith("single") else 1.0
                for stage, f in (("coarse", 10.0), ("fine", 1.0)):
                    x = v * k * f
                    rows.append(
                        {"ct": ct, "method": method, "stage": stage, "counted": True, "status": "ok",
                         "pair": j // 2, "image": f"{ct}/{j}",
                         "mtre_3d_mm": x, "mrpe_mm": x / 2, "diffpose_error": x / 4, "rot_deg": 0.1, "trans_mm": x}
                    )  # fmt: skip
    rows.append({**rows[0], "counted": False, "mtre_3d_mm": 1e6})  # an uncounted duplicate must not count
    s = E.aggregate(rows)
    fine = s["per_ct"]["CT2"]["cross-view"]["fine"]
    assert fine["n"] == 4 and fine["mtre_3d_mm"]["mean"] == pytest.approx(1.125)
    assert fine["smrsr_3d"] == 75.0  # 0.2, 0.4, 0.9 of 0.2, 0.4, 3.0, 0.9 are under 1 mm
    assert fine["smrsr_mpd"] == 75.0  # halves: 0.1, 0.2, 1.5, 0.45
    assert fine["smrsr_diffpose"] == 100.0  # quarters: all under 1
    assert s["per_ct"]["CT2"]["cross-view"]["coarse"]["smrsr_diffpose"] == 25.0  # 0.5, 1, 7.5, 2.25
    assert (fine["pairs"], fine["images"]) == (2, 4)
    tot = s["total"]["single-view (baseline)"]["fine"]
    vals = [1.0, 3.0, 0.4, 0.8, 6.0, 1.8]
    assert tot["mtre_3d_mm"]["mean"] == pytest.approx(sum(vals) / 6)
    assert tot["mtre_3d_mm"]["std"] == pytest.approx(torch.tensor(vals).std(unbiased=False).item())
    assert tot["smrsr_3d"] == pytest.approx(100 * 2 / 6)
    md = E.markdown_tables(s)
    assert "Table I — 3D mTRE (mm) and SMRSR" in md and "Table II" in md and "after fine registration" in md
    assert "| **Total** | 3 / 6 |" in md and "| CT2 (x) | 2 / 4 |" not in md and "| CT2 | 2 / 4 |" in md
    assert "DiffPose evaluator (×0.194)" in md and "not a distance" in md and "mean projection distance" in md
    assert "1.12 ± 1.11" in md  # CT2 cross-view after: mean 1.125, population std 1.1122



def test_tables_count_flagged_views_and_far_views_reported_ok():
    def row(mm, status, stage="fine"):
        return {"ct": "CT1", "method": "cross-view", "stage": stage, "counted": True, "status": status, "pair": 0,
                "image": f"{mm}{status}", "mtre_3d_mm": mm, "mrpe_mm": mm, "diffpose_error": mm, "rot_deg": 0.0,
                "trans_mm": mm}  # fmt: skip

    rows = [row(300.0, "ok", stage="coarse"), row(0.1, "ok"), row(0.2, "warning"), row(40.0, "ok"),
            row(math.nan, "ok"), row(300.0, "failed")]  # fmt: skip
    s = E.aggregate(rows)
    fine = s["total"]["cross-view"]["fine"]
    assert (fine["n"], fine["failed"], fine["warnings"], fine["over_10mm_ok"]) == (5, 1, 1, 2)  # NaN is far
    md = E.markdown_tables(s)
    assert "flagged (not ok) | cross-view: over 10 mm reported ok |" in md.split("Other errors, after fine")[1]
    last = [line for line in md.splitlines() if line.startswith("| **Total**")][-1]  # other errors, fine
    assert last.endswith("| 1/5 | 2/5 | 2/5 |")  # failed, flagged (not ok), over 10 mm reported ok

def test_sampled_pairs_and_simulated_images():
    from mvreg import training_config as C
    from mvreg.scene import build_scene_from_config
    from mvreg.degrade import Degradation

    cfg = C.preset("cpu")
    cfg.data.phantom_shape, cfg.detector.size = (24, 24, 24), 24
    scene = build_scene_from_config(cfg.validate(), torch.device("cpu"))
    eps, T = simulate_xrays.sample_pairs(scene, cfg.sampling, 3, torch.Generator().manual_seed(0))
    assert eps.shape == (3, 2, 6) and T.shape == (3, 2, 4, 4)
    se3.check_transform(T)
    torch.testing.assert_close(T, scene.poses(eps))
    clean = simulate_xrays.simulate_images(scene, T, Degradation.none(), generator=torch.Generator().manual_seed(0))
    import warp_drr

    want = warp_drr.DRR(warp_drr.hu_to_mu(scene.hu), scene.affine, scene.detector)(
        T.reshape(-1, 4, 4).float()
    )
    torch.testing.assert_close(clean.reshape(-1, 1, 24, 24), want)
    noisy = simulate_xrays.simulate_images(scene, T, Degradation(), generator=torch.Generator().manual_seed(0))
    assert noisy.shape == (3, 2, 1, 24, 24) and torch.isfinite(noisy).all()
    # perturbation about the centre with the requested spread
    center = volume_center(tuple(scene.hu.shape), scene.affine)
    many = T[:1, :1].expand(400, 1, 4, 4)
    P = E.perturb_poses(many, center, 2.0, 10.0, torch.Generator().manual_seed(1))
    ang = se3.geodesic_rotation(many, P).flatten() * 180 / math.pi
    assert ang.mean().item() == pytest.approx(
        2.0 * math.sqrt(8 / math.pi), rel=0.15
    )  # chi with 3 dof, σ = 2°


def test_evaluate_end_to_end_with_initial_poses(tmp_path):
    out = tmp_path / "ev"
    rc = E.main(
        ["--init-noise", "1,5", "--pairs", "2", "--size", "24", "--phantom-shape", "24", "--phantom-seeds", "0,1",
         "--iterations", "10", "--set", "register.local.optimizer.schedule=step", "--device", "cpu", "--out", str(out), "--figures"]
    )  # fmt: skip
    assert rc == 0
    doc = json.loads((out / "results.json").read_text())
    assert doc["format"] == "mvreg-evaluation-v1" and set(doc["cts"]) == {"CT1", "CT2"}
    assert len(doc["views"]) == 2 * 2 * 2 * 2  # CTs × pairs × views × stages
    s = doc["summary"]["total"]["perturbed truth"]
    assert s["initial"]["n"] == 8 and s["fine"]["n"] == 8
    assert 0 <= s["fine"]["smrsr_3d"] <= 100
    assert "Table II" in (out / "tables.md").read_text()


def test_evaluate_coarse_then_fine_with_both_models(tmp_path, tiny_models):
    out = tmp_path / "ev2"
    rc = E.main(
        ["--cross", str(tiny_models["cross"]), "--single", str(tiny_models["single"]),
         "--diffpose", str(tiny_models["diffpose"]), "--pairs", "2", "--iterations", "4", "--device", "cpu",
         "--out", str(out)]
    )  # fmt: skip
    assert rc == 0
    doc = json.loads((out / "results.json").read_text())
    tot = doc["summary"]["total"]
    assert set(tot) == {E.DIFFPOSE_METHOD, E.ABLATION_METHOD, "cross-view"}
    assert set(tot["cross-view"]) == {"coarse", "fine"}
    # DiffPose's baseline is refined with DiffPose's recipe, the others with the evaluation's (auto: temporal)
    by = doc["registration_by_method"]
    assert "mncc, schedule step" in by[E.DIFFPOSE_METHOD] and "lr 0.0075 / 7.5" in by[E.DIFFPOSE_METHOD]
    assert "global stage" not in by[E.DIFFPOSE_METHOD] and "verified by gc >= 0.9" in by[E.DIFFPOSE_METHOD]
    assert "global stage 64 x 3 rounds" in by["cross-view"] and "up to 2 retries below" in by["cross-view"]
    md = (out / "tables.md").read_text()
    assert f"{E.ABLATION_METHOD}: 3D mTRE (mm)" in md and "cross-view: SMRSR" in md
    assert f"{E.DIFFPOSE_METHOD}: 3D mTRE (mm)" in md and "| 2 / 4 |" in md


def test_method_register_configs_and_oracle_labels():
    paper = register_preset("paper", {"local.similarity.border": 0.06, "drr.intensity": "mu", "drr.bone_multiplier": 1.0})
    dp = E.method_register_config(E.DIFFPOSE_METHOD, paper)
    opt = dp.local.optimizer
    assert (dp.local.similarity.measure, opt.schedule, opt.lr_rot, opt.lr_trans, dp.mode) == (
        "mncc", "step", 7.5e-3, 7.5, "independent")  # fmt: skip
    assert (dp.local.similarity.border, dp.drr.intensity, dp.drr.bone_multiplier) == (0.06, "mu", 1.0)
    assert E.method_register_config("cross-view", paper) is paper
    joint = register_preset("paper", {"mode": "joint"})
    assert "oracle twists" in joint.describe(fixed=False)
    assert "oracle" not in joint.describe(fixed=True)
    assert "oracle" not in paper.describe(fixed=False)
    assert "restarts" not in paper.describe(fixed=False)
    again = register_preset("paper", {"restarts.count": 3, "restarts.trans_mm": 25.0})
    assert "3 restarts (3°, 25 mm)" in again.describe(fixed=False)


def test_evaluate_fixed_views_and_errors(tmp_path, tiny_models, capsys):
    out = tmp_path / "ev3"
    assert E.main(["--cross", str(tiny_models["fixed"]), "--pairs", "1", "--iterations", "3", "--mode", "joint",
                   "--device", "cpu", "--out", str(out)]) == 0  # fmt: skip
    assert E.main(["--cross", str(tiny_models["cross"]), "--single", str(tiny_models["fixed"]), "--pairs", "1",
                   "--preset", "paper", "--iterations", "1", "--device", "cpu", "--out", str(out)]) == 2  # fmt: skip
    assert "views" in capsys.readouterr().err
    assert E.main(["--cross", str(tmp_path / "none.pt"), "--out", str(out)]) == 2
    assert "not found" in capsys.readouterr().err
    assert E.main(["--init-noise", "1", "--out", str(out)]) == 2
    assert "DEG,MM" in capsys.readouterr().err


def test_evaluate_on_deepfluoro_layout(tmp_path):
    from tests.mvreg import deepfluoro_fixture as fx

    h5 = tmp_path / "df.h5"
    fx.write_deepfluoro(h5, specimens=("17-1882", "18-1109"))
    out = tmp_path / "ev4"
    rc = E.main(["--deepfluoro", str(h5), "--specimens", "1,2", "--init-noise", "0.5,2", "--size", "32",
                 "--preset", "paper", "--iterations", "2", "--device", "cpu", "--out", str(out)])  # fmt: skip
    assert rc == 0
    doc = json.loads((out / "results.json").read_text())
    views = [v for v in doc["views"] if v["stage"] == "fine"]
    # the paper's count: 3 projections per specimen → 3 pairs, each X-ray the counted first view of one
    assert len(views) == 2 * 3 * 2 and sum(v["counted"] for v in views) == 2 * 3
    tot = doc["summary"]["total"]["perturbed truth"]["fine"]
    assert (tot["n"], tot["pairs"], tot["images"]) == (6, 6, 6)
    assert views[0]["image"].startswith("17-1882/")
    counted = sorted(v["image"] for v in views if v["counted"])
    assert len(set(counted)) == 6  # every X-ray counted exactly once
    for p in {(v["ct"], v["pair"]) for v in views}:  # no X-ray paired with itself
        a, b = (v["image"] for v in views if (v["ct"], v["pair"]) == p)
        assert a != b
    # disjoint pairing: one pair plus the odd one paired again and counted once
    out0 = tmp_path / "ev5"
    assert E.main(["--deepfluoro", str(h5), "--specimens", "1", "--init-noise", "0.5,2", "--size", "32",
                   "--preset", "paper", "--iterations", "1", "--pairs-per-image", "0", "--device", "cpu", "--out", str(out0)]) == 0  # fmt: skip
    v0 = [v for v in json.loads((out0 / "results.json").read_text())["views"] if v["stage"] == "fine"]
    assert len(v0) == 4 and sum(v["counted"] for v in v0) == 3
    # two pairs per X-ray: 6 pairs, each X-ray counted twice
    images, T, det, names, counted = E.deepfluoro_pairs(h5, "1", 32, 0, pairs_per_image=2)
    assert images.shape[:2] == (6, 2) and counted[:, 0].all() and not counted[:, 1].any()
    assert sorted(n[0] for n in names) == sorted([n[0] for n in names][::2] * 2)
    assert all(a != b for a, b in names)
    with pytest.raises(ValueError, match="pairs-per-image"):
        E.deepfluoro_pairs(h5, "1", 32, 0, pairs_per_image=3)


def test_evaluate_registers_at_a_working_size(tmp_path, capsys):
    """--work-size: the fine stage sees the X-rays resized (the same field, coarser pixels); the poses and
    metrics stay in mm on the images' own detector."""
    out = tmp_path / "ws"
    argv = ["--init-noise", "1,5", "--pairs", "1", "--size", "48", "--phantom-shape", "24", "--iterations", "60",
            "--clean", "--device", "cpu", "--out", str(out)]  # fmt: skip
    assert E.main([*argv, "--work-size", "32"]) == 0
    doc = json.loads((out / "results.json").read_text())
    assert doc["work_size"] == 32
    fine = [r for r in doc["views"] if r["stage"] == "fine"]
    start = [r for r in doc["views"] if r["stage"] == "initial"]
    assert len(fine) == 2 and sum(r["mtre_3d_mm"] for r in fine) < sum(r["mtre_3d_mm"] for r in start)
    case = E.cases.Case("x", None, None, torch.zeros(1, 2, 1, 32, 32), None, None, None, [])
    import warp_drr

    case.detector = warp_drr.Detector(32, 32, sdd=1000.0, row_spacing=2.0, col_spacing=2.0)
    small = E.cases.working_case(case, 16)
    assert small.images.shape[-2:] == (16, 16) and small.detector.row_spacing == 4.0
    assert E.cases.working_case(case, None) is case and E.cases.working_case(case, 32) is case
    assert E.main([*argv, "--work-size", "4"]) == 2
    assert "--work-size must be at least 8" in capsys.readouterr().err



def _small_scene():
    from mvreg import training_config as C
    from mvreg.scene import build_scene_from_config

    cfg = C.preset("cpu")
    cfg.data.phantom_shape, cfg.detector.size = (24, 24, 24), 24
    scene = build_scene_from_config(cfg.validate(), torch.device("cpu"))
    _, T = simulate_xrays.sample_pairs(scene, cfg.sampling, 2, torch.Generator().manual_seed(0))
    return scene, T


def test_diffdrr_rendered_xrays_need_diffdrr_and_say_so(monkeypatch):
    from mvreg.degrade import Degradation

    scene, T = _small_scene()
    monkeypatch.setitem(__import__("sys").modules, "diffdrr", None)  # import diffdrr now raises ImportError
    with pytest.raises(ImportError, match="diffdrr"):
        simulate_xrays.simulate_images(scene, T, Degradation.none(), generator=torch.Generator(), renderer="diffdrr")
    with pytest.raises(ValueError, match="renderer must be"):
        simulate_xrays.simulate_images(scene, T, Degradation.none(), generator=torch.Generator(), renderer="astra")


@pytest.mark.extras
def test_diffdrr_rendered_xrays_match_warp_drrs():
    """The same poses through DiffDRR's own Siddon: the same line integrals (float32 sums in another order) where
    the volume lies between the source and the detector (beyond the detector DiffDRR integrates on, warp_drr
    stops: the xrays module says so)."""
    pytest.importorskip("diffdrr")
    pytest.importorskip("torchio")
    from mvreg.degrade import Degradation

    scene, _ = _small_scene()
    eps = torch.zeros(1, 2, 6, dtype=torch.float64)
    eps[0, 1] = torch.tensor([0.1, -0.2, 0.15, 5.0, -8.0, 3.0])  # rad, mm
    T = scene.poses(eps).cpu()
    ours = simulate_xrays.simulate_images(scene, T, Degradation.none(), generator=torch.Generator())
    theirs = simulate_xrays.simulate_images(scene, T, Degradation.none(), generator=torch.Generator(),
                                            renderer="diffdrr")  # fmt: skip
    assert float(ours.max()) > 1.0
    torch.testing.assert_close(theirs, ours, atol=1e-4 * float(ours.max()), rtol=0)
    # rendered a pose at a time, the same images
    one = simulate_xrays.diffdrr_projector(warp_drr_mu(scene), scene.affine, scene.detector, poses=1)
    torch.testing.assert_close(one(T.reshape(-1, 4, 4)), theirs.reshape(-1, 1, 24, 24), atol=1e-5, rtol=0)


def warp_drr_mu(scene):
    import warp_drr

    return warp_drr.hu_to_mu(scene.hu)


def test_batch_pairs_default_by_device_and_bad_values_refused():
    import argparse

    from mvreg.evaluate.cases import DEFAULT_BATCH_PAIRS, batch_pairs

    assert batch_pairs(argparse.Namespace(batch_pairs=0), "cpu") == DEFAULT_BATCH_PAIRS["cpu"] == 16
    assert batch_pairs(argparse.Namespace(batch_pairs=0), "cuda:1") == DEFAULT_BATCH_PAIRS["cuda"] == 64
    assert batch_pairs(argparse.Namespace(batch_pairs=5), "cuda") == 5
    args = E.build_parser().parse_args(["--pairs", "1", "--batch-pairs", "-1", "--device", "cpu"])
    with pytest.raises(ValueError, match="--batch-pairs >= 0"):
        E.run(args)
