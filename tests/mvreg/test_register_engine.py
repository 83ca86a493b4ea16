"""The registration engines: the static-state iteration (``engine="static"``) and its CUDA graph
(``engine="graph"``) against the host loop, and batches of pairs against each pair registered alone."""

import json
import logging

import pytest
import torch

from mvreg import register as R
from mvreg.register import static_level as RG
from mvreg.sampling import volume_center
from tests.mvreg.test_register import _clean_problem, _simulate

NOISE = torch.tensor([0.02, -0.03, 0.02, 6.0, -5.0, 8.0], dtype=torch.float64)


@pytest.fixture(scope="module")
def pairs():
    """Three pairs of clean 32² targets at known poses, and starts ~2° / 10 mm away."""
    scene, vol, eps, T, targets = _clean_problem(3, 4)
    center = volume_center(tuple(scene.hu.shape), scene.affine)
    noise = NOISE * torch.tensor([1.0, -0.5, 0.8])[:, None, None]  # another start per pair
    T0 = R.PoseModel.independent(T, center).poses(noise.expand(3, 2, 6).contiguous())
    return scene, vol, eps, T, targets, T0, center


def _same(a, b, atol=1e-5):
    """Two results agree to float32 rounding: poses (mm), similarities, iterations, statuses, trajectories."""
    torch.testing.assert_close(a.T_world_from_cam, b.T_world_from_cam, rtol=1e-6, atol=atol)
    torch.testing.assert_close(a.similarity, b.similarity, rtol=0, atol=1e-6)
    torch.testing.assert_close(a.similarity_last, b.similarity_last, rtol=0, atol=1e-6)
    assert a.iterations == b.iterations and a.status == b.status


def _same_trajectory(a, b):
    for k in ("iteration", "scale", "pose_iteration"):
        assert torch.equal(a.trajectory[k], b.trajectory[k]), k
    for k in ("similarity", "lr_factor", "T_world_from_cam"):
        torch.testing.assert_close(a.trajectory[k], b.trajectory[k], rtol=1e-6, atol=1e-5)


def _tied(scene, eps, T0):
    """The joint (temporal, oracle twists) model of the starts ``T0 (G, 2, 4, 4)``."""
    refs = scene.view_references(2).cpu()
    return R.PoseModel.tied_from_poses(T0, scene.T_world_from_iso.cpu(), refs, eps - eps[:, :1])


CONFIGS = {
    "paper": {},
    "mncc-step-scales-best": {"local.similarity.measure": "mncc", "local.optimizer.schedule": "step",
                              "local.optimizer.step_size": 4, "local.levels": (2, 1), "local.return_best": True},
    # plateaus hit within the first iterations, so the scale stops early at a check (check_every 3)
    "plateau-stop": {"local.optimizer.schedule": "plateau", "local.optimizer.plateau_patience": 1,
                     "local.optimizer.max_plateaus": 1, "local.check_every": 3,
                     "local.optimizer.plateau_threshold": 0.5},
    "gc-bone-trajectory": {"local.similarity.measure": "gc", "local.similarity.fit_bone": True,
                           "local.trajectory_every": 4, "local.similarity.border": 0.1},
    "joint": {"mode": "joint", "local.optimizer.schedule": "step", "local.optimizer.step_size": 3},
    # Adam carried over the scales, the first scale stopped early (the carried step count is the executed one)
    "carried-moments": {"local.levels": (2, 1), "local.optimizer.carry_moments": True,
                        "local.optimizer.schedule": "plateau", "local.optimizer.plateau_patience": 1,
                        "local.optimizer.max_plateaus": 1, "local.check_every": 2,
                        "local.optimizer.plateau_threshold": 0.5},
}  # fmt: skip


