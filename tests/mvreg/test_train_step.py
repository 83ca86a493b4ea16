"""The training step as device work (``TrainStep``): the same numbers as the plain ``training_step``, the log
read back in one transfer, the step modes, optimizer state across modes; on CUDA, graph replay against eager."""

import copy
import math

import pytest
import torch

from mvreg import training_config as C
from mvreg.losses import LossWeights
from mvreg.model import PoseRegressor
from mvreg.scene import build_scene_from_config
from mvreg.train import lr_factor, step_seed, training_step
from mvreg.train.step import TrainStep, make_optimizer, resolve_step_mode, set_capturable


def _cfg(device="cpu", views=2, single_view=False, noise=0.05):
    cfg = C.preset("cpu")
    cfg.train.device = device
    cfg.train.batch_size = 2
    cfg.sampling.views = views
    cfg.detector.size = 32
    cfg.data.phantom_shape = (32, 32, 32)
    cfg.data.noise_max = noise
    cfg.model.hidden = 16
    cfg.loss.single_view = single_view
    return cfg.validate()


def _setup(cfg, device, *, capturable=False):
    scene = build_scene_from_config(cfg, torch.device(device))
    dist = cfg.sampling.distribution()
    torch.manual_seed(0)
    model = PoseRegressor(hidden=cfg.model.hidden, out_scale=dist.std(), out_bias=dist.mean()).to(device)
    opt = make_optimizer(model.parameters(), cfg, capturable=capturable)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, 10, 2, 0.1))
    weights = LossWeights(cfg.loss.beta_local, cfg.loss.beta_cross, cfg.loss.gamma, cfg.loss.single_view)
    return scene, dist, model, opt, sched, weights


@pytest.mark.parametrize(
    "views,single_view,noise", [(2, False, 0.05), (3, False, 0.0), (1, True, 0.05)], ids=["pairs", "triples", "single"]
)
def test_eager_step_equals_training_step(views, single_view, noise):
    """Same seeds, same draws, same arithmetic: losses, gradient norms, multipliers and weights agree exactly."""
    cfg = _cfg(views=views, single_view=single_view, noise=noise)
    scene_a, dist, model_a, opt_a, sched_a, weights = _setup(cfg, "cpu")
    scene_b, _, model_b, opt_b, sched_b, _ = _setup(cfg, "cpu")
    gen = torch.Generator()
    new = TrainStep(model_b, scene_b, opt_b, sched_b, cfg, dist, weights, mode="eager")
    for step in range(2):
        seed = step_seed(7, 0, step)
        out, grad_norm, mult_a = training_step(
            model_a, scene_a, opt_a, sched_a, cfg, dist, weights, seed=seed, gen=gen, dev_gen=gen
        )
        mult_b = new(seed)
        log = new.read_log()
        assert mult_b == mult_a
        total = float(out.total.detach())
        assert log["loss"] == total and log["loss_mean"] == total
        assert log["grad_norm"] == float(grad_norm) and log["nonfinite"] == 0
        assert set(log) == {"loss", "grad_norm", "loss_mean", "nonfinite", *out.parts}
        for k, v in out.parts.items():
            assert log[k] == float(v), k
        assert sched_b.get_last_lr() == sched_a.get_last_lr()
    for (name, pa), pb in zip(model_a.named_parameters(), model_b.parameters()):
        assert torch.equal(pa, pb), name
    # the step changed the weights (the comparison is not between two untouched models)
    torch.manual_seed(0)
    init = PoseRegressor(hidden=cfg.model.hidden).state_dict()
    assert not torch.equal(init["head.0.weight"], model_b.state_dict()["head.0.weight"])


def test_read_log_sums_between_reads_and_counts_nonfinite_losses():
    cfg = _cfg()
    scene, dist, model, opt, sched, weights = _setup(cfg, "cpu")
    step = TrainStep(model, scene, opt, sched, cfg, dist, weights)
    with pytest.raises(RuntimeError, match="before the first step"):
        step.read_log()
    # the per-step losses of a reference run with the same seeds
    scene_r, _, model_r, opt_r, sched_r, _ = _setup(cfg, "cpu")
    gen = torch.Generator()
    losses = []
    for s in range(3):
        out, _, _ = training_step(model_r, scene_r, opt_r, sched_r, cfg, dist, weights, seed=s, gen=gen, dev_gen=gen)
        losses.append(float(out.total.detach()))
        step(s)
    log = step.read_log()
    assert log["loss"] == losses[-1]
    assert log["loss_mean"] == pytest.approx(sum(losses) / 3, rel=1e-12)
    step(3)
    log = step.read_log()  # the sums restart at each read: one step since the last
    assert log["loss_mean"] == log["loss"]
    # a diverged network: every step's loss is NaN, and the log says how many
    with torch.no_grad():
        model.head[0].weight.fill_(float("nan"))
    step(4)
    step(5)
    log = step.read_log()
    assert log["nonfinite"] == 2 and math.isnan(log["loss"])
    assert step.read_log()["nonfinite"] == 0  # counted once


