"""DiffDRR 0.6 interop: pure-math checks of the pose and pixel conventions always; the same image as DiffDRR
itself (float64, to 1e-5) where DiffDRR is installed."""

import math

import pytest
import torch

import warp_drr
from warp_drr import interop as I

F64 = torch.float64


def _axis(axis, a):
    c, s = math.cos(a), math.sin(a)
    return torch.tensor(
        {"X": [[1, 0, 0], [0, c, -s], [0, s, c]], "Y": [[c, 0, s], [0, 1, 0], [-s, 0, c]],
         "Z": [[c, -s, 0], [s, c, 0], [0, 0, 1]]}[axis], dtype=F64)  # fmt: skip


def test_rotation_parameterisations_by_hand():
    a = torch.tensor([[0.3, -0.5, 0.7]], dtype=F64)
    for conv in ("ZXY", "XYZ", "ZYZ"):
        R = I.diffdrr_rotation_matrix(a, "euler_angles", conv)[0]
        torch.testing.assert_close(R, _axis(conv[0], 0.3) @ _axis(conv[1], -0.5) @ _axis(conv[2], 0.7))
    torch.testing.assert_close(
        I.diffdrr_rotation_matrix(a * 180 / math.pi, "euler_angles", "ZXY", degrees=True),
        I.diffdrr_rotation_matrix(a, "euler_angles", "ZXY"),
    )
    # a rotation vector and its quaternion (w, x, y, z) give the same matrix; a half turn about z by hand
    v = torch.tensor([[0.2, -0.4, 0.5]], dtype=F64)
    th = v.norm()
    q = torch.cat([torch.cos(th / 2).reshape(1, 1), torch.sin(th / 2) * v / th], 1)
    torch.testing.assert_close(I.diffdrr_rotation_matrix(v, "axis_angle"), I.diffdrr_rotation_matrix(3 * q, "quaternion"))
    torch.testing.assert_close(
        I.diffdrr_rotation_matrix(torch.tensor([[0, 0, math.pi]], dtype=F64), "axis_angle")[0],
        torch.diag(torch.tensor([-1.0, -1.0, 1.0], dtype=F64)), atol=1e-12, rtol=0,
    )  # fmt: skip
    with pytest.raises(ValueError, match="convention"):
        I.diffdrr_rotation_matrix(a, "euler_angles", "ZZY")
    with pytest.raises(ValueError, match="unsupported"):
        I.diffdrr_rotation_matrix(a, "se3_log_map")


def test_translation_is_in_the_rotated_axes_and_round_trips():
    rot = torch.tensor([[0.1, 0.2, -0.3]], dtype=F64)
    t = torch.tensor([[4.0, 700.0, -5.0]], dtype=F64)
    E = I.diffdrr_pose_matrix(rot, t, "euler_angles", "ZXY")
    R = I.diffdrr_rotation_matrix(rot, "euler_angles", "ZXY")[0]
    torch.testing.assert_close(E[0, :3, 3], R @ t[0])
    torch.testing.assert_close(I.diffdrr_translation(E), t)
    T = I.warp_pose_from_diffdrr(E, "AP")
    assert torch.allclose(torch.linalg.det(T[:, :3, :3]), torch.ones(1, dtype=F64))
    torch.testing.assert_close(I.diffdrr_from_warp_pose(T, "AP"), E)
    torch.testing.assert_close(T, E @ I.REORIENT["AP"] @ torch.diag(torch.tensor([-1.0, -1, 1, 1], dtype=F64)))
    with pytest.raises(ValueError, match="reflection"):
        I.warp_pose_from_diffdrr(E, "PA")
    with pytest.raises(ValueError, match="orientation"):
        I.warp_pose_from_diffdrr(E, "LR")