@pytest.mark.parametrize("name", list(CONFIGS))
def test_static_iteration_equals_the_host_loop(pairs, name):
    scene, vol, eps, T, targets, T0, center = pairs
    kw = CONFIGS[name]
    out = {}
    for engine in ("loop", "static"):
        cfg = R.register_preset("paper", {"local.iterations": 8, "local.engine": engine, **kw})
        model = _tied(scene, eps[:2], T0[:2]) if kw.get("mode") == "joint" else R.PoseModel.independent(T0[:2], center)
        out[engine] = R.register(vol, scene.affine, scene.detector, targets[:2], model, cfg, bone=scene.hu > 350)
    loop, static = out["loop"], out["static"]
    assert loop.engine == "loop" and static.engine == "static"
    assert loop.engine_timing is None and static.engine_timing["iterations_launched"] == 8
    if name == "plateau-stop":
        assert max(loop.iterations) < 8 and len(static.trajectory["iteration"]) == len(loop.trajectory["iteration"])
    _same(loop, static)
    _same_trajectory(loop, static)
    if kw.get("local.similarity.fit_bone"):
        torch.testing.assert_close(loop.bone_factor, static.bone_factor, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("name", list(CONFIGS))
def test_the_static_iteration_never_reads_a_value_back(pairs, monkeypatch, name):
    """What CUDA graph capture forbids, caught on the CPU: inside the step no tensor value reaches Python
    (``bool``, ``float``, ``int``, ``item``, ``tolist``, ``nonzero``, ``cpu``, ``numpy``)."""
    scene, vol, eps, T, targets, T0, center = pairs
    kw = CONFIGS[name]
    step = RG.StaticLevel.step
    inside = []

    def guarded(self):
        inside.append(True)
        try:
            step(self)
        finally:
            inside.pop()

    def forbid(method):
        original = getattr(torch.Tensor, method)

        def check(self, *a, **k):
            if inside:
                raise AssertionError(f"the static step reads a tensor value back (Tensor.{method})")
            return original(self, *a, **k)

        monkeypatch.setattr(torch.Tensor, method, check)

    for method in ("__bool__", "__float__", "__int__", "item", "tolist", "nonzero", "cpu", "numpy"):
        forbid(method)
    monkeypatch.setattr(RG.StaticLevel, "step", guarded)
    cfg = R.register_preset("paper", {"local.iterations": 2, "local.engine": "static", **kw})
    model = _tied(scene, eps[:1], T0[:1]) if kw.get("mode") == "joint" else R.PoseModel.independent(T0[:1], center)
    res = R.register(vol, scene.affine, scene.detector, targets[:1], model, cfg, bone=scene.hu > 350)
    assert res.engine == "static"


def test_a_diverging_group_goes_back_to_its_best_iterate_in_both_engines(pairs):
    """A rotation learning rate of 1e300 rad makes the poses NaN (sin ∞); the check every 4
    iterations takes each group back to its best iterate and stops it: in the step as in the loop."""
    scene, vol, eps, T, targets, T0, center = pairs
    out = {}
    for engine in ("loop", "static"):
        cfg = R.register_preset("paper", {"local.iterations": 12, "local.optimizer.lr_rot": 1e300, "local.check_every": 4, "local.engine": engine})
        out[engine] = R.register(vol, scene.affine, scene.detector, targets[:2], R.PoseModel.independent(T0[:2], center), cfg)
    loop = out["loop"]
    assert torch.isfinite(loop.T_world_from_cam).all() and loop.iterations == [4, 4]
    # the first iterate was the best (the NaN poses render nothing): it is the one returned
    assert (loop.trajectory["similarity"][1:] == 0).all()
    torch.testing.assert_close(loop.T_world_from_cam, loop.T_initial)
    assert len(out["static"].trajectory["iteration"]) == 4
    _same(loop, out["static"])


@pytest.mark.parametrize("engine", ["loop", "static"])
def test_a_batch_of_pairs_equals_each_pair_alone(pairs, engine):
    scene, vol, eps, T, targets, T0, center = pairs
    cfg = R.register_preset("paper", {"local.iterations": 10, "local.similarity.measure": "mncc", "local.optimizer.schedule": "step", "local.optimizer.step_size": 3, "local.engine": engine})
    batch = R.register(vol, scene.affine, scene.detector, targets, R.PoseModel.independent(T0, center), cfg)
    for g in range(3):
        alone = R.register(vol, scene.affine, scene.detector, targets[g : g + 1], R.PoseModel.independent(T0[g : g + 1], center), cfg)
        torch.testing.assert_close(batch.T_world_from_cam[g : g + 1], alone.T_world_from_cam, rtol=1e-6, atol=1e-5)
        torch.testing.assert_close(batch.similarity[g : g + 1], alone.similarity, rtol=0, atol=1e-6)
        assert batch.status[g] == alone.status[0] and batch.iterations[g] == alone.iterations[0]


def test_a_batch_with_restarts_equals_each_pair_alone(pairs):
    """Restarts draw the same perturbations for every group, so a batched pair restarts as it would alone."""
    scene, vol, eps, T, targets, T0, center = pairs
    cfg = R.register_preset("paper", {"local.iterations": 6, "restarts.count": 2, "restarts.rot_deg": 2.0, "restarts.trans_mm": 8.0, "local.engine": "static"})
    models = [R.PoseModel.independent(T0[g : g + 1], center) for g in range(2)]
    batch = R.register(vol, scene.affine, scene.detector, targets[:2], R.PoseModel.batch(models), cfg)
    for g in range(2):
        alone = R.register(vol, scene.affine, scene.detector, targets[g : g + 1], models[g], cfg)
        torch.testing.assert_close(batch.T_world_from_cam[g : g + 1], alone.T_world_from_cam, rtol=1e-6, atol=1e-5)
        assert torch.equal(batch.restarts["chosen"][g : g + 1], alone.restarts["chosen"])
        torch.testing.assert_close(batch.restarts["similarity"][:, g : g + 1], alone.restarts["similarity"], atol=1e-6, rtol=0)


def test_a_zero_step_is_the_identity():
    """Groups that stopped (early stopping, or a batch's finished pairs) take zero steps: they must stay put."""
    from mvreg.register.optim import exp_step

    E = exp_step(torch.zeros(3, 6, dtype=torch.float64))
    assert torch.equal(E, torch.eye(4, dtype=torch.float64).expand(3, 4, 4))
    tiny = exp_step(torch.tensor([1e-9, 0, 0, 1.0, 2.0, 3.0], dtype=torch.float64))
    assert torch.isfinite(tiny).all() and torch.allclose(tiny[:3, 3], torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64))


