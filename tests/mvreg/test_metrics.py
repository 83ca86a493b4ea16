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


def test_paper_compatible_figure_smrsr_and_summary_by_hand():
    # mRPE 2 mm → the paper-compatible figure is 2 × 0.194 = 0.388 (not a distance)
    assert metrics.paper_compatible_mtre(torch.tensor(2.0)).item() == pytest.approx(0.388)
    assert metrics.PAPER_SPACING_FACTOR == 0.194
    # SMRSR: strictly under 1 mm, in percent of images
    assert metrics.smrsr([0.2, 0.99, 1.0, 3.0]) == 50.0
    assert metrics.smrsr([0.5], threshold_mm=0.4) == 0.0
    assert math.isnan(metrics.smrsr([]))
    s = metrics.summarize([1.0, 2.0, 3.0, 10.0])
    assert (s["n"], s["mean"], s["median"], s["min"], s["max"]) == (4, 4.0, 2.5, 1.0, 10.0)
    assert s["std"] == pytest.approx(math.sqrt((9 + 4 + 1 + 36) / 4))  # population std
    assert metrics.summarize([])["n"] == 0


def test_pose_errors_by_hand():
    # camera at the origin looking along +z, K with 1000 px focal length, 0.5 mm pixels (sdd 500 mm)
    K = torch.tensor([[1000.0, 0, 10], [0, 1000.0, 10], [0, 0, 1]], dtype=torch.float64)
    pts = torch.tensor([[0.0, 0.0, 250.0], [20.0, 0.0, 250.0]], dtype=torch.float64)
    T_hat = _pose(t=(1.0, 0.0, 0.0))  # the camera 1 mm to the right: the points 1 mm to the left
    e = metrics.pose_errors(_pose(), T_hat, pts, K, (0.5, 0.5))
    assert e["mtre_3d_mm"].item() == pytest.approx(1.0)
    # on the detector: 1 mm at 250 mm from the source → 4 px at 1000 px focal length → 2 mm at 0.5 mm pixels
    assert e["mrpe_mm"].item() == pytest.approx(2.0)
    assert e["paper_mtre"].item() == pytest.approx(2.0 * 0.194)
    assert e["rot_deg"].item() == pytest.approx(0.0, abs=1e-9)
    assert e["trans_mm"].item() == pytest.approx(1.0)
