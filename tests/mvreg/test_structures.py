"""Structure-wise DRRs in mvreg: ``--mask SEG --labels ...`` renders only the chosen structures, in training,
registration and evaluation, from a label volume checked against the CT's grid."""

import nibabel as nib
import numpy as np
import pytest
import torch

from mvreg import training_config as C
from mvreg.data import load_structure_mask, make_phantom
from mvreg.register import RegisterConfig, registration_volume
from mvreg.scene import build_scene_from_config, intensity_volume

SHAPE = (32, 32, 32)


def _labels():
    """0 background, 1 a slab, 2 a block (both overlap the phantom's bone and soft tissue)."""
    lab = np.zeros(SHAPE, dtype=np.int16)
    lab[4:28, 4:28, 10:14] = 1
    lab[10:22, 8:24, 16:28] = 2
    return lab


@pytest.fixture(scope="module")
def seg(tmp_path_factory):
    affine = make_phantom(SHAPE).affine.numpy()
    path = tmp_path_factory.mktemp("seg") / "seg.nii.gz"
    nib.save(nib.Nifti1Image(_labels(), affine), str(path))
    return path, affine


def _cfg(seg_path=None, labels=None):
    cfg = C.preset("cpu")
    cfg.data.phantom_shape = SHAPE
    cfg.detector.size = 32
    if seg_path is not None:
        C.apply_overrides(cfg, {"data": {"mask": str(seg_path), **({"labels": labels} if labels else {})}})
    return cfg.validate()


def test_mask_selects_the_labels_and_checks_the_grid(seg, tmp_path):
    path, affine = seg
    lab = torch.from_numpy(_labels()).long()
    assert torch.equal(load_structure_mask(path, [2], SHAPE, affine), lab == 2)
    assert torch.equal(load_structure_mask(path, None, SHAPE, affine), lab != 0)
    with pytest.raises(ValueError, match="shape"):
        load_structure_mask(path, [1], (32, 32, 31), affine)
    shifted = affine.copy()
    shifted[0, 3] += 0.5
    with pytest.raises(ValueError, match="another grid"):
        load_structure_mask(path, [1], SHAPE, shifted)
    with pytest.raises(ValueError, match=r"no voxel with label\(s\) \[7\]; labels present: \[0, 1, 2\]"):
        load_structure_mask(path, [7], SHAPE, affine)
    bad = tmp_path / "frac.nii.gz"
    nib.save(nib.Nifti1Image(_labels().astype(np.float32) + 0.5, affine), str(bad))
    with pytest.raises(ValueError, match="non-integer"):
        load_structure_mask(bad, [1], SHAPE, affine)
    neg = tmp_path / "neg.nii.gz"
    nib.save(nib.Nifti1Image(_labels() - 1, affine), str(neg))
    with pytest.raises(ValueError, match="negative"):
        load_structure_mask(neg, [1], SHAPE, affine)
    with pytest.raises(FileNotFoundError, match="label volume not found"):
        load_structure_mask(tmp_path / "nothing.nii.gz", [1], SHAPE, affine)
    with pytest.raises(C.ConfigError, match="data.labels needs data.mask"):
        C.apply_overrides(C.preset("cpu"), {"data": {"labels": [1]}}).validate()


def test_training_and_registration_render_the_masked_volume(seg):
    path, _ = seg
    full = build_scene_from_config(_cfg(), torch.device("cpu"))
    part = build_scene_from_config(_cfg(path, "2"), torch.device("cpu"))
    keep = torch.from_numpy(_labels() == 2)
    T = full.poses(torch.zeros(1, 6, dtype=torch.float64)).float()
    for m in (1.0, 4.0):  # training: the per-batch contrast volume, masked
        full.set_contrast(m)
        part.set_contrast(m)
        expected = full.drr.__class__(full.contrast(m) * keep, full.affine, full.detector, check=False)(T)
        torch.testing.assert_close(part.drr(T), expected)
        assert float(part.drr(T).sum()) < 0.9 * float(full.drr(T).sum())  # other structures are gone
    reg = RegisterConfig()
    vol = registration_volume(part, reg)  # registration and evaluation
    torch.testing.assert_close(vol, intensity_volume(full.hu, reg.drr.intensity, reg.drr.bone_multiplier) * keep)


def test_train_register_and_evaluate_take_mask_and_labels(seg, tmp_path):
    from mvreg.evaluate import main as evaluate_main
    from mvreg.files.checkpoints import load_checkpoint
    from mvreg.register.cli import _scene_config, build_parser
    from mvreg.train import main as train_main

    path, _ = seg
    out = tmp_path / "run"
    tiny = ["--device", "cpu", "--batch-size", "2", "--views", "2", "--image-size", "32", "--val-samples", "2",
            "--steps-per-epoch", "1", "--steps", "1", "--set", "data.phantom_shape=32,32,32", "--set",
            "model.hidden=32", "--set", "optim.warmup_steps=1"]
    assert train_main([*tiny, "--out", str(out), "--mask", str(path), "--labels", "1,2"]) == 0
    ck = load_checkpoint(out / "model.pt")
    cfg = C.from_dict(C.to_dict(ck["config"]))
    assert cfg.data.mask == str(path) and cfg.data.labels == (1, 2)
    # register: the checkpoint's structures by default, --labels narrows them, --mask replaces them
    args = build_parser().parse_args(["--checkpoint", str(out / "model.pt")])
    assert _scene_config(args, ck).data.labels == (1, 2)
    args = build_parser().parse_args(["--checkpoint", str(out / "model.pt"), "--labels", "2"])
    assert _scene_config(args, ck).data.labels == (2,)
    args = build_parser().parse_args(["--checkpoint", str(out / "model.pt"), "--mask", str(path)])
    assert _scene_config(args, ck).data.labels is None
    ev = tmp_path / "eval"
    rc = evaluate_main(["--init-noise", "1,2", "--pairs", "1", "--size", "32", "--phantom-shape", "32",
                        "--preset", "paper", "--iterations", "2", "--device", "cpu", "--mask", str(path), "--labels", "7",
                        "--out", str(ev)])
    assert rc == 2  # label 7 is absent: a clear error, not an empty render
    rc = evaluate_main(["--init-noise", "1,2", "--pairs", "1", "--size", "32", "--phantom-shape", "32",
                        "--preset", "paper", "--iterations", "2", "--device", "cpu", "--mask", str(path), "--labels", "2",
                        "--out", str(ev)])
    assert rc == 0 and (ev / "results.json").is_file()
    assert "structures [2]" in (ev / "results.json").read_text()
