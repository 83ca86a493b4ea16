"""Fine registration: its pieces against references, recovery of known poses, failure reports, the CLI."""

import json
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from mvreg import metrics as M
from mvreg import register as R
from mvreg.register.result import pose_problems
from mvreg.register.optim import LocalSteps
from mvreg import se3
from mvreg.losses import ncc
from mvreg.sampling import PoseDistribution, sample_twists, volume_center
from mvreg.scene import build_scene


def _scene(size=32, vox=32, view_angles=None):
    return build_scene(
        volume=None,
        landmarks=None,
        world="RAS",
        phantom_shape=(vox,) * 3,
        phantom_fov_mm=(360.0, 280.0, 320.0),
        phantom_seed=0,
        detector_size=size,
        sdd=1020.0,
        detector_extent_mm=278.6,
        sod=760.0,
        intensity="diffdrr",
        method="siddon",
        device=torch.device("cpu"),
        view_angles=view_angles,
    )


def _clean_problem(groups, seed, twist_variance_factor=2.0, view_angles=None):
    """A scene, its DRR volume, sampled twists ``(G, 2, 6)``, their poses and clean 32² targets at them."""
    scene = _scene(view_angles=view_angles)
    gen = torch.Generator().manual_seed(seed)
    dist = PoseDistribution(twist_variance_factor=twist_variance_factor)
    eps = sample_twists(groups, 2, dist, generator=gen, dtype=torch.float64)
    T = scene.poses(eps)
    vol = scene.contrast(2.5)
    scene.drr.set_volume(vol, check=False)
    with torch.no_grad():
        targets = scene.drr(T.reshape(-1, 4, 4).float()).reshape(groups, 2, 1, 32, 32)
    return scene, vol, eps, T, targets


@pytest.fixture(scope="module")
def problem():
    """Two pairs of clean targets at known poses (32² DRRs of a 32³ phantom) and perturbed starts."""
    scene, vol, eps, T, targets = _clean_problem(2, 1)
    noise = torch.tensor([0.02, -0.03, 0.02, 6.0, -5.0, 8.0], dtype=torch.float64)
    center = volume_center(tuple(scene.hu.shape), scene.affine)
    T0 = R.PoseModel.independent(T, center).poses(noise.expand(2, 2, 6))
    return scene, vol, eps, T, targets, T0, center


def test_similarities_against_references():
    torch.manual_seed(0)
    a, b = torch.rand(3, 1, 20, 18), torch.rand(3, 1, 20, 18)
    torch.testing.assert_close(R.similarity_target(a, "ncc")(b), ncc(a, b), atol=1e-6, rtol=0)
    assert torch.allclose(R.similarity_target(a, "ncc")(a * 3 + 1), torch.ones(3), atol=1e-5)
    # multiscale NCC: 0.5 global + 0.5 mean over every 5x5 window (stride 1) of the window's NCC, brute force
    sim = R.similarity_target(a, "mncc", patch_size=5, patch_weight=0.5)(b)
    za = (a - a.mean((2, 3), keepdim=True)) / a.std((2, 3), unbiased=False, keepdim=True)
    zb = (b - b.mean((2, 3), keepdim=True)) / b.std((2, 3), unbiased=False, keepdim=True)
    pa = F.unfold(za, 5).transpose(1, 2)  # (3, windows, 25)
    pb = F.unfold(zb, 5).transpose(1, 2)
    ca, cb = pa - pa.mean(-1, keepdim=True), pb - pb.mean(-1, keepdim=True)
    local = (ca * cb).mean(-1) / torch.sqrt((ca.pow(2).mean(-1) + 1e-5) * (cb.pow(2).mean(-1) + 1e-5))
    want = 0.5 * (za * zb).flatten(1).mean(1) + 0.5 * local.mean(1)
    torch.testing.assert_close(sim, want, atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="patch size"):
        R.similarity_target(a, "mncc", patch_size=30)
    # with a border mask only the inner pixels (and the windows wholly inside them) count
    from mvreg.preprocess import border_mask

    mask = border_mask(20, 18, 0.1)
    assert mask.sum() == (20 - 4) * (18 - 4)
    inner = (slice(None), slice(None), slice(2, 18), slice(2, 16))
    torch.testing.assert_close(
        R.similarity_target(a, "ncc", mask=mask)(b), ncc(a[inner], b[inner]), atol=1e-6, rtol=0
    )
    junk = b.clone()
    junk[..., :2, :] = 1e3  # a collimator band the mask hides
    torch.testing.assert_close(
        R.similarity_target(a, "mncc", patch_size=5, mask=mask)(junk),
        R.similarity_target(a[inner].contiguous(), "mncc", patch_size=5)(b[inner].contiguous()),
        atol=1e-5,
        rtol=0,
    )
    with pytest.raises(ValueError, match="no pixel"):
        R.similarity_target(a, "ncc", mask=torch.zeros(20, 18, dtype=torch.bool))


def test_view_weights_by_hand():
    s = torch.tensor([[0.5, 0.7], [0.9, 0.1]])
    torch.testing.assert_close(R.view_weights(s), torch.tensor([[0.8, 0.2], [0.2, 0.8]]))
    torch.testing.assert_close(R.view_weights(s, "equal"), torch.full((2, 2), 0.5))
    three = R.view_weights(torch.tensor([[0.3, 0.2, 0.9]]))
    torch.testing.assert_close(three, torch.tensor([[0.1, 0.8, 0.1]]))
    torch.testing.assert_close(R.view_weights(torch.tensor([[0.3]])), torch.tensor([[1.0]]))


def test_adam_update_equals_torch_adam():
    torch.manual_seed(1)
    x_ref = torch.randn(2, 3, 6, dtype=torch.float64, requires_grad=True)
    lr = torch.tensor([7e-3] * 3 + [7.0] * 3, dtype=torch.float64)
    opt = torch.optim.Adam([{"params": [x_ref], "lr": 1.0}])
    x = x_ref.detach().clone()
    m, v = torch.zeros_like(x), torch.zeros_like(x)
    for step in range(1, 6):
        g = torch.randn_like(x)
        x_ref.grad = g * lr  # Adam is invariant to a gradient scale, not to lr: emulate per-entry lr below
        # reference: per-entry learning rates through one Adam per entry scale
        R.adam_update(x, g, m, v, step, lr)
    # compare with torch.optim.Adam run entry by entry (two parameter groups: rotation and translation lr)
    x2 = x_ref.detach().clone()
    rot = x2[..., :3].clone().requires_grad_(True)
    tra = x2[..., 3:].clone().requires_grad_(True)
    opt = torch.optim.Adam([{"params": [rot], "lr": 7e-3}, {"params": [tra], "lr": 7.0}])
    torch.manual_seed(1)
    torch.randn(2, 3, 6, dtype=torch.float64)
    for _ in range(5):
        g = torch.randn(2, 3, 6, dtype=torch.float64)
        rot.grad, tra.grad = g[..., :3].clone(), g[..., 3:].clone()
        opt.step()
    torch.testing.assert_close(x, torch.cat([rot, tra], -1).detach(), atol=1e-12, rtol=1e-10)
    # an inactive entry does not move
    y, m0, v0 = (
        torch.ones(2, 6, dtype=torch.float64),
        torch.zeros(2, 6, dtype=torch.float64),
        torch.zeros(2, 6, dtype=torch.float64),
    )
    R.adam_update(
        y, torch.ones(2, 6, dtype=torch.float64), m0, v0, 1, lr, active=torch.tensor([[True], [False]])
    )
    assert (y[1] == 1).all() and (y[0] < 1).all() and (m0[1] == 0).all()


