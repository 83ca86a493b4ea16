"""Pose-error metrics on hand-computed cases."""

import math

import pytest
import torch

from mvreg import metrics, se3


def _pose(omega=(0.0, 0.0, 0.0), t=(0.0, 0.0, 0.0)):
    T = se3.se3_exp(torch.tensor([*omega, 0.0, 0.0, 0.0], dtype=torch.float64)).clone()
    T[:3, 3] = torch.tensor(t, dtype=torch.float64)
    return T


POINTS = torch.tensor([[0.0, 0.0, 500.0], [40.0, -30.0, 520.0], [-25.0, 10.0, 480.0]], dtype=torch.float64)


def test_identical_poses_have_zero_error():
    T = _pose((0.1, 0.2, -0.1), (5.0, 6.0, 7.0))
    assert metrics.mtre_3d(T, T, POINTS).item() == 0.0
    assert metrics.rotation_error_deg(T, T).item() == pytest.approx(0.0, abs=1e-6)
    assert metrics.translation_error_mm(T, T).item() == 0.0


def test_translation_and_rotation_errors():
    T = _pose()
    T2 = _pose(t=(3.0, 4.0, 0.0))
    assert metrics.mtre_3d(T, T2, POINTS).item() == pytest.approx(5.0, rel=1e-12)
    assert metrics.translation_error_mm(T, T2).item() == pytest.approx(5.0)
    R = _pose(omega=(0.0, math.radians(2.0), 0.0))
    assert metrics.rotation_error_deg(T, R).item() == pytest.approx(2.0, rel=1e-9)
    # a rotation about the source's y axis moves a point at distance r from that axis by 2 r sin(θ/2)
    r = POINTS[:, [0, 2]].norm(dim=-1)
    d = 2 * r * math.sin(math.radians(2.0) / 2)
    assert metrics.mtre_3d(T, R, POINTS).item() == pytest.approx(d.mean().item(), rel=1e-9)


def test_reprojection_error_of_a_shift_parallel_to_the_detector():
    sdd, spacing = 1000.0, 0.5
    K = torch.tensor([[sdd / spacing, 0, 63.5], [0, sdd / spacing, 63.5], [0, 0, 1]], dtype=torch.float64)
    pts = torch.tensor([[0.0, 0.0, 500.0], [10.0, 5.0, 500.0]], dtype=torch.float64)
    T2 = _pose(t=(2.0, 0.0, 0.0))  # camera 2 mm along +x: points move 2 mm the other way, magnified 2×
    err = metrics.reprojection_error_mm(_pose(), T2, pts, K, (spacing, spacing))
    assert err.item() == pytest.approx(2.0 * sdd / 500.0, rel=1e-12)


def test_box_points_and_bad_input():
    A = torch.diag(torch.tensor([2.0, 2.0, 2.0, 1.0], dtype=torch.float64))
    pts = metrics.box_points((9, 9, 9), A)
    assert pts.shape == (8, 3)
    torch.testing.assert_close(pts.mean(0), torch.tensor([8.0, 8.0, 8.0], dtype=torch.float64))
    assert ((pts - 8.0).abs() == 4.5).all()
    with pytest.raises(ValueError, match=r"\(P, 3\)"):
        metrics.mtre_3d(_pose(), _pose(), torch.zeros(0, 3))


def test_smrsr_and_summary_by_hand():
    assert metrics.PAPER_SPACING_FACTOR == 0.194
    # SMRSR: strictly under 1 mm, in percent of images
    assert metrics.smrsr([0.2, 0.99, 1.0, 3.0]) == 50.0
    assert metrics.smrsr([0.5], threshold_mm=0.4) == 0.0
    assert math.isnan(metrics.smrsr([]))
    s = metrics.summarize([1.0, 2.0, 3.0, 10.0])
    assert (s["n"], s["mean"], s["median"], s["min"], s["max"]) == (4, 4.0, 2.5, 1.0, 10.0)
    assert s["std"] == pytest.approx(math.sqrt((9 + 4 + 1 + 36) / 4))  # population std
    assert metrics.summarize([])["n"] == 0


def _detector(sdd=1000.0, spacing=0.5, n=21):
    import warp_drr

    return warp_drr.Detector(n, n, sdd, spacing, spacing)


