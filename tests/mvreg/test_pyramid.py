"""The volume pyramid (RegisterConfig.drr.pyramid): coarse renders integrate the CT shrunk by their factor."""

import torch

import warp_drr
from mvreg import register as R
from mvreg.preprocess import resize_detector
from mvreg.register.problem import RegistrationProblem, shrink_volume
from mvreg.sampling import volume_center

from .test_register import _clean_problem


def test_shrink_volume_keeps_the_mass_and_the_centre_of_each_block():
    torch.manual_seed(0)
    vol = torch.rand(5, 4, 6)
    affine = torch.diag(torch.tensor([1.5, 2.0, 0.5, 1.0], dtype=torch.float64))
    affine[:3, 3] = torch.tensor([-3.0, 4.0, 1.0], dtype=torch.float64)
    small, A = shrink_volume(vol, affine, 2)
    assert small.shape == (3, 2, 3)  # zero-padded to whole blocks
    # each block's mean times its 8 voxels is the block's mass; zero padding adds none
    assert torch.allclose(small.sum() * 8, vol.sum(), rtol=1e-5)
    torch.testing.assert_close(small[0, 0, 0], vol[:2, :2, :2].mean())
    # block (1, 0, 2)'s centre is the centre of voxels 2-3, 0-1, 4-5 of the original grid
    centre = A @ torch.tensor([1.0, 0.0, 2.0, 1.0], dtype=torch.float64)
    want = affine @ torch.tensor([2.5, 0.5, 4.5, 1.0], dtype=torch.float64)
    torch.testing.assert_close(centre, want)
    mx, _ = shrink_volume((vol > 0.9).float(), affine, 2, reduce="max")
    assert mx[0, 0, 0] == float((vol[:2, :2, :2] > 0.9).any())


def test_a_coarse_render_of_the_shrunk_volume_matches_the_full_volumes():
    scene, vol, _eps, T, targets = _clean_problem(1, 1)
    det = resize_detector(scene.detector, 16, 16)
    full = RegistrationProblem(vol, scene.affine, scene.detector, targets)
    shrunk = RegistrationProblem(vol, scene.affine, scene.detector, targets, pyramid=True)
    with torch.no_grad():
        a = full.drr(det, factor=2)(T.reshape(2, 4, 4).float())
        b = shrunk.drr(det, factor=2)(T.reshape(2, 4, 4).float())
        c = shrunk.drr(det, factor=1)(T.reshape(2, 4, 4).float())
    torch.testing.assert_close(c, a, atol=0, rtol=0)  # factor 1 (and no pyramid) renders the volume itself
    assert not torch.equal(a, b)
    corr = torch.corrcoef(torch.stack([a.flatten(), b.flatten()]))[0, 1]
    assert corr > 0.95, corr  # the 32³ phantom shrunk to 16³ (its 11 mm voxels): a coarse level's image
    assert abs(float(b.sum() / a.sum()) - 1) < 0.05  # the line integrals are kept
    assert 2 in shrunk._shrunk and isinstance(shrunk.drr(det, factor=2), warp_drr.DRR)  # shrunk once, cached


def test_registration_with_the_pyramid_recovers_the_pose():
    scene, vol, _eps, T, targets = _clean_problem(1, 1)
    center = volume_center(tuple(scene.hu.shape), scene.affine)
    noise = torch.tensor([0.02, -0.03, 0.02, 6.0, -5.0, 8.0], dtype=torch.float64)
    T0 = R.PoseModel.independent(T, center).poses(noise.expand(1, 2, 6))
    # the coarse level's optimum is the shrunk volume's, a little off the full one's: the full-resolution level
    # needs its iterations to come back (at 120 in all one view ended 1.2 mm off, at 240 both under 0.1 mm)
    settings = {"local.iterations": 240, "local.levels": (2, 1), "local.optimizer.schedule": "step",
                "local.return_best": True, "drr.pyramid": True}  # fmt: skip
    res = R.register(vol, scene.affine, scene.detector, targets, R.PoseModel.independent(T0, center),
                     R.register_preset("paper", settings), bone=scene.hu > 350)  # fmt: skip
    from mvreg import metrics as M

    err = M.mtre_3d(T, res.T_world_from_cam, scene.points)
    assert err.max() < 0.5, err
    assert "pyramid" in R.register_preset("paper", settings).describe(False)


def test_a_problem_builds_each_renderer_once_for_every_copy_and_stage():
    scene, vol, _eps, T, targets = _clean_problem(1, 1)
    det = resize_detector(scene.detector, 16, 16)
    problem = RegistrationProblem(vol, scene.affine, scene.detector, targets, bone=scene.hu > 350, pyramid=True)
    labels = problem.bone_labels()
    assert problem.bone_labels() is labels  # one label tensor per problem
    plain, bone2 = problem.drr(det, factor=2), problem.drr(det, labels, factor=2)
    # the retries' and the recapture stage's copies (select / repeat) render through the same modules
    for copy in (problem, problem.select(torch.tensor([0])), problem.repeat(3)):
        assert copy.drr(det, factor=2) is plain and copy.drr(det, copy.bone_labels(), factor=2) is bone2
    assert problem.drr() is not plain and problem.drr() is problem.drr(scene.detector, factor=1)
    # the shrunk volume once, rendered with and without the bone channel (in either order)
    with torch.no_grad():
        two = bone2(T.reshape(2, 4, 4).float())
        one = plain(T.reshape(2, 4, 4).float())
    assert two.shape == (2, 2, 16, 16)
    torch.testing.assert_close(two.sum(1), one.view(2, 16, 16), rtol=1e-5, atol=1e-6)  # the channels add up
    other = RegistrationProblem(vol, scene.affine, scene.detector, targets, bone=scene.hu > 350, pyramid=True)
    assert other.drr(det, other.bone_labels(), factor=2).channels == (0, 1)  # labelled first, then plain
    assert isinstance(other.drr(det, factor=2), warp_drr.DRR)
