"""Configuration: presets, file loading (TOML / YAML / JSON), unknown keys, CLI precedence, round trips."""

import json

import pytest

from mvreg import training_config as C
from mvreg.train import build_parser, config_from_args


def test_defaults_are_the_papers():
    cfg = C.Config()
    assert (cfg.loss.beta_local, cfg.loss.beta_cross, cfg.loss.gamma) == (0.7, 0.3, 1e-2)
    assert cfg.optim.lr == 1e-3 and cfg.sampling.views == 2 and cfg.model.norm == "group"
    assert cfg.sampling.rot_std == (0.2, 0.25, 0.1) and cfg.data.bone_multiplier == (1.0, 10.0)


def test_gpu_preset_is_the_papers_scale():
    cfg = C.preset("gpu").validate()
    assert cfg.detector.size == 256 and cfg.train.batch_size == 8
    # 400,000 DRRs: 200k samples + 200k twisted views
    assert cfg.train.steps * cfg.train.batch_size * cfg.sampling.views == 400_000
    with pytest.raises(C.ConfigError, match="unknown preset"):
        C.preset("tpu")


def test_unknown_keys_and_sections_are_named():
    cfg = C.Config()
    with pytest.raises(C.ConfigError, match=r"unknown key train\.stepz.*valid keys in \[train\]: steps"):
        C.apply_overrides(cfg, {"train": {"stepz": 3}})
    with pytest.raises(C.ConfigError, match=r"unknown section 'trainer'"):
        C.apply_overrides(cfg, {"trainer": {"steps": 3}})
    with pytest.raises(C.ConfigError, match=r"train\.steps must be an integer"):
        C.apply_overrides(cfg, {"train": {"steps": "many"}})
    with pytest.raises(C.ConfigError, match=r"loss\.single_view must be true or false"):
        C.apply_overrides(cfg, {"loss": {"single_view": "perhaps"}})
    with pytest.raises(C.ConfigError, match=r"list of 3 numbers"):
        C.apply_overrides(cfg, {"sampling": {"rot_std": [0.1, 0.2]}})


def test_validation_errors():
    cfg = C.Config()
    cfg.sampling.views = 1
    with pytest.raises(C.ConfigError, match="single_view"):
        cfg.validate()
    cfg.loss.single_view = True
    cfg.validate()
    cfg.data.intensity = "hu"
    with pytest.raises(C.ConfigError, match="intensity"):
        cfg.validate()


def test_toml_round_trip(tmp_path):
    cfg = C.preset("gpu")
    cfg.data.volume = "/data/ct.nii.gz"
    cfg.loss.single_view = True
    cfg.sampling.rot_std = (0.1, 0.05, 0.3)
    path = tmp_path / "c.toml"
    path.write_text(C.dump_toml(cfg))
    back = C.from_dict(C.load_config_file(path))
    assert back == cfg
    # None survives as the default
    cfg2 = C.Config()
    path.write_text(C.dump_toml(cfg2))
    assert C.from_dict(C.load_config_file(path)).data.volume is None


def test_yaml_and_json_files(tmp_path):
    (tmp_path / "c.json").write_text(json.dumps({"train": {"steps": 7}, "loss": {"gamma": 0.02}}))
    d = C.load_config_file(tmp_path / "c.json")
    assert C.apply_overrides(C.Config(), d).train.steps == 7
    pytest.importorskip("yaml")
    (tmp_path / "c.yaml").write_text("train:\n  steps: 9\nsampling:\n  rot_std: [0.1, 0.1, 0.1]\n")
    cfg = C.apply_overrides(C.Config(), C.load_config_file(tmp_path / "c.yaml"))
    assert cfg.train.steps == 9 and cfg.sampling.rot_std == (0.1, 0.1, 0.1)
    (tmp_path / "bad.yaml").write_text("train: [unclosed\n")
    with pytest.raises(C.ConfigError, match="could not parse"):
        C.load_config_file(tmp_path / "bad.yaml")


def test_file_errors(tmp_path):
    with pytest.raises(C.ConfigError, match="not found"):
        C.load_config_file(tmp_path / "missing.toml")
    (tmp_path / "c.ini").write_text("[train]\n")
    with pytest.raises(C.ConfigError, match=".toml, .yaml"):
        C.load_config_file(tmp_path / "c.ini")
    (tmp_path / "bad.toml").write_text("[train\nsteps = 1\n")
    with pytest.raises(C.ConfigError, match="could not parse"):
        C.load_config_file(tmp_path / "bad.toml")


def test_precedence_preset_file_cli(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text('preset = "gpu"\n[train]\nsteps = 100\nbatch_size = 4\n[loss]\ngamma = 0.05\n')
    p = build_parser()
    cfg = config_from_args(
        p.parse_args(["--config", str(path), "--batch-size", "2", "--set", "loss.beta_cross=0.5"])
    )
    assert cfg.preset == "gpu" and cfg.detector.size == 256  # from the preset the file names
    assert cfg.train.steps == 100  # file over preset
    assert cfg.train.batch_size == 2 and cfg.loss.beta_cross == 0.5  # CLI over file
    assert cfg.loss.gamma == 0.05
    cfg = config_from_args(p.parse_args(["--epochs", "3", "--steps-per-epoch", "7"]))
    assert cfg.train.steps == 21 and cfg.preset == "cpu"
    with pytest.raises(C.ConfigError, match="SECTION.KEY=VALUE"):
        config_from_args(p.parse_args(["--set", "steps=3"]))


def test_single_view_recipes():
    from mvreg import training_config as C
    from mvreg.train import build_parser, config_from_args

    base = C.preset("cpu")
    dp = config_from_args(build_parser().parse_args(["--single-view"]))
    # DiffPose's: one view per sample (no twisted views), linear heads on raw log coordinates, 4× the steps of
    # 8 single views = 2× the paper's DRRs
    assert dp.loss.single_view and dp.sampling.views == 1
    assert dp.model.hidden == 0 and dp.model.standardize_outputs is False
    assert dp.train.steps == 4 * base.train.steps and dp.train.batch_size == base.train.batch_size
    assert dp.train.steps * dp.train.batch_size * dp.sampling.views == 2 * base.train.steps * 8 * 2
    assert C.single_view_recipe(dp) == "diffpose"
    ab = config_from_args(build_parser().parse_args(["--single-view", "ablation"]))
    assert ab.loss.single_view and C.single_view_recipe(ab) == "ablation"
    assert C.to_dict(ab) == C.to_dict(C.apply_single_view_recipe(C.preset("cpu"), "ablation"))
    ab.loss.single_view = False
    assert C.to_dict(ab) == C.to_dict(base)  # same everything but the cross term
    assert C.single_view_recipe(base) is None
    # options still override the recipe
    dp2 = config_from_args(build_parser().parse_args(["--single-view", "--steps", "10"]))
    assert dp2.train.steps == 10


def test_linear_heads_model():
    import torch

    from mvreg.model import PoseRegressor

    m = PoseRegressor(hidden=0)
    assert [type(x).__name__ for x in m.head] == ["Linear"] and m.head[0].in_features == 512
    assert m(torch.rand(2, 1, 32, 32)).shape == (2, 6)