def test_pose_model_batch(pairs):
    scene, vol, eps, T, targets, T0, center = pairs
    one = [R.PoseModel.independent(T0[g : g + 1], center) for g in range(3)]
    both = R.PoseModel.batch(one)
    assert both.shape == (3, 2) and torch.equal(both.initial_poses(), R.PoseModel.independent(T0, center).initial_poses())
    tied = R.PoseModel.batch([_tied(scene, eps[g : g + 1], T0[g : g + 1]) for g in range(3)])
    assert torch.allclose(tied.initial_poses(), _tied(scene, eps, T0).initial_poses())
    with pytest.raises(ValueError, match="differ in views, parameters or kind"):
        R.PoseModel.batch([one[0], tied])
    with pytest.raises(ValueError, match="at least one"):
        R.PoseModel.batch([])


def test_engine_choice_and_a_failed_capture_falls_back(pairs, monkeypatch, caplog):
    scene, vol, eps, T, targets, T0, center = pairs
    with pytest.raises(ValueError, match="engine must be one of"):
        R.register_preset("paper", {"local.engine": "fast"})
    with pytest.raises(ValueError, match="needs a CUDA device"):
        RG.resolve_engine("graph", torch.device("cpu"))
    assert RG.resolve_engine("auto", torch.device("cpu")) == "loop"
    assert RG.resolve_engine("auto", torch.device("cuda", 0)) == "graph"
    p = R.build_parser()
    args = p.parse_args(["--init-poses", "x.json", "--engine", "static"])
    assert R.register_config_from_args(args).local.engine == "static"
    # a capture that fails (here on purpose) falls back to the eager step, says why, and changes no result
    monkeypatch.setattr(R.local, "resolve_engine", lambda engine, device: "graph")
    monkeypatch.setattr(RG.StaticLevel, "_capture", lambda self: (None, "RuntimeError: no capture here"))
    model = R.PoseModel.independent(T0[:1], center)
    cfg = R.register_preset("paper", {"local.iterations": 5, "local.engine": "graph"})
    with caplog.at_level(logging.WARNING, logger="mvreg.register"):
        res = R.register(vol, scene.affine, scene.detector, targets[:1], model, cfg)
    assert res.engine == "static (CUDA graph capture failed: RuntimeError: no capture here)"
    assert "CUDA graph capture failed (RuntimeError: no capture here)" in caplog.text
    ref = R.register(vol, scene.affine, scene.detector, targets[:1], model, R.register_preset("paper", {"local.iterations": 5, "local.engine": "loop"}))
    _same(ref, res)


