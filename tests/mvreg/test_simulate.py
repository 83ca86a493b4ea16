"""Simulated X-ray degradations: each step does what it says, reproducibly; the CLI writes what register reads."""

import json
import math

import numpy as np
import pytest
import torch

from mvreg import degrade as D
from mvreg import simulate as S


def _flat(value=2.0, size=64, m=2):
    return torch.full((m, 1, size, size), value)


def test_no_degradation_is_the_identity():
    L = torch.rand(2, 1, 16, 16) * 5
    torch.testing.assert_close(D.degrade(L, D.Degradation.none()), L)


def test_poisson_noise_statistics():
    d = D.Degradation(photons=1000.0, blur_sigma=None, gamma=None, contrast=None, collimation=None)
    out = D.degrade(_flat(2.0, 128), d, generator=torch.Generator().manual_seed(0))
    counts = torch.exp(-out) * 1000.0  # back to photon counts
    lam = 1000.0 * math.exp(-2.0)
    assert counts.mean().item() == pytest.approx(lam, rel=0.01)
    assert counts.var().item() == pytest.approx(lam, rel=0.05)  # Poisson: variance = mean
    assert torch.allclose(counts, counts.round(), atol=1e-3)


def test_blur_reduces_noise_and_collimation_shuts_the_margins():
    noisy = D.Degradation(photons=500.0, blur_sigma=None, gamma=None, contrast=None, collimation=None)
    blurred = D.Degradation(photons=500.0, blur_sigma=1.5, gamma=None, contrast=None, collimation=None)
    a = D.degrade(_flat(1.0, 64), noisy, generator=torch.Generator().manual_seed(1))
    b = D.degrade(_flat(1.0, 64), blurred, generator=torch.Generator().manual_seed(1))
    assert b.std().item() < 0.5 * a.std().item()
    mask = D.collimation_mask((10, 12), (1, 2, 3, 0))
    assert mask.sum().item() == (10 - 3) * (12 - 3) and not mask[0].any() and mask[1, 3] and not mask[1, 2]
    col = D.Degradation(
        photons=None, blur_sigma=None, gamma=None, contrast=None, collimation=0.3, collimator_transmission=0.1
    )
    out = D.degrade(_flat(1.0, 40, m=8), col, generator=torch.Generator().manual_seed(2))
    # outside the open field the line integral rises by −log(0.1); the centre is always open
    assert torch.allclose(out[:, :, 20, 20], torch.ones(8, 1))
    shut = out > 1.5
    assert shut.any() and torch.allclose(
        out[shut], torch.full_like(out[shut], 1.0 + math.log(10.0)), atol=1e-5
    )


def test_gamma_and_contrast_change_the_image_reproducibly():
    L = torch.linspace(0, 4, 32 * 32).reshape(1, 1, 32, 32).repeat(3, 1, 1, 1)
    d = D.Degradation(photons=None, blur_sigma=None, gamma=(0.5, 2.0), contrast=(0.8, 1.2), collimation=None)
    a = D.degrade(L, d, generator=torch.Generator().manual_seed(3))
    b = D.degrade(L, d, generator=torch.Generator().manual_seed(3))
    assert torch.equal(a, b)
    # each image is a·x^γ + b of the min-max image: recover γ from three points and check the range
    x = (L[0, 0] / 4).flatten()
    for m in range(3):
        y = a[m, 0].flatten()
        i1, i2 = 256, 768
        g = math.log((y[-1] - y[0]) / (y[i2] - y[0])) / math.log(x[-1] / x[i2])
        assert 0.5 <= g <= 2.0
        assert (y[i1] - y[0]) / (y[-1] - y[0]) == pytest.approx(float(x[i1]) ** g, rel=1e-3)


def test_bad_degradations():
    with pytest.raises(ValueError, match="photons"):
        D.Degradation(photons=0.0)
    with pytest.raises(ValueError, match="gamma"):
        D.Degradation(gamma=(2.0, 1.0))
    with pytest.raises(ValueError, match="collimation"):
        D.Degradation(collimation=0.6)
    with pytest.raises(ValueError, match=r"\(M, 1, H, W\)"):
        D.degrade(torch.zeros(4, 4), D.Degradation())


def test_simulate_cli_writes_views_detector_and_truth(tmp_path):
    out = tmp_path / "sim"
    rc = S.main(["--out", str(out), "--size", "24", "--phantom-shape", "24", "--png", "--seed", "5"])
    assert rc == 0
    truth = json.loads((out / "truth.json").read_text())
    det = json.loads((out / "detector.json").read_text())
    assert truth["images"] == ["view0.npy", "view1.npy"] and np.array(truth["T_world_from_cam"]).shape == (
        2,
        4,
        4,
    )
    assert np.array(truth["twists"]).shape == (2, 6)
    assert (det["height"], det["width"], det["sdd"]) == (24, 24, 1020.0)
    img = np.load(out / "view0.npy")
    assert img.shape == (24, 24) and np.isfinite(img).all() and img.std() > 0
    from PIL import Image

    with Image.open(out / "view1.png") as im:
        assert im.mode.startswith("I;16") and np.array(im).max() == 65535