def test_exp_step_and_the_analytic_tangent_gradient():
    xi = torch.randn(4, 6, dtype=torch.float64) * torch.tensor([0.3] * 3 + [20.0] * 3, dtype=torch.float64)
    torch.testing.assert_close(R.exp_step(xi), se3.se3_exp(xi), atol=1e-12, rtol=0)
    torch.testing.assert_close(R.exp_step(xi * 1e-4), se3.se3_exp(xi * 1e-4), atol=1e-15, rtol=0)
    # the local gradient equals autograd through T(δ) = C · Exp(δ) · C⁻¹ · T at δ = 0
    T = se3.se3_exp(
        torch.randn(1, 2, 6, dtype=torch.float64) * torch.tensor([0.5] * 3 + [300.0] * 3, dtype=torch.float64)
    )
    c = torch.tensor([3.0, -20.0, 11.0], dtype=torch.float64)
    W = torch.randn(4, 4, dtype=torch.float64)

    def loss(Tm):
        return (torch.tanh(Tm / 100) * W).sum()

    steps = LocalSteps(T, c, "cpu")
    leaf = steps.state.clone().requires_grad_(True)
    g_fast = steps.grad(loss(leaf), leaf)
    pm = R.PoseModel.independent(T, c)
    x = torch.zeros(1, 2, 6, dtype=torch.float64, requires_grad=True)
    (g_auto,) = torch.autograd.grad(loss(pm.poses(x)), x)
    torch.testing.assert_close(g_fast, g_auto, atol=1e-9, rtol=1e-7)
    # and the step is the model's: T ← C · Exp(δ) · C⁻¹ · T
    d = torch.randn(1, 2, 6, dtype=torch.float64) * 0.05
    steps.apply(d)
    torch.testing.assert_close(steps.state, pm.poses(d), atol=1e-9, rtol=0)


@pytest.mark.parametrize("sim, schedule", [("ncc", "step"), ("mncc", "none")])
def test_register_recovers_known_poses(problem, sim, schedule):
    scene, vol, _eps, T, targets, T0, _ = problem
    pm = R.PoseModel.independent(T0, volume_center(tuple(scene.hu.shape), scene.affine))
    # At a constant learning rate Adam ends in a limit cycle of a few mm around the optimum, and which point of
    # it the last iterate lands on follows the last bits of the float64 pose algebra (MKL's CPU-specific code
    # paths): the best-similarity iterate is the well-posed answer there, the last one after a decaying schedule.
    cfg = R.register_preset("paper", {"local.iterations": 120, "local.similarity.measure": sim, "local.optimizer.schedule": schedule, "local.similarity.patch_size": 7, "local.return_best": schedule == "none"})
    res = R.register(vol, scene.affine, scene.detector, targets, pm, cfg)
    before = M.mtre_3d(T, T0, scene.points)
    after = M.mtre_3d(T, res.T_world_from_cam, scene.points)
    # 32² pixels of 8.7 mm: a few mm from 12 mm is the recovery to expect at this resolution
    assert (before > 8).all() and (after < 0.3 * before).all() and after.median() < 3.0, (before, after)
    assert (res.similarity > res.similarity_initial).all()
    assert res.status == [["ok", "ok"], ["ok", "ok"]] and res.iterations == [120, 120]
    tr = res.trajectory
    assert tr["similarity"].shape == (120, 2, 2) and tr["T_world_from_cam"].shape == (120, 2, 2, 4, 4)
    se3.check_transform(res.T_world_from_cam)
    torch.testing.assert_close(res.T_initial, T0)
    doc = res.group_json(1, ["a", "b"])
    assert (
        doc["status"] == "ok"
        and doc["views"][0]["name"] == "a"
        and len(doc["trajectory"]["similarity"]) == 120
    )
    json.dumps(doc)


