"""The DeepFluoro loader against files written with the real layout: the data defines correctness."""

import dataclasses

import numpy as np
import pytest
import torch

import warp_drr
from mvreg import preprocess, se3
from mvreg.data import deepfluoro as dfl
from tests.mvreg import deepfluoro_fixture as fx


@pytest.fixture(scope="module")
def df_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("df") / "ipcai_2020_full_res_data.h5"
    info = fx.write_deepfluoro(path)
    return path, info


def test_specimen_by_number_or_name_volume_and_affine(df_file):
    path, info = df_file
    with dfl.DeepFluoroFile(path) as f:
        assert f.specimens == ["17-1882", "18-1109"]
        a = f.specimen(1)
        b = f.specimen("18-1109")
        c = f.specimen("2")
    assert (a.name, a.number, b.name, b.number, c.name) == ("17-1882", 1, "18-1109", 2, "18-1109")
    # numpy sees (z, y, x); the loader returns (X, Y, Z) and the ITK affine origin + D · (spacing ⊙ index)
    assert tuple(a.hu.shape) == fx.SHAPE_XYZ and a.hu.dtype == torch.float32
    i, j, k = fx.BLOB
    assert a.hu[i, j, k] == 3000.0 and int((a.hu == 3000.0).sum()) == 1
    torch.testing.assert_close(a.affine, torch.from_numpy(fx.affine_itk()))
    world = (a.affine @ torch.tensor([i, j, k, 1.0], dtype=torch.float64))[:3]
    torch.testing.assert_close(world, torch.from_numpy(info["17-1882"]["blob_world"]))
    assert list(a.landmarks) == sorted(a.landmarks) and len(a.landmarks) == 14
    assert a.projections == [0, 1, 2]
    shifted = dfl.load_specimen(path, 1, half_voxel_shift=True)
    torch.testing.assert_close(shifted.affine[:3, 3], a.affine[:3, 3] + 0.5)
    torch.testing.assert_close(shifted.landmarks["FH-l"], a.landmarks["FH-l"])  # landmarks never move


def test_oblique_direction_matrix_enters_the_affine(tmp_path):
    path = tmp_path / "d.h5"
    fx.write_deepfluoro(path, specimens=("17-1882",))
    D = se3.so3_exp(torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64)).numpy()
    import h5py

    with h5py.File(path, "r+") as f:
        f["17-1882/vol/dir-mat"][...] = D
    spec = dfl.load_specimen(path, "17-1882")
    torch.testing.assert_close(spec.affine, torch.from_numpy(fx.affine_itk(D=D)))


@pytest.mark.parametrize("rot180", [True, False])
def test_projected_vol_landmarks_reproduce_gt_landmarks(df_file, rot180):
    path, info = df_file
    with dfl.DeepFluoroFile(path) as f:
        spec = f.specimen(1)
        for idx in spec.projections:
            p = f.projection(1, idx, rot180=rot180)
            T = p.T_world_from_cam
            se3.check_transform(T)
            assert torch.linalg.det(T[:3, :3]).item() == pytest.approx(1.0, abs=1e-9)
            assert p.detector.fx > 0 and p.detector.sdd == pytest.approx(1020.0, abs=1e-3)
            assert p.rot180 == bool(fx.VIEWS[idx][3]) and p.rotated == (rot180 and p.rot180)
            names = list(spec.landmarks)
            pts = torch.stack([spec.landmarks[n] for n in names])
            drr = warp_drr.DRR(
                torch.zeros(2, 2, 2, dtype=torch.float64), torch.eye(4, dtype=torch.float64), p.detector
            )
            uv = drr.project_points(T[None], pts)[0].numpy()
            gt = np.stack([p.landmarks[n] for n in names])
            assert np.abs(uv - gt).max() < 1e-6  # sub-pixel by far: the geometry is exact
            # and the flips are the documented ones: the raw file's gt-landmarks map to these
            raw = fx.project_deepfluoro(fx.K, info["17-1882"]["E"], info["17-1882"]["G"][idx], pts.numpy())
            want = raw.copy()
            if p.flips[0]:
                want[:, 0] = fx.SIZE - 1 - want[:, 0]
            if p.flips[1]:
                want[:, 1] = fx.SIZE - 1 - want[:, 1]
            assert np.abs(gt - want).max() < 1e-9
            assert p.flips == ((not p.rotated), p.rotated)


