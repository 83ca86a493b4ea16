"""NIfTI CT loading and landmark files: good input, and every kind of bad input named clearly."""

import json

import nibabel as nib
import numpy as np
import pytest
import torch

from mvreg.data import DEEPFLUORO_LANDMARKS, load_landmarks, validate_landmarks
from mvreg.data.ct import load_ct

AFFINE = np.array([[2.0, 0, 0, -16.0], [0, 2.0, 0, -16.0], [0, 0, 3.0, 10.0], [0, 0, 0, 1]])


def _write_ct(path, data, affine=AFFINE):
    nib.save(nib.Nifti1Image(data.astype(np.float32), affine), str(path))
    return path


def test_load_ct(tmp_path):
    data = np.random.default_rng(0).normal(0, 300, (12, 10, 8))
    hu, affine = load_ct(_write_ct(tmp_path / "ct.nii.gz", data))
    assert hu.shape == (12, 10, 8) and hu.dtype == torch.float32
    assert affine.dtype == torch.float64
    np.testing.assert_allclose(hu.numpy(), data.astype(np.float32))
    np.testing.assert_allclose(affine.numpy(), AFFINE)


def test_load_ct_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="not found"):
        load_ct(tmp_path / "missing.nii.gz")
    bad = tmp_path / "garbage.nii.gz"
    bad.write_bytes(b"this is not a nifti file")
    with pytest.raises(ValueError, match="garbage.nii.gz"):
        load_ct(bad)
    data = np.zeros((8, 8, 8))
    data[2, 3, 4] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        load_ct(_write_ct(tmp_path / "nan.nii.gz", data))
    with pytest.raises(ValueError, match="constant"):
        load_ct(_write_ct(tmp_path / "flat.nii.gz", np.full((8, 8, 8), 40.0)))


def test_landmarks_csv_and_json(tmp_path):
    csv_path = tmp_path / "lm.csv"
    csv_path.write_text("name,x,y,z\nFH-l,1.5,2,3\n# a comment\nFH-r,-4,5.25,6\n")
    lm = load_landmarks(csv_path)
    assert list(lm) == ["FH-l", "FH-r"]
    torch.testing.assert_close(lm["FH-r"], torch.tensor([-4.0, 5.25, 6.0], dtype=torch.float64))
    js = tmp_path / "lm.json"
    js.write_text(json.dumps({"landmarks": {"ASIS-l": [1, 2, 3]}}))
    assert load_landmarks(js)["ASIS-l"].tolist() == [1.0, 2.0, 3.0]
    js.write_text(
        json.dumps([{"name": "SPS-r", "x": 1, "y": 2, "z": 3}, {"name": "IPS-r", "xyz": [4, 5, 6]}])
    )
    assert list(load_landmarks(js)) == ["SPS-r", "IPS-r"]
    # custom vocabularies are allowed when named
    csv_path.write_text("tip,0,0,0\n")
    assert "tip" in load_landmarks(csv_path, names=("tip",))


def test_landmark_errors(tmp_path):
    p = tmp_path / "lm.csv"
    p.write_text("FH-l,1,2,3\nFEMUR-X,1,2,3\n")
    with pytest.raises(ValueError, match="unknown landmark 'FEMUR-X'"):
        load_landmarks(p, names=DEEPFLUORO_LANDMARKS)
    assert list(load_landmarks(p)) == ["FH-l", "FEMUR-X"]  # any names by default
    p.write_text("FH-l,1,2\n")
    with pytest.raises(ValueError, match="name,x,y,z"):
        load_landmarks(p)
    p.write_text("FH-l,1,two,3\n")
    with pytest.raises(ValueError, match="3 numbers"):
        load_landmarks(p)
    p.write_text("FH-l,1,2,3\nFH-l,1,2,3\n")
    with pytest.raises(ValueError, match="twice"):
        load_landmarks(p)
    p.write_text("FH-l,nan,2,3\n")
    with pytest.raises(ValueError, match="not finite"):
        load_landmarks(p)
    j = tmp_path / "lm.json"
    j.write_text("{not json")
    with pytest.raises(ValueError, match="could not read"):
        load_landmarks(j)
    with pytest.raises(FileNotFoundError):
        load_landmarks(tmp_path / "none.csv")
    with pytest.raises(ValueError, match=".csv or .json"):
        (tmp_path / "lm.txt").write_text("FH-l,1,2,3\n")
        load_landmarks(tmp_path / "lm.txt")


def test_landmarks_outside_the_volume_are_named():
    affine = torch.tensor(AFFINE)
    inside = torch.tensor([-16.0 + 2 * 5, -16.0 + 2 * 4, 10.0 + 3 * 3], dtype=torch.float64)
    validate_landmarks({"FH-l": inside}, (12, 10, 8), affine)
    # the volume ends at index 11.5 along x, i.e. world −16 + 23 = 7 mm
    with pytest.raises(ValueError, match=r"FH-r .*outside the volume|outside the volume.*FH-r"):
        validate_landmarks(
            {"FH-l": inside, "FH-r": torch.tensor([7.5, 0.0, 15.0], dtype=torch.float64)}, (12, 10, 8), affine
        )
