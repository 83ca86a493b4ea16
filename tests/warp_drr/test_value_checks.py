"""Value checks that cost nothing on an unchanged volume: validated once per tensor and version."""

import pytest
import torch

import warp_drr
from warp_drr import _checks

from .helpers import diagonal_affine, random_rays


def _scans(monkeypatch):
    """Count the passes over tensors' values (raise_if_nonfinite calls, by the names checked)."""
    seen = []
    real = _checks.raise_if_nonfinite

    def spy(named):
        seen.extend(named)
        return real(named)

    monkeypatch.setattr(_checks, "raise_if_nonfinite", spy)
    return seen


def test_project_scans_an_unchanged_volume_once(monkeypatch):
    gen = torch.Generator().manual_seed(1)
    affine = diagonal_affine((1.0, 1.0, 1.0), (0.0, 0.0, 0.0))
    vol = torch.rand(6, 7, 8, dtype=torch.float64)
    s, t = random_rays(affine, vol.shape, 5, gen)
    seen = _scans(monkeypatch)
    for _ in range(3):
        warp_drr.project(vol, affine, s, t)
    assert seen.count("volume") == 1
    assert seen.count("sources") == 3  # the rays change from call to call: checked every time


def test_project_rescans_after_an_in_place_edit_and_catches_nan():
    gen = torch.Generator().manual_seed(2)
    affine = diagonal_affine((1.0, 1.0, 1.0), (0.0, 0.0, 0.0))
    vol = torch.rand(6, 7, 8, dtype=torch.float64)
    s, t = random_rays(affine, vol.shape, 5, gen)
    warp_drr.project(vol, affine, s, t)
    vol[3, 3, 3] = float("nan")  # bumps the version counter
    with pytest.raises(ValueError, match="volume contain"):
        warp_drr.project(vol, affine, s, t)
    view = vol[1:]
    vol[3, 3, 3] = 0.0
    warp_drr.project(view, affine, s, t)
    view[0, 0, 0] = float("inf")  # an edit through a view bumps the shared counter too
    with pytest.raises(ValueError, match="volume contain"):
        warp_drr.project(view, affine, s, t)


def test_a_new_tensor_at_a_freed_address_is_scanned():
    """Identity, not the data pointer, decides: a new tensor that reuses a freed allocation is not trusted."""
    gen = torch.Generator().manual_seed(3)
    affine = diagonal_affine((1.0, 1.0, 1.0), (0.0, 0.0, 0.0))
    s, t = random_rays(affine, (6, 7, 8), 5, gen)
    for _ in range(5):
        good = torch.rand(6, 7, 8, dtype=torch.float64)
        warp_drr.project(good, affine, s, t)
        del good
        bad = torch.rand(6, 7, 8, dtype=torch.float64)
        bad[0, 0, 0] = float("nan")
        with pytest.raises(ValueError, match="volume contain"):
            warp_drr.project(bad, affine, s, t)
        del bad


def test_drr_rescans_its_volume_after_an_in_place_edit(monkeypatch):
    vol = torch.rand(6, 7, 8)
    affine = diagonal_affine((2.0, 2.0, 2.0), (-6.0, -7.0, -8.0))
    drr = warp_drr.DRR(vol, affine, warp_drr.Detector(4, 4, sdd=500.0, row_spacing=2.0, col_spacing=2.0))
    T = torch.eye(4)[None]
    T[0, 2, 3] = -250.0
    seen = _scans(monkeypatch)
    drr(T)
    drr(T)
    assert "volume" not in seen  # validated at construction
    drr.volume[2, 2, 2] = float("nan")
    with pytest.raises(ValueError, match="volume contain"):
        drr(T)


def test_drr_set_volume_unchecked_is_trusted_until_edited(monkeypatch):
    vol = torch.rand(6, 7, 8)
    affine = diagonal_affine((2.0, 2.0, 2.0), (-6.0, -7.0, -8.0))
    drr = warp_drr.DRR(vol, affine, warp_drr.Detector(4, 4, sdd=500.0, row_spacing=2.0, col_spacing=2.0))
    T = torch.eye(4)[None]
    T[0, 2, 3] = -250.0
    seen = _scans(monkeypatch)
    drr.set_volume(vol * 2.0, check=False)  # the caller vouches for it (derived from a validated volume)
    drr(T)
    assert "volume" not in seen