def test_cli_registers_a_folder_of_pairs_as_each_alone(tmp_path):
    """``--pairs``: a folder of pair folders registered in one batch, each pair's result the one it gets alone."""
    root = tmp_path / "pairs"
    for k, seed in enumerate((2, 3)):
        _simulate(root / f"p{k}", 32, 32, seed=seed)
    common = ["--phantom-shape", "32", "--iterations", "6", "--device", "cpu", "--engine", "static",
              "--intensity", "mu", "--bone-multiplier", "1", "--progress", "off"]  # fmt: skip
    out = tmp_path / "batch.json"
    rc = R.main(["--pairs", str(root), "--out", str(out)] + common)
    doc = json.loads(out.read_text())
    assert rc == {"ok": 0, "failed": 1, "warning": 3}[doc["status"]] and len(doc["pairs"]) == 2
    assert doc["format"] == "mvreg-registration-v1-batch" and doc["engine"] == "static"
    for k in range(2):
        pair = root / f"p{k}"
        alone = tmp_path / f"alone{k}.json"
        R.main(["--images", str(pair / "view0.npy"), str(pair / "view1.npy"), "--detector", str(pair / "detector.json"),
                "--init-poses", str(pair / "init.json"), "--true-poses", str(pair / "truth.json"), "--out", str(alone)]
               + common)  # fmt: skip
        a, b = json.loads(alone.read_text()), doc["pairs"][k]
        assert b["pair"] == str(pair) and b["images"] == a["images"] == ["view0.npy", "view1.npy"]
        for va, vb in zip(a["views"], b["views"]):
            torch.testing.assert_close(torch.tensor(vb["T_world_from_cam"]), torch.tensor(va["T_world_from_cam"]),
                                       rtol=1e-6, atol=1e-5)  # fmt: skip
            assert abs(va["errors"]["mtre_3d_mm"] - vb["errors"]["mtre_3d_mm"]) < 1e-4
    # bad input: one clear line each
    assert R.main(["--pairs", str(tmp_path / "none"), "--out", str(out)] + common) == 2
    (tmp_path / "empty").mkdir()
    assert R.main(["--pairs", str(tmp_path / "empty"), "--out", str(out)] + common) == 2
    assert R.main(["--pairs", str(root), "--images", "a.npy", "--out", str(out)] + common) == 2