def test_render_of_the_blob_peaks_where_the_image_and_project_points_say(df_file):
    """The image flip matches the pose: the DRR of a one-voxel blob, the preprocessed real image's dark spot
    (bright after the log transform) and project_points all agree, through crop and resize."""
    path, _ = df_file
    spec = dfl.load_specimen(path, 1)
    recipe = dataclasses.replace(preprocess.DEEPFLUORO, blur_sigma=None, size=128)
    blob_world = (spec.affine @ torch.tensor([*fx.BLOB, 1.0], dtype=torch.float64))[:3]
    mu = (spec.hu == 3000.0).float()
    with dfl.DeepFluoroFile(path) as f:
        for idx in (0, 1):
            p = f.projection(1, idx)
            image, det = recipe.apply(torch.from_numpy(p.image), p.detector)
            assert det.height == det.width == 128
            assert det.col_spacing == pytest.approx(1436 * 0.194 / 128)
            drr = warp_drr.DRR(mu, spec.affine, det)
            T = p.T_world_from_cam.float()[None]
            rendered = drr(T)[0, 0]
            uv = drr.project_points(T, blob_world.float()[None])[0, 0]
            # the blob's shadow is several pixels wide: compare its weighted centroid (u, v)
            c_drr = _centroid(rendered)
            c_img = _centroid((image - image.median()).clamp_min(0))
            assert (c_drr - uv).abs().max() < 0.75, (c_drr, uv)
            assert (c_img - uv).abs().max() < 0.75, (c_img, uv)


def _centroid(img):
    rows, cols = torch.meshgrid(torch.arange(img.shape[0]), torch.arange(img.shape[1]), indexing="ij")
    w = img / img.sum()
    return torch.stack([(w * cols).sum(), (w * rows).sum()])


def test_reflected_extrinsic_is_an_error(tmp_path):
    path = tmp_path / "bad.h5"
    fx.write_deepfluoro(path, specimens=("17-1882",), proper=False)
    with dfl.DeepFluoroFile(path) as f, pytest.raises(dfl.DeepFluoroError, match="determinant"):
        f.projection(1, 0)


@pytest.mark.parametrize(
    "omit, message",
    [
        ("proj-params/intrinsic", "proj-params/intrinsic"),
        ("17-1882/vol/origin", "17-1882/vol/origin"),
        ("17-1882/vol-landmarks/FH-l", None),  # a missing landmark is simply absent
        ("17-1882/projections/001/gt-poses/cam-to-pelvis-vol", "cam-to-pelvis-vol"),
        ("17-1882/projections/000/rot-180-for-up", "rot-180-for-up"),
    ],
)
def test_missing_keys_are_named(tmp_path, omit, message):
    path = tmp_path / "m.h5"
    fx.write_deepfluoro(path, specimens=("17-1882",), omit=omit)
    if message is None:
        spec = dfl.load_specimen(path, 1)
        assert "FH-l" not in spec.landmarks and len(spec.landmarks) == 13
        return
    with pytest.raises(dfl.DeepFluoroError, match=message), dfl.DeepFluoroFile(path) as f:
        f.specimen(1)
        for idx in (0, 1):
            f.projection(1, idx)


def test_bad_specimens_files_and_scalar_shapes(tmp_path):
    path = tmp_path / "s.h5"
    fx.write_deepfluoro(path, specimens=("17-1882",), scalar_shape=())
    with dfl.DeepFluoroFile(path) as f:
        assert f.geometry.height == 1536 and f.geometry.row_spacing == pytest.approx(0.194)
        with pytest.raises(dfl.DeepFluoroError, match=r"specimen 3 .*available: 17-1882 \(1\)"):
            f.specimen(3)
        with pytest.raises(dfl.DeepFluoroError, match="1-6"):
            f.specimen(7)
        with pytest.raises(dfl.DeepFluoroError, match="no projection 009"):
            f.projection(1, 9)
    with pytest.raises(FileNotFoundError, match="not found"):
        dfl.DeepFluoroFile(tmp_path / "missing.h5")
    (tmp_path / "junk.h5").write_text("not hdf5")
    with pytest.raises(dfl.DeepFluoroError, match="HDF5"):
        dfl.DeepFluoroFile(tmp_path / "junk.h5")


def test_segmentation_and_pelvis_mask(df_file):
    path, _ = df_file
    spec = dfl.load_specimen(path, 1, segmentation=True)
    assert spec.seg.shape == spec.hu.shape
    masked = spec.masked_hu()
    assert (masked[spec.seg == 0] == -1000).all() and torch.equal(
        masked[spec.seg == 1], spec.hu[spec.seg == 1]
    )
