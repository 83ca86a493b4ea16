"""The users' default registration (``--preset auto``): ``rig`` (joint through the rig) for fixed PA + LAT
views, ``temporal`` (global search, retries, verification) for temporal views, each named in the result
documents; ``--preset paper`` stays the paper's everywhere."""

from __future__ import annotations

import json

from mvreg import register as R

from .test_register import sim_dir  # noqa: F401 (a fixture)


def _cfg(argv, fixed):
    args = R.build_parser().parse_args(["--init-poses", "x.json", *argv])
    return R.register_config_from_args(args, fixed=fixed)


def test_auto_is_the_rig_preset_for_fixed_views_and_the_temporal_one_otherwise():
    rig = R.register_preset("rig")
    local = rig.local
    assert (rig.mode, local.optimizer.lr_rot, local.optimizer.lr_trans, local.similarity.measure) == (
        "joint", 7e-3, 7.0, "mncc")  # fmt: skip
    assert rig.global_search == R.GlobalSearch(candidates=64, keep=1, rot_deg=4.0, trans_mm=30.0, scale=2)
    assert local.levels == R.levels(4, 2, 1) and local.similarity.fit_bone and local.return_best
    assert rig.retries == R.Retries(count=2, below=0.85, widen=2.0, grid=R.Grid(points=11, spacing_mm=50.0, keep=4))
    physics = {"local.similarity.border": 0.0, "drr.intensity": "diffdrr", "drr.bone_multiplier": 2.5}
    assert _cfg([], fixed=True) == R.register_preset("rig", {**physics})
    assert _cfg([], fixed=False) == R.register_preset("temporal", {**physics})
    temporal = R.register_preset("temporal")
    assert (temporal.mode, temporal.global_search, temporal.local) == ("independent", rig.global_search,
                                                                      R.register_preset("global").local)
    assert temporal.retries == R.Retries(count=2, below=0.9, score="verification", flag=False) and temporal.partner is None
    assert temporal.recapture == R.Recapture(below=0.9)  # views below it searched again after a rotation grid
    # the status: gradient correlation at the final pose, which told a far view that mncc verified
    assert (temporal.checks.verify_measure, temporal.checks.verify_below, temporal.checks.max_move_mm,
            temporal.checks.min_field_fraction) == ("gc", 0.9, 0.0, 0.0)  # fmt: skip
    assert temporal.checks.min_structure == 0.5 and rig.checks.min_structure == 0.0  # blank views: temporal's
    assert temporal.drr.pyramid and not rig.drr.pyramid  # temporal's coarse renders read the shrunk volume
    assert rig.checks.max_move_mm == 0.0 and rig.checks.verify_below == -1  # its status: the retries' threshold
    assert _cfg(["--preset", "paper"], fixed=True).mode == "independent"  # the reproducible setting
    # options still override single fields of the chosen preset, the mode among them
    over = _cfg(["--mode", "independent", "--iterations", "9"], fixed=True)
    assert (over.mode, over.local.iterations, over.global_search.candidates) == ("independent", 9, 64)
    assert _cfg(["--preset", "global", "--mode", "joint"], fixed=False).mode == "joint"
    p = R.build_parser()
    given = ["--init-poses", "x.json"]
    assert R.chosen_preset(p.parse_args(given), fixed=True) == "rig"
    assert R.chosen_preset(p.parse_args(given), fixed=False) == "temporal"
    assert R.chosen_preset(p.parse_args([*given, "--preset", "robust"]), fixed=True) == "robust"


def test_register_cli_names_the_preset_it_chose(sim_dir, tiny_models, tmp_path, capsys):
    base = ["--images", str(sim_dir / "view0.npy"), str(sim_dir / "view1.npy"), "--iterations", "3",
            "--device", "cpu"]  # fmt: skip
    out = tmp_path / "f.json"
    fixed, temporal = ["--checkpoint", str(tiny_models["fixed"])], ["--checkpoint", str(tiny_models["cross"])]
    assert R.main(base + fixed + ["--out", str(out)]) in (0, 1, 3)
    doc = json.loads(out.read_text())
    assert doc["preset"] == "rig" and doc["config"]["mode"] == "joint"
    assert doc["views_relation"] == "fixed PA+LAT rig"
    assert R.main(base + fixed + ["--preset", "paper", "--out", str(out)]) in (0, 1, 3)
    doc = json.loads(out.read_text())
    assert doc["preset"] == "paper" and doc["config"]["mode"] == "independent"
    assert R.main(base + temporal + ["--out", str(out)]) in (0, 1, 3)
    assert json.loads(out.read_text())["preset"] == "temporal"
    # the rig preset's joint mode needs the temporal views' relation: a clear error, naming the preset
    assert R.main(base + temporal + ["--preset", "rig", "--out", str(out)]) == 2
    assert "--preset rig" in capsys.readouterr().err


def test_evaluate_chooses_per_checkpoint_and_refuses_a_mix(tiny_models, tmp_path, capsys):
    from mvreg import evaluate as E

    out = tmp_path / "ev"
    run = ["--pairs", "1", "--iterations", "3", "--device", "cpu"]
    assert E.main(["--cross", str(tiny_models["fixed"]), *run, "--out", str(out)]) == 0
    doc = json.loads((out / "results.json").read_text())
    assert doc["register_preset"] == "rig" and doc["register"]["mode"] == "joint"
    assert doc["registration_by_method"]["cross-view"].startswith("joint through the fixed rig")
    assert "preset rig" in (out / "tables.md").read_text()
    fine = [v for v in doc["views"] if v["stage"] == "fine"]
    for v in fine:  # rig retries: each view says whether its pair stayed below the threshold, warned so
        assert isinstance(v["low_similarity"], bool)
        if v["status"] != "failed":  # a failed view keeps its failure's reason
            assert v["low_similarity"] == ("low final similarity" in v["reason"])
    mixed = ["--cross", str(tiny_models["fixed"]), str(tiny_models["cross"]), *run]
    assert E.main([*mixed, "--out", str(tmp_path / "mix")]) == 2
    assert "name a --preset" in capsys.readouterr().err