def test_step_modes_resolve_and_reject_bad_input():
    cpu, cuda = torch.device("cpu"), torch.device("cuda", 0)
    assert resolve_step_mode("auto", cpu) == ("eager", None)
    assert resolve_step_mode("eager", cpu) == ("eager", None)
    with pytest.raises(ValueError, match="needs a CUDA device"):
        resolve_step_mode("graph", cpu)
    assert resolve_step_mode("auto", cuda) == ("graph", None)
    assert resolve_step_mode("graph", cuda) == ("graph", None)
    assert resolve_step_mode("eager", cuda) == ("eager", None)
    assert resolve_step_mode("auto", cuda, distributed=True) == ("eager", None)
    mode, note = resolve_step_mode("graph", cuda, distributed=True)
    assert mode == "eager" and "processes" in note
    with pytest.raises(ValueError, match="step mode must be one of"):
        resolve_step_mode("fast", cpu)
    cfg = _cfg()
    scene, dist, model, opt, sched, weights = _setup(cfg, "cpu")
    with pytest.raises(ValueError, match="graph mode needs a CUDA device"):
        TrainStep(model, scene, opt, sched, cfg, dist, weights, mode="graph")
    with pytest.raises(ValueError, match="resolve 'auto' first"):
        TrainStep(model, scene, opt, sched, cfg, dist, weights, mode="auto")
    with pytest.raises(C.ConfigError, match="train.step_mode must be one of"):
        cfg.train.step_mode = "fast"
        cfg.validate()
    cfg.train.step_mode, cfg.train.device = "graph", "cpu"
    with pytest.raises(C.ConfigError, match="needs a CUDA device"):
        cfg.validate()


def test_optimizer_state_crosses_step_modes():
    """A checkpoint of a capturable (graph-mode) Adam resumes eagerly with the same updates, and back."""
    params = [torch.nn.Parameter(torch.randn(5, generator=torch.Generator().manual_seed(1)))]
    cfg = _cfg()
    a = make_optimizer(params, cfg)
    params[0].grad = torch.ones(5)
    a.step()
    saved = copy.deepcopy(a.state_dict())  # as a checkpoint holds it (state_dict() shares a's tensors)
    saved["param_groups"][0]["capturable"] = True  # as a graph-mode run writes it
    twin = [torch.nn.Parameter(params[0].detach().clone())]
    b = make_optimizer(twin, cfg)
    b.load_state_dict(saved)
    set_capturable(b, False)
    assert b.param_groups[0]["capturable"] is False and b.state[twin[0]]["step"].device.type == "cpu"
    params[0].grad = twin[0].grad = torch.full((5,), 0.5)
    a.step()
    b.step()
    assert torch.equal(params[0], twin[0])
    set_capturable(b, True)  # on the parameters' device (here the CPU: only the flag is observable)
    assert b.param_groups[0]["capturable"] is True


# ---------------------------------------------------------------------------------------------------------
# CUDA: graph replay against eager steps
# ---------------------------------------------------------------------------------------------------------


@pytest.mark.cuda
def test_capturable_adam_with_a_tensor_rate_steps_alike_eager_and_captured():
    """What TrainStep relies on: a capturable Adam given its learning rate as a device tensor takes the same
    steps, to the bit, eager and replayed from a captured graph, for rates that change between steps."""
    gen = torch.Generator(device="cuda").manual_seed(0)
    shapes = [(64, 1, 7, 7), (512,), (16, 512), (6, 16)]
    start = [torch.randn(s, device="cuda", generator=gen) for s in shapes]
    grads = [[torch.randn(s, device="cuda", generator=gen) * 10.0**-k for s in shapes] for k in range(5)]
    rates = [1e-3, 7.3e-4, 3.1e-4, 9.9e-5, 1e-5]
    result = {}
    for kind in ("eager", "captured"):
        params = [p.clone().requires_grad_() for p in start]
        opt = torch.optim.Adam(params, lr=rates[0], weight_decay=1e-4, capturable=True)
        rate = torch.zeros((), device="cuda")
        opt.param_groups[0]["lr"] = rate
        for p in params:
            p.grad = torch.zeros_like(p)
        graph = None
        for k, (gs, r) in enumerate(zip(grads, rates)):
            for p, g in zip(params, gs):
                p.grad.copy_(g)
            rate.fill_(r)
            if kind == "eager" or k == 0:  # the first step makes Adam's state, eagerly in both
                opt.step()
                continue
            if graph is None:
                graph = torch.cuda.CUDAGraph()
                with torch.cuda.graph(graph):
                    opt.step()
            graph.replay()
        result[kind] = [p.detach().clone() for p in params]
    for a, b in zip(result["eager"], result["captured"]):
        assert torch.equal(a, b), float((a - b).abs().max())