def test_cli_pairs_from_a_checkpoint(tmp_path, tiny_models):
    """With a regressor the pair folders need no init.json; the errors come from each truth.json."""
    root = tmp_path / "pairs"
    for k, seed in enumerate((4, 5)):
        _simulate(root / f"p{k}", 32, 32, seed=seed)
        (root / f"p{k}" / "init.json").unlink()
    common = ["--checkpoint", str(tiny_models["cross"]), "--iterations", "3", "--device", "cpu", "--progress", "off"]
    out = tmp_path / "batch.json"
    assert R.main(["--pairs", str(root / "p0"), str(root / "p1"), "--out", str(out)] + common) in (0, 1, 3)
    doc = json.loads(out.read_text())
    for k, b in enumerate(doc["pairs"]):
        pair = root / f"p{k}"
        alone = tmp_path / f"alone{k}.json"
        R.main(["--images", str(pair / "view0.npy"), str(pair / "view1.npy"), "--true-poses", str(pair / "truth.json"),
                "--out", str(alone)] + common)  # fmt: skip
        a = json.loads(alone.read_text())
        assert b["initialisation"].startswith("regressor") and "errors" in b["views"][0]
        for va, vb in zip(a["views"], b["views"]):
            assert va["twist_regressor"] == vb["twist_regressor"]
            assert abs(va["errors"]["mtre_3d_mm"] - vb["errors"]["mtre_3d_mm"]) < 1e-4


def test_evaluate_batches_give_each_pair_its_own_result(tmp_path):
    """mvreg.evaluate's simulated pairs registered 3 at a time or one at a time: the same numbers per view."""
    from mvreg import evaluate as E

    docs = []
    for batch in (3, 1):
        out = tmp_path / f"ev{batch}"
        argv = ["--init-noise", "1,5", "--pairs", "3", "--size", "24", "--phantom-shape", "24", "--iterations", "6",
                "--restarts", "1", "--engine", "static", "--batch-pairs", str(batch), "--device", "cpu",
                "--progress", "off", "--out", str(out)]  # fmt: skip
        assert E.main(argv) == 0
        docs.append(json.loads((out / "results.json").read_text()))
    fine = [[r for r in d["views"] if r["stage"] == "fine"] for d in docs]
    assert len(fine[0]) == len(fine[1]) == 6
    for a, b in zip(*fine):
        assert (a["pair"], a["view"], a["status"]) == (b["pair"], b["view"], b["status"])
        for k in ("mtre_3d_mm", "similarity", "similarity_initial"):
            assert a[k] == pytest.approx(b[k], rel=1e-5, abs=1e-5), k


# ----------------------------------------------------------------------------------------------------------
# CUDA: the captured graph against the eager step (skipped without a GPU)
# ----------------------------------------------------------------------------------------------------------


def _cuda_pairs(pairs):
    scene, vol, eps, T, targets, T0, center = pairs
    return vol.cuda(), scene.affine, scene.detector, targets.cuda(), T0, center


@pytest.mark.cuda
@pytest.mark.warp_cpu  # the pairs fixture renders its targets on the CPU kernels
@pytest.mark.parametrize("name", ["paper", "mncc-step-scales-best", "plateau-stop", "gc-bone-trajectory", "joint"])
def test_cuda_graph_equals_the_eager_step_and_the_loop(pairs, name):
    scene, _, eps, _, _, _, _ = pairs
    vol, affine, det, targets, T0, center = _cuda_pairs(pairs)
    kw = CONFIGS[name]
    out = {}
    for engine in ("loop", "static", "graph"):
        cfg = R.register_preset("paper", {"local.iterations": 12, "local.engine": engine, **kw})
        model = _tied(scene, eps, T0) if kw.get("mode") == "joint" else R.PoseModel.independent(T0, center)
        out[engine] = R.register(vol, affine, det, targets, model, cfg, bone=(scene.hu > 350).cuda())
    assert out["graph"].engine == "graph", out["graph"].engine  # the capture succeeded
    assert out["graph"].engine_timing["device_s"] > 0
    _same(out["static"], out["graph"])
    _same_trajectory(out["static"], out["graph"])
    _same(out["loop"], out["graph"], atol=1e-4)


