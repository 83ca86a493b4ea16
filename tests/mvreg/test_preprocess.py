"""Real-image preprocessing: each step, the detector twins of crop and resize, and image reading."""

import dataclasses
import math

import numpy as np
import pytest
import torch

import warp_drr
from mvreg import preprocess as P


def test_crop_and_resize_detectors_follow_the_image():
    """Rendering at a cropped / resized detector equals cropping / resizing the rendered image."""
    vol = torch.zeros(24, 24, 24)
    vol[6:18, 8:14, 4:20] = 1.0
    vol[10:12, 2:22, 10:12] = 2.0
    aff = torch.eye(4, dtype=torch.float64) * 4
    aff[3, 3] = 1
    aff[:3, 3] = -46.0
    det = warp_drr.Detector(48, 40, 600.0, 3.0, 2.5, cx=20.0, cy=22.5)
    T = torch.eye(4)[None]
    T[0, 2, 3] = -300.0
    full = warp_drr.DRR(vol, aff, det)(T)[0, 0]
    crop_det = P.crop_detector(det, 5, 7, 30, 26)
    cropped = warp_drr.DRR(vol, aff, crop_det)(T)[0, 0]
    torch.testing.assert_close(cropped, full[5:35, 7:33], atol=1e-4, rtol=0)
    # principal point moves with the crop; the projection of a point moves with it
    p = torch.tensor([[5.0, -8.0, 10.0]])
    uv_full = warp_drr.DRR(vol, aff, det).project_points(T, p)[0, 0]
    uv_crop = warp_drr.DRR(vol, aff, crop_det).project_points(T, p)[0, 0]
    torch.testing.assert_close(uv_crop, uv_full - torch.tensor([7.0, 5.0]))
    # resize by 2 down: the pixel-centre rule c' = (c + 1/2)/2 − 1/2, spacing doubled
    half = P.resize_detector(det, 24, 20)
    assert (half.row_spacing, half.col_spacing, half.cx, half.cy) == (6.0, 5.0, 9.75, 11.0)
    uv_half = warp_drr.DRR(vol, aff, half).project_points(T, p)[0, 0]
    torch.testing.assert_close(uv_half, (uv_full + 0.5) / 2 - 0.5)
    # the resized image is close to the render at the resized detector (area-like averaging vs point samples)
    down = P.resize(full, (24, 20))
    direct = warp_drr.DRR(vol, aff, half)(T)[0, 0]
    assert (down - direct).abs().mean() < 0.15 * direct.abs().mean()


def test_blur_log_minmax_and_recipe():
    torch.manual_seed(0)
    img = torch.rand(40, 36) * 100 + 1
    try:
        from torchvision.transforms.functional import gaussian_blur as tv_blur
    except ImportError:  # pragma: no cover - torchvision is a dependency
        tv_blur = None
    ours = P.gaussian_blur(img, 1.0, 5)
    if tv_blur is not None:
        torch.testing.assert_close(ours, tv_blur(img[None], [5, 5], [1.0, 1.0])[0], atol=1e-4, rtol=1e-5)
    assert P.gaussian_blur(img, 0.0) is img
    lin = P.log_transform(img, 65487.0)
    torch.testing.assert_close(lin, math.log(65487.0) - torch.log(img))
    with pytest.raises(ValueError, match="positive intensities"):
        P.log_transform(img - 50.0)
    mm = P.minmax(lin)
    assert mm.min().item() == 0.0 and mm.max().item() == pytest.approx(1.0)
    det = warp_drr.Detector(40, 36, 1020.0, 0.5, 0.5)
    recipe = P.Preprocess(crop=30, blur_sigma=1.0, blur_kernel=5, log_i0=65487.0, size=15)
    out, d = recipe.apply(img, det)
    assert out.shape == (15, 15) and (d.height, d.width) == (15, 15)
    assert d.row_spacing == pytest.approx(1.0) and d.cx == pytest.approx((((35 / 2) - 3) + 0.5) / 2 - 0.5)
    assert "centre crop 30" in recipe.describe() and "resize 15" in recipe.describe()
    deep = dataclasses.replace(P.DEEPFLUORO, size=256)
    assert (deep.crop, deep.blur_kernel, deep.blur_sigma, deep.log_i0, deep.size) == (
        1436,
        5,
        1.0,
        65487.0,
        256,
    )


def test_bad_images():
    det = warp_drr.Detector(10, 10, 100.0, 1.0, 1.0)
    with pytest.raises(ValueError, match="10x10"):
        P.NONE.apply(torch.rand(12, 10), det)
    bad = torch.rand(10, 10)
    bad[3, 4] = float("nan")
    with pytest.raises(ValueError, match="1 NaN"):
        P.NONE.apply(bad, det)
    with pytest.raises(ValueError, match="constant"):
        P.NONE.apply(torch.ones(10, 10), det)
    with pytest.raises(ValueError, match="does not fit"):
        P.center_crop(torch.rand(10, 10), 12)


def test_load_image_formats(tmp_path):
    arr = (np.arange(30 * 20, dtype=np.float64).reshape(30, 20) * 97 % 65535).astype(np.uint16)
    np.save(tmp_path / "a.npy", arr.astype(np.float32)[None])
    img, meta = P.load_image(tmp_path / "a.npy")
    assert img.shape == (30, 20) and img.dtype == np.float32 and meta["height"] == 30
    PIL = pytest.importorskip("PIL.Image")
    PIL.fromarray(arr).save(tmp_path / "a.png")  # 16-bit grayscale PNG
    png, meta = P.load_image(tmp_path / "a.png")
    assert np.array_equal(png, arr.astype(np.float32)) and png.max() > 255
    PIL.fromarray(arr).save(tmp_path / "a.tif")
    tif, _ = P.load_image(tmp_path / "a.tif")
    assert np.array_equal(tif, arr.astype(np.float32))
    PIL.fromarray(np.zeros((4, 4, 3), dtype=np.uint8)).save(tmp_path / "rgb.png")
    with pytest.raises(ValueError, match="colour"):
        P.load_image(tmp_path / "rgb.png")
    with pytest.raises(FileNotFoundError):
        P.load_image(tmp_path / "missing.npy")
    np.save(tmp_path / "nan.npy", np.full((4, 4), np.nan, dtype=np.float32))
    with pytest.raises(ValueError, match="NaN"):
        P.load_image(tmp_path / "nan.npy")
    np.save(tmp_path / "vol.npy", np.zeros((2, 4, 4), dtype=np.float32))
    with pytest.raises(ValueError, match="2-D"):
        P.load_image(tmp_path / "vol.npy")
    (tmp_path / "x.jpg").write_bytes(b"")
    with pytest.raises(ValueError, match="unsupported"):
        P.load_image(tmp_path / "x.jpg")


def test_dicom_needs_pydicom(tmp_path):
    (tmp_path / "a.dcm").write_bytes(b"\0" * 200)
    try:
        import pydicom  # noqa: F401
    except ImportError:
        with pytest.raises(ImportError, match="pydicom"):
            P.load_image(tmp_path / "a.dcm")
        return
    with pytest.raises(ValueError, match="DICOM"):
        P.load_image(tmp_path / "a.dcm")
