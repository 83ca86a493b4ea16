"""Bad input gets an error that names the problem, before any kernel runs."""

import pytest
import torch

import warp_drr

from .helpers import rotation

VOL = torch.rand(6, 7, 8)
AFF = torch.eye(4, dtype=torch.float64)
S = torch.tensor([[-10.0, 3.0, 3.0]])
T = torch.tensor([[20.0, 3.0, 3.0]])
DET = warp_drr.Detector(8, 8, sdd=100.0, row_spacing=1.0, col_spacing=1.0)


def _pose():
    P = torch.eye(4)
    P[2, 3] = -50.0
    return P[None]


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        (dict(volume=torch.rand(6, 7)), ValueError, r"volume must have shape \(X, Y, Z\)"),
        (dict(volume=torch.rand(0, 7, 8)), ValueError, "volume is empty"),
        (dict(volume=torch.randint(0, 5, (6, 7, 8))), TypeError, "volume must be one of float16, float32, float64"),
        (dict(volume=VOL.numpy()), TypeError, "volume must be a torch.Tensor"),
        (dict(sources=torch.rand(1, 2)), ValueError, r"sources must have shape \(\.\.\., 3\)"),
        (dict(targets=torch.rand(4, 3).int()), TypeError, "targets must be float32 or float64"),
        (dict(sources=S.double()), TypeError, "must share one dtype"),
        (dict(volume=VOL.double()), TypeError, "may not be more precise"),
        (dict(sources=torch.rand(2, 3), targets=torch.rand(5, 3)), ValueError, "do not broadcast"),
        (dict(sources=torch.rand(0, 3)), ValueError, "no rays"),
        (dict(affine=torch.zeros(4, 4)), ValueError, "last row"),
        (dict(affine=torch.diag(torch.tensor([1.0, 0.0, 1.0, 1.0]))), ValueError, "singular"),
        (dict(affine=torch.eye(3)), ValueError, r"\(4, 4\) voxel -> world"),
        (dict(volume=VOL.clone().index_fill_(0, torch.tensor([2]), float("nan"))), ValueError, "volume.*NaN"),
        (dict(sources=torch.tensor([[float("inf"), 0.0, 0.0]])), ValueError, "sources.*NaN or Inf"),
        (dict(targets=torch.tensor([[float("nan"), 0.0, 0.0]])), ValueError, "targets.*NaN or Inf"),
        (dict(affine=AFF.clone().fill_diagonal_(float("nan"))), ValueError, "affine contains NaN"),
        (dict(sources=S.to("meta")), ValueError, "one device"),
        (dict(method="raymarch"), ValueError, "method must be one of"),
        (dict(samples_per_voxel=0.0), ValueError, "samples_per_voxel"),
    ],
)
def test_project_rejects(kwargs, error, match):
    args = dict(volume=VOL, affine=AFF, sources=S, targets=T)
    extra = {k: kwargs.pop(k) for k in ("method", "samples_per_voxel") if k in kwargs}
    args.update(kwargs)
    with pytest.raises(error, match=match):
        warp_drr.project(args["volume"], args["affine"], args["sources"], args["targets"], **extra)


def test_drr_rejects_bad_poses():
    drr = warp_drr.DRR(VOL, AFF, DET)
    P = _pose()
    scaled = P.clone()
    scaled[0, :3, :3] *= 1.1
    reflected = P.clone()
    reflected[0, 0, 0] = -1.0
    sheared = P.clone()
    sheared[0, 0, 1] = 0.2
    bad_row = P.clone()
    bad_row[0, 3, 0] = 1.0
    nan = P.clone()
    nan[0, 1, 3] = float("nan")
    for pose, match in [
        (scaled, "not rigid"),
        (sheared, "not rigid"),
        (reflected, "reflection"),
        (bad_row, "last row"),
        (nan, "NaN or Inf"),
        (P[None], r"\(B, 4, 4\)"),
        (P[:0], "no poses"),
        (P.int(), "float32 or float64"),
    ]:
        with pytest.raises((ValueError, TypeError), match=match):
            drr(pose)
    with pytest.raises(ValueError, match="is on meta"):
        drr(P.to("meta"))
    with pytest.raises(ValueError, match=r"K must be a \(1, 3, 3\)"):
        drr(P, K=torch.eye(3))
    skewed = DET.K.float()[None].clone()
    skewed[0, 0, 1] = 2.0
    with pytest.raises(ValueError, match="no skew"):
        drr(P, K=skewed)
    mirrored = DET.K.float()[None].clone()
    mirrored[0, 0, 0] *= -1
    with pytest.raises(ValueError, match="focal lengths must be positive"):
        drr(P, K=mirrored)


def test_rotation_is_accepted_as_rigid():
    drr = warp_drr.DRR(VOL, AFF, DET)
    P = _pose()
    P[0, :3, :3] = rotation((1.0, 2.0, 3.0), 2.5).float()
    assert torch.isfinite(drr(P)).all()


def test_drr_rejects_bad_construction():
    with pytest.raises(ValueError, match="volume contain"):
        warp_drr.DRR(torch.full((4, 4, 4), float("nan")), AFF, DET)
    with pytest.raises(ValueError, match="singular"):
        warp_drr.DRR(VOL, torch.diag(torch.tensor([1.0, 1.0, 0.0, 1.0])), DET)
    with pytest.raises(TypeError, match="Detector"):
        warp_drr.DRR(VOL, AFF, (8, 8))


@pytest.mark.parametrize(
    "args, match",
    [
        ((0, 8, 100.0, 1.0, 1.0), "height must be a positive integer"),
        ((8, 0, 100.0, 1.0, 1.0), "width must be a positive integer"),
        ((8, 8, 0.0, 1.0, 1.0), "sdd must be a positive"),
        ((8, 8, 100.0, -1.0, 1.0), "row_spacing must be a positive"),
        ((8, 8, 100.0, 1.0, float("nan")), "col_spacing must be a positive"),
        ((8.5, 8, 100.0, 1.0, 1.0), "height must be a positive integer"),
    ],
)
def test_detector_rejects(args, match):
    with pytest.raises(ValueError, match=match):
        warp_drr.Detector(*args)


def test_detector_from_K_rejects_mirrored_and_skewed():
    K = torch.tensor([[-5257.7, 0.0, 767.5], [0.0, -5257.7, 767.5], [0.0, 0.0, 1.0]])
    with pytest.raises(ValueError, match="negative focal length"):
        warp_drr.Detector.from_K(K, 1536, 1536, sdd=1020.0)
    K2 = torch.tensor([[100.0, 3.0, 4.0], [0.0, 100.0, 4.0], [0.0, 0.0, 1.0]])
    with pytest.raises(ValueError, match="no skew"):
        warp_drr.Detector.from_K(K2, 8, 8, sdd=100.0)