@pytest.mark.cuda
@pytest.mark.parametrize("single_view", [False, True], ids=["cross", "single"])
def test_graph_steps_equal_eager_steps_on_cuda(single_view, monkeypatch):
    """Three warm-up steps, the capture and three replays give the eager run's losses and weights.

    Both runs' Adam is capturable and reads its learning rate from a device tensor in every step (TrainStep's
    rule): given the rate as a number, foreach Adam rounds its step sizes otherwise (it multiplies by the
    reciprocal instead of dividing), and eager steps would then not run the replayed arithmetic.

    cuDNN's deterministic algorithms on: its default ones may accumulate weight gradients with atomics, and on
    ResNet18 with 2-4 images per batch the run-to-run differences that leaves grow over seven steps, so a
    graph-vs-eager comparison would not say which is wrong. Two eager runs come first to show they agree."""
    monkeypatch.setattr(torch.backends.cudnn, "benchmark", False)  # one convolution algorithm for every run
    monkeypatch.setattr(torch.backends.cudnn, "deterministic", True)
    cfg = _cfg("cuda", views=1 if single_view else 2, single_view=single_view)
    runs = {}
    for name, mode in (("eager", "eager"), ("eager again", "eager"), ("graph", "graph")):
        scene, dist, model, opt, sched, weights = _setup(cfg, "cuda", capturable=True)
        lines = []
        step = TrainStep(model, scene, opt, sched, cfg, dist, weights, mode=mode, say=lines.append)
        logs = []
        for s in range(7):
            step(step_seed(3, 0, s))
            logs.append(step.read_log())
        if mode == "graph":
            assert step.captured and step.fallback is None, lines
        runs[name] = (logs, [p.detach().clone() for p in model.parameters()], sched.get_last_lr())
    le, pe, lre = runs["eager"]
    for name in ("eager again", "graph"):
        lg, pg, lrg = runs[name]
        assert lre == lrg
        for i, (a, b) in enumerate(zip(le, lg)):
            assert b["nonfinite"] == 0
            for k in a:
                assert b[k] == pytest.approx(a[k], rel=1e-4, abs=1e-6), (name, i, k)
        for a, b in zip(pe, pg):
            torch.testing.assert_close(b, a, rtol=1e-4, atol=1e-5, msg=lambda m: f"{name}: {m}")


@pytest.mark.cuda
def test_graph_mode_trains_checkpoints_and_resumes_on_cuda(tmp_path, monkeypatch):
    """mvreg.train in graph mode (the CUDA default), with validation and a checkpoint mid-run: a graph run
    stopped and resumed ends exactly where the run without a break ends (the capture comes again after
    resuming); an eager checkpoint resumes in graph mode.

    cuDNN's deterministic algorithms on, as in the test above (mvreg.train turns its benchmark on: the
    algorithms it picks are cached for the process, so every run here uses the same ones).

    The eager-then-graph run is not compared with the graph run: its eager steps run Adam's non-capturable
    arithmetic, which rounds the step sizes otherwise, and such last-bit differences grow over these 10
    steps past any useful tolerance (on an H200, before the graph's warm-up steps used the replays'
    arithmetic: val mTRE 140.6 mm against 152.4 mm; on the CPU, a last-bit change of Adam's step sizes
    alone reaches 6e-2 of the gradient norm within 7 steps)."""
    from mvreg.train import build_parser, config_from_args, train

    monkeypatch.setattr(torch.backends.cudnn, "deterministic", True)
    monkeypatch.setattr(torch.backends.cudnn, "benchmark", torch.backends.cudnn.benchmark)  # restored after
    base = [
        "--device", "cuda", "--batch-size", "2", "--views", "2", "--image-size", "32", "--val-samples", "4",
        "--steps-per-epoch", "4", "--log-every", "2", "--set", "data.phantom_shape=32,32,32",
        "--set", "model.hidden=32", "--set", "optim.warmup_steps=1",
    ]  # fmt: skip

    def cfg(out, *extra):
        return config_from_args(build_parser().parse_args([*base, "--out", str(out), "--steps", "10", *extra]))

    full = train(cfg(tmp_path / "graph"))
    # 3 eager warm-up steps, the capture at the 4th, replays after it: "graph" means the capture succeeded
    assert full["step_mode"] == "graph" and full["step"] == 10
    assert all(math.isfinite(v) for v in full["val"].values())
    part = train(cfg(tmp_path / "resumed"), stop_after=3)
    assert part["step_mode"] == "graph" and part["step"] == 3
    rest = train(cfg(tmp_path / "resumed"), resume="auto")
    assert rest["step_mode"] == "graph" and rest["step"] == 10  # 7 steps: warm-up, capture, replays
    assert rest["val"] == full["val"]
    part = train(cfg(tmp_path / "mixed", "--set", "train.step_mode=eager"), stop_after=3)
    assert part["step_mode"] == "eager" and part["step"] == 3
    rest = train(cfg(tmp_path / "mixed"), resume="auto", overrides={"train": {"step_mode": "auto"}})
    assert rest["step_mode"] == "graph" and rest["step"] == 10
    assert all(math.isfinite(v) for v in rest["val"].values())
