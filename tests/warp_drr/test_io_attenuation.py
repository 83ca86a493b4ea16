"""NIfTI loading keeps the file's world frame; HU conversions are the stated formulas."""

import nibabel as nib
import numpy as np
import pytest
import torch

import warp_drr
from warp_drr.io import load_nifti

from .helpers import oblique_affine


def test_nifti_round_trip_keeps_data_and_oblique_affine(tmp_path):
    data = np.random.default_rng(0).normal(size=(5, 6, 7)).astype(np.float32) * 300
    affine = oblique_affine().numpy()
    nib.save(nib.Nifti1Image(data, affine), tmp_path / "ct.nii.gz")
    vol, aff = load_nifti(tmp_path / "ct.nii.gz")
    assert vol.shape == (5, 6, 7) and vol.dtype == torch.float32
    np.testing.assert_allclose(vol.numpy(), data, rtol=1e-6)
    np.testing.assert_allclose(aff.numpy(), affine, atol=1e-5)  # sform is stored in float32


def test_nifti_scaling_is_applied(tmp_path):
    raw = np.arange(24, dtype=np.int16).reshape(2, 3, 4)
    img = nib.Nifti1Image(raw, np.eye(4))
    img.header.set_slope_inter(2.0, -1024.0)
    nib.save(img, tmp_path / "ct.nii")
    vol, _ = load_nifti(tmp_path / "ct.nii")
    np.testing.assert_allclose(vol.numpy(), raw * 2.0 - 1024.0)


def test_nifti_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="CT file not found"):
        load_nifti(tmp_path / "missing.nii.gz")
    (tmp_path / "bad.nii.gz").write_bytes(b"not a nifti file at all")
    with pytest.raises(ValueError, match="could not read"):
        load_nifti(tmp_path / "bad.nii.gz")
    nan = np.zeros((3, 3, 3), np.float32)
    nan[1, 1, 1] = np.nan
    nib.save(nib.Nifti1Image(nan, np.eye(4)), tmp_path / "nan.nii.gz")
    with pytest.raises(ValueError, match="NaN"):
        load_nifti(tmp_path / "nan.nii.gz")
    nib.save(nib.Nifti1Image(np.zeros((3, 3), np.float32), np.eye(4)), tmp_path / "flat.nii.gz")
    with pytest.raises(ValueError, match="3-D"):
        load_nifti(tmp_path / "flat.nii.gz")


def test_hu_to_mu():
    hu = torch.tensor([-1000.0, -2000.0, 0.0, 1000.0])
    mu = warp_drr.hu_to_mu(hu, mu_water=0.02)
    torch.testing.assert_close(mu, torch.tensor([0.0, 0.0, 0.02, 0.04]))
    torch.testing.assert_close(warp_drr.beer_lambert(torch.tensor([0.0, 1.0])), torch.tensor([1.0, float(np.exp(-1.0))]))


def test_hu_to_diffdrr_density_matches_its_definition():
    hu = torch.tensor([-1000.0, -500.0, 0.0, 400.0])
    dens = warp_drr.hu_to_diffdrr_density(hu, bone_attenuation_multiplier=2.0)
    # air -> min soft tissue (-500); bone 400 * 2 = 800; then min-max over [-500, 800]
    expected = (torch.tensor([-500.0, -500.0, 0.0, 800.0]) + 500.0) / 1300.0
    torch.testing.assert_close(dens, expected)
    with pytest.raises(ValueError, match="constant"):
        warp_drr.hu_to_diffdrr_density(torch.zeros(3))