def test_recovery_does_not_depend_on_the_cpus_floating_point_path():
    """The recovery test again under MKL's vendor-neutral code path (what MKL runs on AMD CPUs) and torch's
    scalar (non-SIMD) kernels, one thread: the other CPUs' rounding, forced on this one."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    env = {**os.environ, "MKL_CBWR": "COMPATIBLE", "ATEN_CPU_CAPABILITY": "default", "OMP_NUM_THREADS": "1"}
    test = f"{__file__}::test_register_recovers_known_poses"
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", test]
    root = Path(__file__).resolve().parents[2]
    proc = subprocess.run(cmd, cwd=root, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0 and "2 passed" in proc.stdout, proc.stdout[-3000:] + proc.stderr[-2000:]


def test_coarse_to_fine_and_plateau_stop(problem):
    scene, vol, _eps, T, targets, T0, center = problem
    pm = R.PoseModel.independent(T0, center)
    cfg = R.register_preset("paper", {"local.iterations": 90, "local.levels": (2, 1), "local.optimizer.schedule": "plateau", "local.optimizer.plateau_patience": 3, "local.optimizer.max_plateaus": 2, "local.check_every": 5})
    res = R.register(vol, scene.affine, scene.detector, targets, pm, cfg)
    scales = res.trajectory["scale"].tolist()
    assert scales[0] == 2 and scales[-1] == 1 and set(scales) == {1, 2}
    assert max(res.iterations) < 90  # early stopping ended the groups before the budget
    # The registration as a whole improves. Not every view: on this 32² problem one view of the ~12 mm starts
    # sits near a local optimum, and on which side of it the plateau rule stops changes with the gradient's
    # float32 rounding (summation order), not with the code under test.
    before, after = M.mtre_3d(T, T0, scene.points), M.mtre_3d(T, res.T_world_from_cam, scene.points)
    assert after.median() < 0.7 * before.median()
    assert (after < before).sum() >= 3


def test_scale_shares_and_learning_rates_per_scale(problem):
    cfg = R.register_preset("paper", {"local.iterations": 500, "local.levels": "4:5:1,2:3:0.5,1:1:0.25"}).local
    assert cfg.iterations_per_level() == [277, 166, 57] and cfg.lr_per_level() == [1.0, 0.5, 0.25]
    equal = R.register_preset("paper", {"local.iterations": 500, "local.levels": (4, 2, 1)}).local
    assert equal.iterations_per_level() == [166, 166, 168]
    tiny = R.register_preset("paper", {"local.iterations": 3, "local.levels": "4:9,2:9,1:1"}).local
    assert tiny.iterations_per_level() == [1] * 3
    for bad, match in [("4:1:1,2:x", "factor:share:lr triples"), ("4:1:0,1", "lr must be a positive number"),
                       ("4:1:1:1", "factor:share:lr triples")]:  # fmt: skip
        with pytest.raises(ValueError, match=match):
            R.register_preset("paper", {"local.levels": bad})
    # the factor reaches the optimiser: at scale 1 (the last), Adam's first step moves each twist component
    # by about lr x factor, so a 100-fold smaller factor moves the pose about 100-fold less in one iteration
    # (both engines that run on a CPU)
    scene, vol, _eps, T, targets, T0, center = problem
    for engine in ("loop", "static"):
        moved = []
        for f in (1.0, 0.01):
            cfg = R.register_preset("paper", {"local.iterations": 2, "local.levels": f"2:1:1,1:1:{f}", "local.engine": engine})
            pm = R.PoseModel.independent(T0, center)
            res = R.register(vol, scene.affine, scene.detector, targets, pm, cfg)
            tr = res.trajectory["T_world_from_cam"]  # iteration 0 (scale 2), 1 (scale 1, before its step)
            moved.append((res.T_world_from_cam[..., :3, 3] - tr[1][..., :3, 3]).norm(dim=-1).max())
        assert 50 < moved[0] / moved[1] < 200, engine


def test_carried_moments_make_one_adam_over_the_scales(problem):
    scene, vol, _eps, T, targets, T0, center = problem
    for engine in ("loop", "static"):

        def run(settings):
            model, cfg = R.PoseModel.independent(T0, center), R.register_preset("paper", {"local.engine": engine, **settings})
            return R.register(vol, scene.affine, scene.detector, targets, model, cfg)

        # two scales of the same size with Adam carried over are one run of their iterations
        one = run({"local.iterations": 10}).T_world_from_cam
        carried = run({"local.iterations": 10, "local.levels": (1, 1), "local.optimizer.carry_moments": True}).T_world_from_cam
        fresh = run({"local.iterations": 10, "local.levels": (1, 1)}).T_world_from_cam
        torch.testing.assert_close(carried, one, rtol=0, atol=1e-4)
        assert (fresh - one)[..., :3, 3].norm(dim=-1).max() > 0.1, engine
        # at a new scale a fresh Adam's first step moves every twist component by about its learning rate; the
        # carried moments remember the coarser scale's gradients and move the pose several times less
        moved = {}
        for carry in (False, True):
            res = run({"local.iterations": 80, "local.levels": "2:79,1:1", "local.optimizer.carry_moments": carry,
                       "local.optimizer.schedule": "step", "local.optimizer.step_size": 10})  # fmt: skip
            before = res.trajectory["T_world_from_cam"][79]  # the last scale's one iteration, before its step
            moved[carry] = (res.T_world_from_cam[..., :3, 3] - before[..., :3, 3]).norm(dim=-1)
        assert (moved[False] > 4 * moved[True]).all(), (engine, moved)


def test_level_options():
    p = R.build_parser()
    args = ["--init-poses", "x.json", "--preset", "rig"]
    given = ["--levels", "4:4:1,2:2:0.5,1:1:0.3"]
    cfg = R.register_config_from_args(p.parse_args(args + given)).local
    assert cfg.levels == (R.Level(4, 4, 1), R.Level(2, 2, 0.5), R.Level(1, 1, 0.3)) and not cfg.optimizer.carry_moments
    carry = ["--set", "register.local.optimizer.carry_moments=true"]
    assert R.register_config_from_args(p.parse_args(args + carry)).local.optimizer.carry_moments
    # --levels with factors alone: equal shares and one rate, whatever the preset's per-level values were
    cfg = R.register_config_from_args(p.parse_args(args + ["--levels", "2,1"])).local
    assert cfg.levels == R.levels(2, 1) and cfg.lr_per_level() == [1.0, 1.0]
    with pytest.raises(ValueError, match="factor:share:lr triples"):
        R.register_config_from_args(p.parse_args(args + ["--levels", "1,a,2"]))
    with pytest.raises(ValueError, match="share must be a positive number"):
        R.register_config_from_args(p.parse_args(args + ["--levels", "4:1,2:-1"]))


@pytest.mark.parametrize("fixed", [False, True])
def test_joint_modes(fixed):
    scene, vol, eps, T, targets = _clean_problem(
        1, 3, 0.0 if fixed else 2.0, view_angles=(0.0, math.pi / 2) if fixed else None
    )
    eps_hat = eps + torch.tensor(
        [[0.03, -0.02, 0.02, 8.0, -6.0, 5.0], [-0.01, 0.03, -0.02, -5.0, 7.0, -4.0]], dtype=torch.float64
    )
    d = None if fixed else eps - eps[:, :1]
    pm = R.PoseModel.tied_from_twists(eps_hat, scene.T_world_from_iso, scene.view_references(2), d)
    assert pm.tied and pm.x0.shape == (1, 1, 6)
    res = R.register(
        vol,
        scene.affine,
        scene.detector,
        targets,
        pm,
        # 200 iterations: at 100 the error is still in Adam's noisy phase, where a rounding change anywhere
        # (a float64 sum for a float32 one) moves one problem's result between 0.01 and 1.2 mm
        R.register_preset("paper", {"local.iterations": 200, "local.optimizer.schedule": "step", "mode": "joint"}),
    )
    after = M.mtre_3d(T, res.T_world_from_cam, scene.points)
    assert (after < 0.3 * M.mtre_3d(T, pm.initial_poses(), scene.points)).all()
    # the views stay tied: their relative pose is the known one
    rel = se3.inverse(res.T_world_from_cam[0, 0]) @ res.T_world_from_cam[0, 1]
    if fixed:
        torch.testing.assert_close(rel, se3.inverse(T[0, 0]) @ T[0, 1], atol=1e-6, rtol=0)
    # tied_from_poses recovers the shared twist from consistent poses
    back = R.PoseModel.tied_from_poses(T, scene.T_world_from_iso, scene.view_references(2), d)
    torch.testing.assert_close(back.x0[:, 0], eps[:, 0], atol=1e-9, rtol=0)


def test_divergence_and_leaving_the_volume_are_reported(problem):
    scene, vol, _eps, T, targets, T0, center = problem
    # an absurd learning rate and no best-pose fallback: the similarity falls, the pose flies off
    pm = R.PoseModel.independent(T0[:1], center)
    cfg = R.register_preset("paper", {"local.iterations": 15, "local.optimizer.lr_rot": 0.5, "local.optimizer.lr_trans": 400.0, "local.return_best": False})
    res = R.register(vol, scene.affine, scene.detector, targets[:1], pm, cfg)
    assert res.status[0] == ["failed", "failed"]
    assert all(r for r in res.reasons[0])
    assert res.group_json(0)["status"] == "failed"
    # the checks themselves
    K = scene.detector.K
    img = torch.ones(32, 32)
    inside = T[0, 0].clone()
    inside[:3, 3] = center
    assert "inside the CT" in "; ".join(
        pose_problems(inside, img, scene.detector, K, scene.hu.shape, scene.affine)
    )
    away = T[0, 0].clone()
    away[:3, 3] += 900.0 * away[:3, 0]  # 900 mm sideways: the whole CT projects off the detector
    assert "entirely outside the detector" in "; ".join(
        pose_problems(away, img, scene.detector, K, scene.hu.shape, scene.affine)
    )
    assert "empty" in "; ".join(
        pose_problems(T[0, 0], torch.zeros(32, 32), scene.detector, K, scene.hu.shape, scene.affine)
    )
    assert pose_problems(T[0, 0], img, scene.detector, K, scene.hu.shape, scene.affine) == []


def test_bad_targets(problem):
    scene, vol, _eps, _T, targets, T0, center = problem
    pm = R.PoseModel.independent(T0, center)
    bad = targets.clone()
    bad[0, 1, 0, 3, 3] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        R.register(vol, scene.affine, scene.detector, bad, pm, R.register_preset("paper", {"local.iterations": 2}))
    with pytest.raises(ValueError, match="detector"):
        R.register(
            vol, scene.affine, scene.detector, targets[..., :30, :], pm, R.register_preset("paper", {"local.iterations": 2})
        )
    with pytest.raises(ValueError, match="schedule"):
        R.register_preset("paper", {"local.optimizer.schedule": "cosine"})


# ----------------------------------------------------------------------------------------------------------
# the command line
# ----------------------------------------------------------------------------------------------------------


def _simulate(out, size, vox, seed=2, clean=False):
    """Two simulated views (mvreg.simulate; ``clean``: without noise, blur or shutters) and an initial guess
    2°-ish / 9 mm away from the truth."""
    from mvreg import simulate

    argv = ["--out", str(out), "--size", str(size), "--phantom-shape", str(vox), "--seed", str(seed), "--png"]
    argv += ["--clean"] if clean else []
    assert simulate.main(argv) == 0
    truth = json.loads((out / "truth.json").read_text())
    T = torch.tensor(truth["T_world_from_cam"], dtype=torch.float64)
    scene = _scene(size, vox)
    center = volume_center(tuple(scene.hu.shape), scene.affine)
    T0 = R.PoseModel.independent(T[None], center).poses(
        torch.tensor([0.02, -0.02, 0.01, 5.0, -6.0, 4.0], dtype=torch.float64).expand(1, 2, 6)
    )[0]
    (out / "init.json").write_text(json.dumps({"T_world_from_cam": T0.tolist()}))
    return out


@pytest.fixture(scope="module")
def sim_dir(tmp_path_factory):
    """Two simulated views at 32² of the 32³ phantom (the tiny checkpoints' geometry)."""
    return _simulate(tmp_path_factory.mktemp("sim"), 32, 32)


def test_cli_register_from_given_poses(tmp_path, capsys):
    sim = _simulate(tmp_path / "sim64", 64, 48)  # 64² (4.4 mm pixels): enough detail to refine 9 mm errors
    out = tmp_path / "r.json"
    args = [
        "--images", str(sim / "view0.npy"), str(sim / "view1.png"),
        "--detector", str(sim / "detector.json"),
        "--init-poses", str(sim / "init.json"),
        "--true-poses", str(sim / "truth.json"),
        "--phantom-shape", "48", "--iterations", "80", "--set", "register.local.optimizer.schedule=step", "--device", "cpu",
        # the simulation's physics: μ DRRs, bone × 1, shutters within 6 % of each side
        "--intensity", "mu", "--bone-multiplier", "1", "--border", "0.06",
        "--out", str(out),
    ]  # fmt: skip
    rc = R.main(args)
    doc = json.loads(out.read_text())
    assert rc == {"ok": 0, "failed": 1, "warning": 3}[doc["status"]]
    assert doc["format"] == "mvreg-registration-v1" and len(doc["views"]) == 2
    v = doc["views"][0]
    assert np.array(v["T_world_from_cam"]).shape == (4, 4) and v["errors"]["mtre_3d_mm"] >= 0
    assert "diffpose_error" in v["errors"] and len(doc["trajectory"]["similarity"]) == 80
    assert np.mean([w["errors"]["mrpe_mm"] for w in doc["views"]]) < np.mean(
        [w["errors_initial"]["mrpe_mm"] for w in doc["views"]]
    )
    assert "3D mTRE" in capsys.readouterr().out
    # the bone-contrast fit and the restarts, named per view in the result
    out2 = tmp_path / "r2.json"
    args2 = [a if a != "80" else "10" for a in args[:-1]] + [str(out2), "--set", "register.local.similarity.fit_bone=true", "--restarts", "1"]
    R.main(args2)
    v = json.loads(out2.read_text())["views"][1]
    assert 0.25 <= v["bone_factor"] <= 4 and v["restarts"]["chosen_run"] in (0, 1)
    assert len(v["restarts"]["similarity_per_run"]) == 2


def test_cli_register_from_a_checkpoint(sim_dir, tiny_models, tmp_path):
    out = tmp_path / "c.json"
    args = [
        "--checkpoint", str(tiny_models["cross"]),
        "--images", str(sim_dir / "view0.npy"), str(sim_dir / "view1.npy"),
        "--true-poses", str(sim_dir / "truth.json"),
        "--iterations", "5", "--device", "cpu", "--out", str(out), "--figures", str(tmp_path / "fig"),
    ]  # fmt: skip
    assert R.main(args) in (0, 1, 3)
    doc = json.loads(out.read_text())
    assert doc["initialisation"].startswith("regressor") and "twist_regressor" in doc["views"][0]
    # fixed PA + LAT checkpoint, joint mode: both views share one pose
    out2 = tmp_path / "f.json"
    args = [
        "--checkpoint", str(tiny_models["fixed"]), "--mode", "joint",
        "--images", str(sim_dir / "view0.npy"), str(sim_dir / "view1.npy"),
        "--iterations", "3", "--device", "cpu", "--out", str(out2),
    ]  # fmt: skip
    assert R.main(args) in (0, 1, 3)
    doc = json.loads(out2.read_text())
    assert doc["views_relation"] == "fixed PA+LAT rig"


def test_cli_errors(sim_dir, tiny_models, tmp_path, capsys):
    base = [
        "--images",
        str(sim_dir / "view0.npy"),
        str(sim_dir / "view1.npy"),
        "--device",
        "cpu",
        "--preset",
        "paper",
        "--iterations",
        "2",
    ]
    # no initialisation
    assert R.main(base + ["--detector", str(sim_dir / "detector.json")]) == 2
    assert "initial poses" in capsys.readouterr().err
    # a detector that disagrees with the images
    det = json.loads((sim_dir / "detector.json").read_text())
    det["height"] = 40
    (tmp_path / "d40.json").write_text(json.dumps(det))
    assert (
        R.main(base + ["--detector", str(tmp_path / "d40.json"), "--init-poses", str(sim_dir / "init.json")])
        == 2
    )
    assert "32x32 pixels but the detector is 40x32" in capsys.readouterr().err
    # a checkpoint trained on another geometry
    det = json.loads((sim_dir / "detector.json").read_text())
    det["sdd"] = 900.0
    (tmp_path / "d900.json").write_text(json.dumps(det))
    assert (
        R.main(base + ["--checkpoint", str(tiny_models["cross"]), "--detector", str(tmp_path / "d900.json")])
        == 2
    )
    assert "another geometry" in capsys.readouterr().err
    # a checkpoint trained on another CT
    assert (
        R.main(
            base
            + [
                "--checkpoint",
                str(tiny_models["cross"]),
                "--phantom-shape",
                "32",
                "--volume",
                str(tmp_path / "none.nii.gz"),
            ]
        )
        == 2
    )
    assert "not found" in capsys.readouterr().err
    # a NaN image, a missing image
    bad = np.load(sim_dir / "view0.npy")
    bad[2, 2] = np.nan
    np.save(tmp_path / "nan.npy", bad)
    nan_args = ["--images", str(tmp_path / "nan.npy"), str(sim_dir / "view1.npy"), "--device", "cpu"]
    assert (
        R.main(
            nan_args
            + ["--detector", str(sim_dir / "detector.json"), "--init-poses", str(sim_dir / "init.json")]
        )
        == 2
    )
    assert "NaN" in capsys.readouterr().err
    assert (
        R.main(
            [
                "--images",
                str(tmp_path / "missing.npy"),
                "--init-poses",
                str(sim_dir / "init.json"),
                "--detector",
                str(sim_dir / "detector.json"),
            ]
        )
        == 2
    )
    assert "image not found" in capsys.readouterr().err
    # joint temporal views without their twists
    assert (
        R.main(
            base
            + [
                "--detector",
                str(sim_dir / "detector.json"),
                "--init-poses",
                str(sim_dir / "init.json"),
                "--mode",
                "joint",
            ]
        )
        == 2
    )
    assert "--twists" in capsys.readouterr().err


def test_cli_checkpoint_on_another_ct(sim_dir, tiny_models, tmp_path, capsys):
    import nibabel as nib

    from mvreg.data.phantom import make_phantom

    ph = make_phantom((24, 24, 24), seed=3)
    nib.save(nib.Nifti1Image(ph.hu.numpy(), ph.affine.numpy()), tmp_path / "ct.nii.gz")
    args = ["--checkpoint", str(tiny_models["cross"]), "--volume", str(tmp_path / "ct.nii.gz")]
    args += ["--images", str(sim_dir / "view0.npy"), str(sim_dir / "view1.npy"), "--device", "cpu"]
    assert R.main(args) == 2
    assert "patient-specific" in capsys.readouterr().err


def test_cli_deepfluoro_projections(tmp_path):
    from mvreg.data.deepfluoro import DeepFluoroFile
    from tests.mvreg import deepfluoro_fixture as fx

    h5 = tmp_path / "df.h5"
    fx.write_deepfluoro(h5, specimens=("17-1882",))
    with DeepFluoroFile(h5) as f:
        truth = torch.stack([f.projection(1, i).T_world_from_cam for i in (0, 2)])
    spec_center = torch.from_numpy(fx.volume_center())
    T0 = R.PoseModel.independent(truth[None], spec_center).poses(
        torch.tensor([0.01, 0.0, -0.01, 2.0, -2.0, 1.0], dtype=torch.float64).expand(1, 2, 6)
    )[0]
    (tmp_path / "init.json").write_text(json.dumps({"T_world_from_cam": T0.tolist()}))
    out = tmp_path / "df.json"
    args = [
        "--volume",
        str(h5),
        "--specimen",
        "1",
        "--projections",
        "0,2",
        "--init-poses",
        str(tmp_path / "init.json"),
    ]
    args += ["--size", "64", "--iterations", "3", "--device", "cpu", "--out", str(out)]
    assert R.main(args) in (0, 1, 3)
    doc = json.loads(out.read_text())
    assert doc["world"] == "LPS" and doc["images"] == ["17-1882/000", "17-1882/002"]
    assert "centre crop 1436" in doc["preprocess"] and doc["detector"]["height"] == 64
    assert doc["views"][0]["errors_initial"]["mtre_3d_mm"] > 0  # truth from the file


def test_register_speed_benchmark_smoke(tmp_path):
    import importlib.util
    import sys
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "benchmarks" / "register_speed.py"
    spec = importlib.util.spec_from_file_location("_bench_register_speed", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    out = tmp_path / "speed.json"
    argv = ["--device", "cpu", "--sizes", "16", "--volume-size", "16", "--iterations", "5", "--repeats", "2",
            "--groups", "1,2"]  # fmt: skip
    assert mod.main(argv + ["--warmup", "0", "--similarities", "ncc,mncc", "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["schema"] == "register_speed/2" and len(data["rows"]) == 2 * 2 * 2  # similarities x groups x engines
    for r in data["rows"]:
        assert r["n"] == 2 and r["iterations"] == 5 and r["ms_per_iteration"] > 0
        assert len(r["mtre_final_mm"]) == 2 * r["groups"] and r["image_size"] == 16
        assert r["engine"] == r["engine_asked"] in ("loop", "static")
        assert (r["host_ms_per_iteration"] is None) == (r["engine"] == "loop") and r["device_ms_per_iteration"] is None
    assert [t["verdict"] for t in data["targets"]] == ["not measured (needs --device cuda, 256², 500 iterations)"] * 3
    # the same seeds give the same registration with either engine
    by = {(r["similarity"], r["groups"], r["engine"]): r for r in data["rows"]}
    for sim in ("ncc", "mncc"):
        assert by[sim, 2, "loop"]["mtre_final_mm"] == pytest.approx(by[sim, 2, "static"]["mtre_final_mm"], abs=1e-4)
    with pytest.raises(SystemExit, match="2"):  # a CUDA graph on the CPU: a clear usage error
        mod.main(argv + ["--engines", "graph"])


def test_presets_and_the_returned_iterate():
    # the paper's method returns the last iterate; presets set their recipe and options override single fields
    paper = R.RegisterConfig()
    assert paper.local.return_best is False and paper.local.returned_iterate == "last iterate"
    p = R.build_parser()
    cfg = R.register_config_from_args(p.parse_args(["--init-poses", "x.json"]))
    assert cfg == R.register_preset("temporal", {"local.similarity.border": 0.0, "drr.intensity": "diffdrr", "drr.bone_multiplier": 2.5})
    dp = R.register_config_from_args(p.parse_args(["--preset", "diffpose", "--iterations", "7"]))
    dp_local = dp.local
    assert (dp_local.similarity.measure, dp_local.optimizer.schedule, dp_local.optimizer.lr_rot,
            dp_local.optimizer.lr_trans, dp_local.iterations) == (  # fmt: skip
        "mncc",
        "step",
        7.5e-3,
        7.5,
        7,
    )
    rb = R.register_config_from_args(p.parse_args(["--preset", "robust", "--set", "register.local.return_best=true"]))
    assert rb.local.levels == R.register_preset("robust").local.levels and rb.local.return_best
    assert rb.local.returned_iterate == "best-similarity iterate"
    no_fit = ["--preset", "robust", "--set", "register.local.similarity.fit_bone=false"]
    assert rb.local.similarity.fit_bone and not R.register_config_from_args(p.parse_args(no_fit)).local.similarity.fit_bone
    assert rb.restarts == R.Restarts(count=3, rot_deg=5.0, trans_mm=25.0)
    off = R.register_config_from_args(p.parse_args(["--preset", "robust", "--restarts", "0"]))
    assert off.restarts is None and off.local == rb.local
    with pytest.raises(ValueError, match="unknown registration preset"):
        R.register_preset("fast")


def test_last_iterate_differs_from_the_best_when_the_last_steps_overshoot(problem):
    scene, vol, _eps, _T, targets, T0, center = problem
    pm = R.PoseModel.independent(T0[:1], center)
    # a learning rate that makes the iterates jump about: the last one is not the best one
    kw = {"local.iterations": 12, "local.optimizer.lr_rot": 0.05, "local.optimizer.lr_trans": 60.0}
    last = R.register(vol, scene.affine, scene.detector, targets[:1], pm, R.register_preset("paper", {**kw}))
    best = R.register(
        vol, scene.affine, scene.detector, targets[:1], pm, R.register_preset("paper", {**kw, "local.return_best": True})
    )
    assert (best.similarity >= last.similarity - 1e-6).all()
    assert not torch.allclose(last.T_world_from_cam, best.T_world_from_cam)


def _gc_reference(a, b, inner=None):
    """Gradient correlation from the definition: Sobel derivatives by explicit shifts, then the NCC of each over
    the pixels kept (population std), averaged."""

    def sobel(x):
        H, W = x.shape[-2:]
        s = lambda di, dj: x[..., 1 + di : H - 1 + di, 1 + dj : W - 1 + dj]
        gx = (s(-1, 1) + 2 * s(0, 1) + s(1, 1) - s(-1, -1) - 2 * s(0, -1) - s(1, -1)) / 8
        gy = (s(1, -1) + 2 * s(1, 0) + s(1, 1) - s(-1, -1) - 2 * s(-1, 0) - s(-1, 1)) / 8
        return gx, gy

    out = []
    for ga, gb in zip(sobel(a), sobel(b)):
        fa, fb = ga.flatten(1), gb.flatten(1)
        if inner is not None:
            keep = inner.flatten()
            fa, fb = fa[:, keep], fb[:, keep]
        za = (fa - fa.mean(1, keepdim=True)) / fa.std(1, unbiased=False, keepdim=True)
        zb = (fb - fb.mean(1, keepdim=True)) / fb.std(1, unbiased=False, keepdim=True)
        out.append((za * zb).mean(1))
    return 0.5 * (out[0] + out[1])


def test_gradient_correlation_against_its_definition():
    torch.manual_seed(0)
    a, b = torch.rand(3, 1, 20, 18), torch.rand(3, 1, 20, 18)
    gc = R.similarity_target(a, "gc")
    torch.testing.assert_close(gc(b), _gc_reference(a, b), atol=1e-5, rtol=0)
    torch.testing.assert_close(gc(a * 3 + 1), torch.ones(3), atol=1e-5, rtol=0)
    # an intensity ramp added to the moving image changes its derivatives by a constant: GC does not move
    ramp = torch.linspace(0, 5, 18).expand(20, 18)
    torch.testing.assert_close(gc(a + ramp), torch.ones(3), atol=1e-5, rtol=0)
    assert R.similarity_target(a, "ncc")(a + ramp).max() < 0.9
    # with a mask, only pixels whose 3 x 3 stencil lies inside it count; what lies outside cannot matter
    from mvreg.preprocess import border_mask

    mask = border_mask(20, 18, 0.1)
    inner = mask[1:-1, 1:-1] & mask[2:, 2:] & mask[:-2, :-2]
    junk = b.clone()
    junk[..., :2, :] = 1e3
    gcm = R.similarity_target(a, "gc", mask=mask)
    torch.testing.assert_close(gcm(junk), _gc_reference(a, b, inner), atol=1e-5, rtol=0)
    # it is differentiable and finite for a constant moving image (no edges: similarity 0)
    x = b.clone().requires_grad_(True)
    gc(x).sum().backward()
    assert torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0
    torch.testing.assert_close(gc(torch.ones(3, 1, 20, 18)), torch.zeros(3), atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="3x3"):
        R.similarity_target(torch.rand(1, 1, 2, 8), "gc")


def test_gradient_correlation_registers(problem):
    scene, vol, _eps, T, targets, T0, center = problem
    pm = R.PoseModel.independent(T0, center)
    res = R.register(
        vol, scene.affine, scene.detector, targets, pm, R.register_preset("paper", {"local.iterations": 120, "local.similarity.measure": "gc"})
    )
    before, after = M.mtre_3d(T, T0, scene.points), M.mtre_3d(T, res.T_world_from_cam, scene.points)
    assert (after < 0.5 * before).all(), (before, after)


def test_restart_perturbations_have_the_asked_spread(problem):
    _scene_, _vol, _eps, T, _targets, _T0, center = problem
    from mvreg.register.stages import restart_model as _restart_model

    first = T[:1, :1]  # one view, 4000 restarts of it
    res = type("First", (), {"T_world_from_cam": first})()
    cfg = R.Restarts(count=4000, rot_deg=2.0, trans_mm=10.0, seed=5)
    starts = _restart_model(res, R.PoseModel.independent(first, center), cfg).initial_poses()
    # the twists that lead from the first pose to each start, in its camera frame about the centre
    local = R.PoseModel.independent(first, center)
    xi = se3.se3_log(se3.inverse(local.A) @ starts @ se3.inverse(local.B))
    std = xi.reshape(-1, 6).std(0)
    want = torch.tensor([math.radians(2.0)] * 3 + [10.0] * 3, dtype=torch.float64)
    torch.testing.assert_close(std, want, rtol=0.06, atol=0)
    assert xi.reshape(-1, 6).mean(0).abs().div(want).max() < 0.06


def test_restarts_keep_each_views_best_run(problem):
    scene, vol, _eps, _T, targets, T0, center = problem
    pm = R.PoseModel.independent(T0, center)
    kw = {"local.iterations": 30, "local.optimizer.lr_rot": 3e-3, "local.optimizer.lr_trans": 3.0}
    one = R.register(vol, scene.affine, scene.detector, targets, pm, R.register_preset("paper", {**kw}))
    cfg = R.register_preset("paper", {**kw, "restarts.count": 3, "restarts.rot_deg": 2.0, "restarts.trans_mm": 8.0})
    res = R.register(vol, scene.affine, scene.detector, targets, pm, cfg)
    rs = res.restarts
    assert rs["similarity"].shape == (4, 2, 2) and rs["T_world_from_cam"].shape == (4, 2, 2, 4, 4)
    # run 0 is the run without restarts, bit for bit
    torch.testing.assert_close(rs["T_world_from_cam"][0], one.T_world_from_cam, atol=0, rtol=0)
    # every view keeps its own best run (they need not agree within a pair), by similarity alone
    torch.testing.assert_close(rs["chosen"], rs["similarity"].argmax(0))
    torch.testing.assert_close(res.similarity, rs["similarity"].amax(0))
    assert (res.similarity >= one.similarity).all() and res.iterations == [120, 120]
    for g in range(2):
        for i in range(2):
            torch.testing.assert_close(
                res.T_world_from_cam[g, i], rs["T_world_from_cam"][rs["chosen"][g, i], g, i]
            )
    # the returned similarity is that of the returned pose, scored afresh at full resolution
    sim = R.similarity_target(targets.reshape(4, 1, 32, 32), "ncc")
    with torch.no_grad():
        scene.drr.set_volume(vol, check=False)
        again = sim(scene.drr(res.T_world_from_cam.reshape(4, 4, 4).float())).view(2, 2)
    torch.testing.assert_close(res.similarity.float(), again, atol=1e-5, rtol=0)
    torch.testing.assert_close(res.T_initial, one.T_initial)
    assert res.status == one.status and res.similarity_initial.equal(one.similarity_initial)
    doc = res.group_json(0)
    assert doc["views"][0]["restarts"]["chosen_run"] == int(rs["chosen"][0, 0])
    json.dumps(doc)


def test_restart_choice_skips_unusable_runs():
    from mvreg.register.selection import choose_runs, pose_usable as _pose_ok

    nan = float("nan")
    sim = torch.tensor([[[0.5, 0.2]], [[0.7, nan]], [[0.9, 0.9]]])  # 3 runs, 1 group, 2 views
    valid = torch.tensor([[[True, True]], [[True, True]], [[False, True]]])
    # per view: the best valid finite run; a NaN or a pose that left the volume is never kept
    assert choose_runs(sim, valid).tolist() == [[1, 2]]
    # tied views move together: a run counts only if every view of it is usable
    assert choose_runs(sim, valid, tied=True).tolist() == [[0, 0]]
    # ties and nothing usable keep the first run
    assert choose_runs(torch.full((3, 1, 2), 0.4), torch.ones(3, 1, 2, dtype=torch.bool)).tolist() == [[0, 0]]
    assert choose_runs(sim, torch.zeros(3, 1, 2, dtype=torch.bool)).tolist() == [[0, 0]]
    reasons = [["", "the similarity fell from 0.5 to 0.4"], ["the source lies inside the CT", ""]]
    assert _pose_ok(reasons) == [[True, True], [False, True]]


def test_restarts_of_a_tied_model_choose_per_group():
    scene, vol, eps, _T, targets = _clean_problem(1, 3)
    d = eps - eps[:, :1]
    eps_hat = eps + torch.tensor([0.03, -0.02, 0.02, 8.0, -6.0, 5.0], dtype=torch.float64)
    pm = R.PoseModel.tied_from_twists(eps_hat, scene.T_world_from_iso, scene.view_references(2), d)
    cfg = R.register_preset("paper", {"local.iterations": 20, "mode": "joint", "restarts.count": 2, "restarts.rot_deg": 1.0, "restarts.trans_mm": 5.0})
    res = R.register(vol, scene.affine, scene.detector, targets, pm, cfg)
    chosen = res.restarts["chosen"]
    assert chosen[0, 0] == chosen[0, 1] == res.restarts["similarity"].mean(2).argmax(0)[0]
    # the views stay tied through the known twists in every run, the chosen one included
    back = R.PoseModel.tied_from_poses(
        res.T_world_from_cam, scene.T_world_from_iso, scene.view_references(2), d
    )
    torch.testing.assert_close(back.poses(back.x0), res.T_world_from_cam, atol=1e-6, rtol=0)


def test_pose_model_for_a_scene_is_the_one_choice_of_every_caller():
    """PoseModel.for_scene: independent views rotate about the CT centre; joint views are tied through the
    scene's reference frames, by the known twists of temporal views or by nothing more for the fixed rig."""
    scene, _vol, eps, T, _targets = _clean_problem(2, 5)
    ind = R.PoseModel.for_scene(scene, T)
    ref = R.PoseModel.independent(T, volume_center(tuple(scene.hu.shape), scene.affine))
    for k in ("A", "B", "offsets", "x0", "center"):
        torch.testing.assert_close(getattr(ind, k), getattr(ref, k), atol=0, rtol=0)
    A, refs, d = scene.T_world_from_iso, scene.view_references(2), eps - eps[:, :1]
    joint = R.PoseModel.for_scene(scene, T, mode="joint", twists=eps)
    ref = R.PoseModel.tied_from_poses(T, A, refs, d)
    torch.testing.assert_close(joint.x0, ref.x0, atol=0, rtol=0)
    torch.testing.assert_close(joint.initial_poses(), T, atol=1e-9, rtol=0)  # the truth's twists tie the truth
    from_twists = R.PoseModel.for_scene(scene, T, mode="joint", twists=eps, eps_hat=eps)
    torch.testing.assert_close(from_twists.x0, eps[:, :1], atol=1e-12, rtol=0)
    rig = R.PoseModel.for_scene(scene, T, mode="joint", fixed=True)
    assert rig.tied and torch.equal(rig.offsets, torch.zeros_like(rig.offsets))
    with pytest.raises(ValueError, match="known twists"):
        R.PoseModel.for_scene(scene, T, mode="joint")
    with pytest.raises(ValueError, match="'independent' or 'joint'"):
        R.PoseModel.for_scene(scene, T, mode="tied")


def test_restart_options():
    p = R.build_parser()
    argv = ["--init-poses", "x.json", "--restarts", "2", "--set", "register.restarts.rot_deg=1.5",
            "--set", "restarts.trans_mm=7", "--set", "register.restarts.seed=4"]  # fmt: skip
    cfg = R.register_config_from_args(p.parse_args(argv))
    assert cfg.restarts == R.Restarts(count=2, rot_deg=1.5, trans_mm=7.0, seed=4)
    assert R.register_config_from_args(p.parse_args(["--init-poses", "x.json"])).restarts is None
    with pytest.raises(ValueError, match="restarts.rot_deg must be float"):
        R.register_config_from_args(p.parse_args(["--init-poses", "x.json", "--set", "restarts.rot_deg=3,1"]))
    with pytest.raises(ValueError, match="restarts.count must be"):
        R.register_preset("paper", {"restarts.count": -1})
    with pytest.raises(ValueError, match="--restarts must be a non-negative integer"):
        R.register_config_from_args(p.parse_args(["--init-poses", "x.json", "--restarts", "-1"]))
    with pytest.raises(ValueError, match="no perturbation"):
        R.register_preset("paper", {"restarts.count": 1, "restarts.rot_deg": 0, "restarts.trans_mm": 0})


def test_bone_fit_recovers_the_factor_by_least_squares():
    torch.manual_seed(0)
    rest, bone = torch.rand(3, 1, 16, 16), torch.rand(3, 1, 16, 16) ** 3
    k = torch.tensor([1.5, 0.7, 3.0])
    target = 2 * (rest + k.view(3, 1, 1, 1) * bone) + 5  # any gain and offset: NCC ignores them
    img, factor = R.bone_fit(target)(torch.cat([rest, bone], 1))
    torch.testing.assert_close(factor, k, atol=1e-4, rtol=0)
    torch.testing.assert_close(R.similarity_target(target, "ncc")(img), torch.ones(3), atol=1e-5, rtol=0)
    _, clamped = R.bone_fit(target, bounds=(0.8, 2.0))(torch.cat([rest, bone], 1))
    torch.testing.assert_close(clamped, torch.tensor([1.5, 0.8, 2.0]), atol=1e-4, rtol=0)
    # only the mask's pixels enter the fit: a band outside it cannot change the factor
    from mvreg.preprocess import border_mask

    mask = border_mask(16, 16, 0.15)
    junk = target.clone()
    junk[..., :2, :] = 1e3
    _, masked = R.bone_fit(junk, mask)(torch.cat([rest, bone], 1))
    torch.testing.assert_close(masked, k, atol=1e-4, rtol=0)
    # no bone in view, or an anti-correlated rest: the factor falls back to 1
    _, none = R.bone_fit(target)(torch.cat([rest, torch.zeros_like(bone)], 1))
    _, anti = R.bone_fit(-rest)(torch.cat([rest, bone], 1))
    assert none.eq(1).all() and anti.eq(1).all()
    # the gradient reaches both channels (the factor itself is held fixed)
    ch = torch.cat([rest, bone], 1).requires_grad_(True)
    R.similarity_target(target, "ncc")(R.bone_fit(target)(ch)[0]).sum().backward()
    assert ch.grad[:, 0].abs().sum() > 0 and ch.grad[:, 1].abs().sum() > 0


def test_fit_bone_removes_the_bias_of_a_wrong_bone_contrast():
    scene = _scene()
    gen = torch.Generator().manual_seed(1)
    eps = sample_twists(2, 2, PoseDistribution(), generator=gen, dtype=torch.float64)
    T = scene.poses(eps)
    from mvreg.scene import intensity_volume

    with torch.no_grad():  # X-rays of bone contrast 1.5, DRRs of 1
        scene.drr.set_volume(intensity_volume(scene.hu, "mu", 1.5), check=False)
        targets = scene.drr(T.reshape(-1, 4, 4).float()).reshape(2, 2, 1, 32, 32)
    vol = intensity_volume(scene.hu, "mu", 1.0)
    center = volume_center(tuple(scene.hu.shape), scene.affine)
    noise = torch.tensor([0.01, -0.01, 0.01, 3.0, -3.0, 4.0], dtype=torch.float64)
    pm = R.PoseModel.independent(T, center)
    T0 = pm.poses(noise.expand(2, 2, 6))
    pm = R.PoseModel.independent(T0, center)
    kw = {"local.iterations": 150, "local.optimizer.schedule": "step", "drr.intensity": "mu", "drr.bone_multiplier": 1.0}
    plain = R.register(vol, scene.affine, scene.detector, targets, pm, R.register_preset("paper", {**kw}))
    bone = R.registration_bone(scene)
    fit = R.register(
        vol, scene.affine, scene.detector, targets, pm, R.register_preset("paper", {**kw, "local.similarity.fit_bone": True}), bone=bone
    )
    torch.testing.assert_close(
        fit.bone_factor, torch.full((2, 2), 1.5, dtype=torch.float64), atol=0.05, rtol=0
    )
    e_plain = M.mtre_3d(T, plain.T_world_from_cam, scene.points)
    e_fit = M.mtre_3d(T, fit.T_world_from_cam, scene.points)
    assert e_fit.median() < 0.5 * e_plain.median(), (e_plain, e_fit)
    assert fit.group_json(0)["views"][0]["bone_factor"] == pytest.approx(float(fit.bone_factor[0, 0]))
    with pytest.raises(ValueError, match="bone voxels"):
        R.register(vol, scene.affine, scene.detector, targets, pm, R.register_preset("paper", {"local.similarity.fit_bone": True}))
    with pytest.raises(ValueError, match="no bone voxel"):
        R.register(
            vol, scene.affine, scene.detector, targets, pm, R.register_preset("paper", {"local.similarity.fit_bone": True}),
            bone=torch.zeros_like(bone),
        )  # fmt: skip
    with pytest.raises(ValueError, match="fit_bone_range"):
        R.register_preset("paper", {"local.similarity.fit_bone_range": (1.2, 2.0)})


def test_implausible_registrations_are_warnings_not_ok(problem):
    """A pose that moved the CT far from its start, or pushed it out of the field, is a "warning" with its
    reason even when its similarity rose; the clean recovery stays "ok"."""
    from mvreg.register.checks import field_fraction, warn_implausible

    scene, vol, _eps, T, targets, T0, center = problem
    shape, affine, det = tuple(scene.hu.shape), scene.affine, scene.detector
    f = field_fraction(T, shape, affine, det)  # the 360 mm phantom, magnified, overfills the 279 mm detector
    assert ((f > 0.1) & (f < 0.5)).all(), f
    far = T.clone()
    far[..., :3, 3] += 600.0 * T[..., :3, 0]  # 600 mm along the camera's columns: the CT leaves the detector
    assert (field_fraction(far, shape, affine, det) < 0.5 * f).all()
    status, reasons = [["ok", "failed"], ["ok", "ok"]], [["", "the DRR is empty"], ["", ""]]
    cfg = R.RegisterConfig().checks
    ends = torch.stack([far[0], T[1]])
    warn_implausible(status, reasons, T, ends, shape, affine, det, cfg)
    assert status == [["warning", "failed"], ["ok", "ok"]] and reasons[0][1] == "the DRR is empty"
    assert "moved the CT 600 mm" in reasons[0][0] and "left most of the field" in reasons[0][0]
    off = R.Checks(max_move_mm=0, min_field_fraction=0)
    status = [["ok", "ok"], ["ok", "ok"]]
    warn_implausible(status, [["", ""], ["", ""]], T, ends, shape, affine, det, off)
    assert status == [["ok", "ok"]] * 2
    with pytest.raises(ValueError, match="max_move_mm"):
        R.register_preset("paper", {"checks.max_move_mm": -1})
    # end to end: a bound below the ~12 mm the views move makes each a warning that names the move
    pm = R.PoseModel.independent(T0, center)
    res = R.register(vol, scene.affine, det, targets, pm, R.register_preset("paper", {"local.iterations": 20, "checks.max_move_mm": 2.0}))
    assert all(s == "warning" for row in res.status for s in row), res.status
    assert all("moved the CT" in r for row in res.reasons for r in row)
    assert res.group_json(0)["status"] == "warning"