@pytest.mark.cuda
@pytest.mark.warp_cpu  # the pairs fixture renders its targets on the CPU kernels
def test_cuda_graph_replays_with_new_poses_and_registers_new_targets(pairs):
    """One captured iteration replayed from other starts gives the eager iterations from those starts; and
    successive registrations of other targets each give their eager result."""
    from mvreg.register.optim import LocalSteps
    from mvreg.register.similarity import similarity_target
    import warp_drr

    vol, affine, det, targets, T0, center = _cuda_pairs(pairs)
    G, N = T0.shape[:2]
    cfg = R.register_preset("paper", {"local.iterations": 6, "local.optimizer.schedule": "step",
                                      "local.optimizer.step_size": 2}).local  # fmt: skip
    drr = warp_drr.DRR(vol, affine, det, check=False)
    sim_fn = similarity_target(targets.reshape(G * N, 1, *targets.shape[-2:]), "ncc")

    def similarity(T):
        return sim_fn(drr(T.reshape(G * N, 4, 4))).view(G, N)

    lr = torch.tensor([cfg.optimizer.lr_rot] * 3 + [cfg.optimizer.lr_trans] * 3, dtype=torch.float64, device="cuda")

    def level(start):
        steps = LocalSteps(start, center, torch.device("cuda"))
        on = torch.ones(G, dtype=torch.bool, device="cuda")
        return RG.StaticLevel(steps, similarity, cfg, lr, 6, G, N, on, torch.zeros(G, dtype=torch.long, device="cuda"))

    starts = [T0, R.PoseModel.independent(T0, center).poses((0.5 * NOISE).expand(G, N, 6).contiguous())]
    prog = level(starts[0])
    graph, why = prog._capture()
    assert graph is not None, why
    for start in starts:
        prog.state0.copy_(start.cuda())
        prog.reset()
        for _ in range(6):
            graph.replay()
        eager = level(start)
        # the eager step must not synchronise with the host (else it could not be captured)
        torch.cuda.synchronize()
        torch.cuda.set_sync_debug_mode("error")
        try:
            for _ in range(6):
                eager.step()
        finally:
            torch.cuda.set_sync_debug_mode("default")
        torch.testing.assert_close(prog.state, eager.state, rtol=1e-6, atol=1e-5)
        torch.testing.assert_close(prog.sim_log, eager.sim_log, rtol=0, atol=1e-6)
        torch.testing.assert_close(prog.best_state, eager.best_state, rtol=1e-6, atol=1e-5)
    for k in range(2):
        tg = targets.roll(k, 0)  # other targets for the same starts
        ref = R.register(vol, affine, det, tg, R.PoseModel.independent(T0, center), R.register_preset("paper", {"local.iterations": 8, "local.engine": "static"}))
        res = R.register(vol, affine, det, tg, R.PoseModel.independent(T0, center), R.register_preset("paper", {"local.iterations": 8, "local.engine": "graph"}))
        assert res.engine == "graph"
        _same(ref, res)


@pytest.mark.cuda
@pytest.mark.warp_cpu  # the pairs fixture renders its targets on the CPU kernels
def test_cuda_graph_batch_equals_each_pair_alone(pairs):
    vol, affine, det, targets, T0, center = _cuda_pairs(pairs)
    cfg = R.register_preset("paper", {"local.iterations": 10, "local.similarity.measure": "mncc", "local.optimizer.schedule": "step", "local.optimizer.step_size": 3, "restarts.count": 1, "local.engine": "graph"})
    batch = R.register(vol, affine, det, targets, R.PoseModel.independent(T0, center), cfg)
    assert batch.engine == "graph"
    for g in range(3):
        alone = R.register(vol, affine, det, targets[g : g + 1], R.PoseModel.independent(T0[g : g + 1], center), cfg)
        torch.testing.assert_close(batch.T_world_from_cam[g : g + 1], alone.T_world_from_cam, rtol=1e-6, atol=1e-4)
        assert batch.status[g] == alone.status[0]