@pytest.mark.parametrize("H,W", [(4, 6), (5, 3)])
def test_pixel_order_matches_diffdrrs_detector_grid(H, W):
    """DiffDRR (reverse_x_axis=True) puts pixel (row, col) at camera ((W/2 − col − ½)·delx, (H/2 − row − ½)·dely,
    sdd) and maps it to world by E · reorient; warp_drr's ray of the same pixel must end at the same point."""
    sdd, delx, dely = 1000.0, 1.25, 0.75
    det = I.detector_from_diffdrr(sdd, H, W, delx, dely)
    E = I.diffdrr_pose_matrix(torch.tensor([[0.2, -0.1, 0.3]], dtype=F64), torch.tensor([[1.0, 500.0, 2.0]], dtype=F64),
                              "axis_angle")  # fmt: skip
    rows, cols = torch.meshgrid(torch.arange(H, dtype=F64), torch.arange(W, dtype=F64), indexing="ij")
    cam = torch.stack([(W / 2 - cols - 0.5) * delx, (H / 2 - rows - 0.5) * dely, torch.full_like(rows, sdd),
                       torch.ones_like(rows)], -1)  # fmt: skip
    world_dd = (E[0] @ I.REORIENT["AP"] @ cam.reshape(-1, 4).T).T[:, :3].reshape(H, W, 3)
    drr = warp_drr.DRR(torch.ones(2, 2, 2, dtype=F64), torch.eye(4, dtype=F64), det)
    src, tgt = drr.rays(I.warp_pose_from_diffdrr(E, "AP"))
    torch.testing.assert_close(tgt[0], world_dd)
    torch.testing.assert_close(src[0, 0, 0], E[0, :3, 3])
    kw = I.diffdrr_detector_kwargs(det)
    assert (kw["height"], kw["width"], kw["delx"], kw["dely"], kw["sdd"]) == (H, W, delx, dely, sdd)
    with pytest.raises(ValueError, match="reverse_x_axis"):
        I.detector_from_diffdrr(sdd, H, W, delx, dely, reverse_x_axis=False)
    with pytest.raises(ValueError, match="x0, y0"):
        I.detector_from_diffdrr(sdd, H, W, delx, dely, x0=1.0)


@pytest.mark.extras
def test_same_image_as_diffdrr():
    pytest.importorskip("diffdrr")
    torchio = pytest.importorskip("torchio")
    import numpy as np
    from diffdrr.data import read
    from diffdrr.drr import DRR

    hu = torch.full((20, 16, 12), -1000.0)
    hu[4:16, 3:13, 2:10] = 50.0
    hu[8:12, 6:10, 2:10] = 1000.0
    affine = np.diag([2.0, 2.5, 3.0, 1.0])
    affine[:3, 3] = [5.0, -7.0, 11.0]
    subject = read(torchio.ScalarImage(tensor=hu[None], affine=affine), orientation="AP", center_volume=True)
    H, W = 17, 24  # odd and even, not square: the pixel order shows
    dd = DRR(subject, sdd=1020.0, height=H, delx=2.0, width=W, dely=1.5, renderer="siddon").to(F64)
    g = I.from_diffdrr(dd)
    ours = warp_drr.DRR(g.volume.to(F64), g.affine, g.detector)
    rot = torch.tensor([[0.1, -0.2, 0.15], [0.0, 0.0, 0.0]], dtype=F64)
    trans = torch.tensor([[3.0, 800.0, -4.0], [0.0, 850.0, 0.0]], dtype=F64)
    for param, r in (("euler_angles", rot), ("axis_angle", rot)):
        conv = "ZXY" if param == "euler_angles" else None
        with torch.no_grad():
            want = dd(r, trans, parameterization=param, convention=conv)
        got = ours(g.pose(I.diffdrr_pose_matrix(r, trans, param, conv)))
        assert want.shape == got.shape == (2, 1, H, W) and float(want.max()) > 1.0
        torch.testing.assert_close(got, want, atol=1e-5, rtol=0)
    # the parameterisations against DiffDRR's own convert
    from diffdrr.pose import convert

    q = torch.tensor([[0.9, 0.1, -0.3, 0.2]], dtype=F64)
    for param, r, conv in (("quaternion", q / q.norm(), None), ("axis_angle", rot[:1], None),
                           ("euler_angles", rot[:1], "XZY")):  # fmt: skip
        torch.testing.assert_close(
            I.diffdrr_pose_matrix(r, trans[:1], param, conv),
            convert(r, trans[:1], parameterization=param, convention=conv).matrix.to(F64),
        )
    # and back: a warp_drr pose rendered by DiffDRR through its matrix parameterisation
    T = g.pose(I.diffdrr_pose_matrix(rot, trans, "euler_angles", "ZXY"))
    with torch.no_grad():
        want = dd(I.diffdrr_from_warp_pose(T, g.reorient), parameterization="matrix")
    torch.testing.assert_close(ours(T), want, atol=1e-5, rtol=0)