def test_diffpose_error_of_a_pure_depth_shift():
    # camera at the origin, detector plane z = 1000; the estimate 10 mm further along the beam (+z).
    det = _detector()
    on_axis = torch.tensor([[0.0, 0.0, 500.0]], dtype=torch.float64)
    T_hat = _pose(t=(0.0, 0.0, 10.0))
    # on the axis the landmark projects to the principal point for both poses; the two detector planes lie
    # 10 mm apart, so the evaluator sees 10 mm (× 0.194) where the projection distance is 0
    assert metrics.diffpose_error(_pose(), T_hat, on_axis, det).item() == pytest.approx(10.0 * 0.194)
    assert metrics.reprojection_error_mm(_pose(), T_hat, on_axis, det.K, (0.5, 0.5)).item() == pytest.approx(
        0.0, abs=1e-9
    )
    # off the axis, x = 20 mm at depth 500: the detector point's x is 1000·20/490 vs 1000·20/500, plus the 10 mm
    off = torch.tensor([[20.0, 0.0, 500.0]], dtype=torch.float64)
    dx = 1000 * 20 / 490 - 1000 * 20 / 500
    want = math.hypot(dx, 10.0) * 0.194
    assert metrics.diffpose_error(_pose(), T_hat, off, det).item() == pytest.approx(want, rel=1e-9)


def test_diffpose_error_of_an_in_plane_shift():
    # the estimate 2 mm along +x: a landmark at depth z projects 2·sdd/z mm the other way on the detector, and
    # the detector plane itself moved +2 mm, so the world points differ by 2·(1 − sdd/z)
    det = _detector()
    T_hat = _pose(t=(2.0, 0.0, 0.0))
    mid = torch.tensor([[0.0, 0.0, 500.0], [30.0, -10.0, 500.0]], dtype=torch.float64)  # magnification 2
    assert metrics.diffpose_error(_pose(), T_hat, mid, det).item() == pytest.approx(2.0 * 0.194, rel=1e-9)
    assert metrics.reprojection_error_mm(_pose(), T_hat, mid, det.K, (0.5, 0.5)).item() == pytest.approx(4.0)
    near = torch.tensor([[0.0, 0.0, 250.0]], dtype=torch.float64)  # magnification 4: 2·(1 − 4) = −6 mm
    assert metrics.diffpose_error(_pose(), T_hat, near, det).item() == pytest.approx(6.0 * 0.194, rel=1e-9)
    far = torch.tensor([[0.0, 0.0, 1000.0]], dtype=torch.float64)  # on the detector: the two motions cancel
    assert metrics.diffpose_error(_pose(), T_hat, far, det).item() == pytest.approx(0.0, abs=1e-9)


def test_diffpose_error_of_a_rotation_about_the_source():
    # turning the camera about its source keeps both detector points on the ray through the landmark; for a
    # landmark on the axis the estimate's plane meets that ray at sdd / cos θ from the source
    det = _detector()
    theta = 0.1
    T_hat = _pose(omega=(0.0, theta, 0.0))
    p = torch.tensor([[0.0, 0.0, 500.0]], dtype=torch.float64)
    want = 1000.0 * (1 / math.cos(theta) - 1) * 0.194
    assert metrics.diffpose_error(_pose(), T_hat, p, det).item() == pytest.approx(want, rel=1e-9)
    # ... while the projection distance is sdd · tan θ = 100.3 mm: the two figures differ ~100-fold here
    assert metrics.reprojection_error_mm(_pose(), T_hat, p, det.K, (0.5, 0.5)).item() == pytest.approx(
        1000.0 * math.tan(theta), rel=1e-9
    )


def test_diffpose_error_is_invariant_to_the_world_frame():
    det = _detector(sdd=1020.0, spacing=0.8, n=64)
    T = _pose((0.05, -0.1, 0.02), (5.0, -3.0, 1.0))
    T_hat = _pose((0.08, -0.07, 0.0), (9.0, 2.0, -15.0))
    W = _pose((0.7, -0.4, 1.1), (120.0, -300.0, 45.0))
    e = metrics.diffpose_error(T, T_hat, POINTS, det)
    moved = se3.transform_points(W, POINTS)
    torch.testing.assert_close(metrics.diffpose_error(W @ T, W @ T_hat, moved, det), e)
    assert e.item() > 0.1


def test_pose_errors_by_hand():
    # camera at the origin looking along +z, K with 1000 px focal length, 0.5 mm pixels (sdd 500 mm)
    det = _detector(sdd=500.0, spacing=0.5)
    pts = torch.tensor([[0.0, 0.0, 250.0], [20.0, 0.0, 250.0]], dtype=torch.float64)
    T_hat = _pose(t=(1.0, 0.0, 0.0))  # the camera 1 mm to the right: the points 1 mm to the left
    e = metrics.pose_errors(_pose(), T_hat, pts, det)
    assert e["mtre_3d_mm"].item() == pytest.approx(1.0)
    # on the detector: 1 mm at 250 mm from the source → 4 px at 1000 px focal length → 2 mm at 0.5 mm pixels
    assert e["mrpe_mm"].item() == pytest.approx(2.0)
    # the evaluator: detector points 2 mm back, the plane 1 mm forward → 1 mm, × 0.194
    assert e["diffpose_error"].item() == pytest.approx(1.0 * 0.194)
    assert e["rot_deg"].item() == pytest.approx(0.0, abs=1e-9)
    assert e["trans_mm"].item() == pytest.approx(1.0)
