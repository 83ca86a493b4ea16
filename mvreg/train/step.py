"""One training step and its schedule: the learning-rate factor and the per-step seeds.

:class:`TrainStep` is the step the trainer runs: sampling on the host side of the step (generator seeding and
device-side random draws into fixed buffers), everything else — contrast volume, target renders, noise,
network, both losses, backward through the renderer, clipping and Adam — as device work with no host
synchronisation, run op by op (``"eager"``) or captured once as a CUDA graph and replayed (``"graph"``). Loss
values stay on the device until :meth:`TrainStep.read_log`. :func:`training_step` is the plain one-call form
(eager, no fixed buffers) that :class:`TrainStep` reproduces.
"""

from __future__ import annotations

import math
import time
import warnings

import torch

from .. import training_config as C
from ..losses import LossWeights, multiview_loss
from ..sampling import sample_twists, twists_from_normal

#: ``--step-mode`` values (see :class:`TrainStep`).
STEP_MODES = C.STEP_MODES


def lr_factor(step: int, total: int, warmup: int, final_ratio: float) -> float:
    """Learning-rate multiplier at 0-based ``step``: linear warm-up over ``warmup`` steps to 1, then cosine
    decay to ``final_ratio`` at the last step (``total − 1``)."""
    if warmup > 0 and step < warmup:
        return (step + 1) / warmup
    span = max(total - warmup - 1, 1)
    progress = min(max(step - warmup, 0) / span, 1.0)
    return final_ratio + (1 - final_ratio) * 0.5 * (1 + math.cos(math.pi * progress))


def step_seed(seed: int, rank: int, step: int) -> int:
    """A 63-bit seed for (run seed, process rank, step) — a splitmix64 hash.

    Seeding every step's sampling from its index (instead of carrying a generator) makes ``--resume`` exact by
    construction and lets every process stop and checkpoint without exchanging random states.
    """
    mask = (1 << 64) - 1
    x = (seed * 0x9E3779B97F4A7C15 + rank * 0xBF58476D1CE4E5B9 + step * 0x94D049BB133111EB + 1) & mask
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & mask
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & mask
    return (x ^ (x >> 31)) >> 1


def _noisy(images: torch.Tensor, noise_max: float, generator: torch.Generator) -> torch.Tensor:
    """Add Gaussian noise of std ``U(0, noise_max) × image std`` per image (``(M, 1, H, W)``)."""
    if noise_max <= 0:
        return images
    M = images.shape[0]
    level = torch.rand(M, 1, 1, 1, generator=generator, device=images.device) * noise_max
    std = images.flatten(1).std(1).view(M, 1, 1, 1)
    noise = torch.randn(images.shape, generator=generator, device=images.device, dtype=images.dtype)
    return images + level * std * noise


def sync_time(device: torch.device) -> float:
    """``time.perf_counter()`` after the device's queued work has finished (CUDA runs asynchronously)."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return time.perf_counter()


def training_step(
    model,
    scene,
    optimizer,
    scheduler,
    cfg: C.Config,
    distribution,
    weights: LossWeights,
    *,
    seed: int,
    gen: torch.Generator,
    dev_gen: torch.Generator,
    use_amp: bool = False,
):
    """One optimisation step on freshly rendered samples.

    Seeds both generators from ``seed``; samples ``batch_size × views`` twists and the input noise from
    ``dev_gen`` (on the training device; the CPU generator itself on CPU) and one bone multiplier from ``gen``
    (CPU); renders the target DRRs, adds the noise, predicts, evaluates :func:`mvreg.losses.multiview_loss`
    (which renders the predicted and cross-view poses), back-propagates through the renderer, clips the
    gradient and steps the optimizer and the scheduler.

    Returns:
        ``(loss output, gradient norm (0-d tensor), bone multiplier)``.
    """
    B, N, H = cfg.train.batch_size, cfg.sampling.views, cfg.detector.size
    lo, hi = cfg.data.bone_multiplier
    device = scene.device
    gen.manual_seed(seed)
    if dev_gen is not gen:
        dev_gen.manual_seed(seed ^ 0x5DEECE66D)
    # Twists are drawn on the device generator: a host-to-device copy of CPU draws would wait for the GPU.
    eps = sample_twists(B, N, distribution, generator=dev_gen)
    multiplier = lo + (hi - lo) * float(torch.rand((), generator=gen))
    scene.set_contrast(multiplier)
    with torch.no_grad():
        images = scene.render(scene.poses(eps).reshape(B * N, 4, 4)).reshape(B, N, 1, H, H)
    inputs = _noisy(images.reshape(B * N, 1, H, H), cfg.data.noise_max, dev_gen)
    with torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=use_amp):
        pred = model(inputs).reshape(B, N, 6)
    out = multiview_loss(
        images,
        eps,
        pred.float(),
        poses=scene.poses,
        render=scene.render,
        focal_length=cfg.detector.sdd,
        weights=weights,
    )
    optimizer.zero_grad(set_to_none=True)
    out.total.backward()
    clip = cfg.optim.grad_clip if cfg.optim.grad_clip > 0 else float("inf")
    grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), clip)
    optimizer.step()
    scheduler.step()
    return out, grad_norm, multiplier


def resolve_step_mode(mode: str, device: torch.device, distributed: bool = False) -> tuple[str, str | None]:
    """The step mode that will run (``"eager"`` or ``"graph"``) for a requested one, and a note why it differs.

    ``"auto"``: graph on one CUDA process, eager otherwise. ``"graph"`` on the CPU is an error; under
    DistributedDataParallel it runs eager (its gradient all-reduce is not captured), with a note.
    """
    if mode not in STEP_MODES:
        raise ValueError(f"step mode must be one of {', '.join(STEP_MODES)}, got {mode!r}")
    if device.type != "cuda":
        if mode == "graph":
            raise ValueError(f"step mode 'graph' needs a CUDA device, got {device} (use 'auto' or 'eager')")
        return "eager", None
    if distributed:
        note = None
        if mode == "graph":
            note = "step mode 'graph' is not used with several processes (DDP's all-reduce is not captured): eager"
        return "eager", note
    return ("eager" if mode == "eager" else "graph"), None


def make_optimizer(params, cfg: C.Config, *, capturable: bool = False) -> torch.optim.Adam:
    """Adam with the run's learning rate and weight decay; ``capturable`` (CUDA graphs) keeps its step
    counters on the device."""
    return torch.optim.Adam(
        params, lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay, capturable=capturable
    )


def set_capturable(optimizer: torch.optim.Optimizer, capturable: bool) -> None:
    """Make ``optimizer`` (capturable or not) after ``load_state_dict``, which takes the flag from the checkpoint:
    step counters move to the parameters' device (capturable) or the CPU (not, where Adam reads them as
    numbers), so a checkpoint of either kind resumes in either mode."""
    for group in optimizer.param_groups:
        group["capturable"] = capturable
        for p in group["params"]:
            state = optimizer.state.get(p)
            if state and isinstance(state.get("step"), torch.Tensor):
                state["step"] = state["step"].to(p.device if capturable else torch.device("cpu"))


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}"[:300]


class TrainStep:
    """The training step as device work: ``step(seed)`` runs one optimisation step, as :func:`training_step`.

    Per step the host seeds the generators from ``seed`` (as :func:`training_step`), draws the twists' normal
    variates and the input noise on the device generator into fixed buffers, draws the bone multiplier on
    the CPU generator (a number, written to the device by a fill), and then either runs the device part op by
    op (``"eager"``) or replays it (``"graph"``): contrast volume, target renders, noise, network, losses,
    backward, gradient clipping and Adam, without a host synchronisation. The scheduler steps on the host;
    its learning rate reaches a capturable Adam through a device tensor filled before each step.

    Graph mode (CUDA only): the first ``warmup_steps`` steps run eagerly on a side stream (Warp module loads,
    cuDNN autotuning, Adam's state and the allocator's pools settle there), the next one captures the step
    (``torch.cuda.graph``) and every step replays it. A capturable optimizer (graph mode, or eager with one)
    reads its learning rate from a device tensor in every step, eager and replayed alike, so that both run
    the same arithmetic (see :meth:`_optimizer_step`). If the capture fails, ``say`` gets one line with the
    reason and the run continues eagerly (``fallback`` holds the reason). The optimizer must be
    :func:`make_optimizer`'s with ``capturable=True`` in graph mode.

    Loss values never leave the device in a step: each step writes its loss, gradient norm and loss parts to
    a buffer and adds the loss to a running sum; :meth:`read_log` reads them in one transfer.

    Args:
        model: the regressor (``(M, 1, H, W)`` images → ``(M, 6)`` twists); DDP-wrapped is fine (eager).
        scene: the :class:`mvreg.scene.Scene` (its DRR's volume is replaced every step).
        optimizer, scheduler: Adam and its per-step scheduler.
        cfg: the run's config (batch, views, image size, noise, bone multiplier range, clipping, sdd).
        distribution: the :class:`mvreg.sampling.PoseDistribution` of the twists.
        weights: the :class:`mvreg.losses.LossWeights`.
        mode: ``"eager"`` or ``"graph"`` (resolve ``"auto"`` with :func:`resolve_step_mode`).
        amp: bfloat16 autocast for the network (CUDA only; ignored on the CPU).
        channels_last: feed the network channels-last images (CUDA only; convert the model's weights too).
        warmup_steps: eager steps before the capture in graph mode (>= 1).
        say: where the one-line fallback note goes.
    """

    def __init__(
        self,
        model,
        scene,
        optimizer,
        scheduler,
        cfg: C.Config,
        distribution,
        weights: LossWeights,
        *,
        mode: str = "eager",
        amp: bool = False,
        channels_last: bool = False,
        warmup_steps: int = 3,
        say=print,
    ):
        device = scene.device
        if mode not in ("eager", "graph"):
            raise ValueError(f"TrainStep mode must be 'eager' or 'graph' (resolve 'auto' first), got {mode!r}")
        if mode == "graph" and device.type != "cuda":
            raise ValueError(f"graph mode needs a CUDA device, got {device}")
        if not (isinstance(warmup_steps, int) and warmup_steps >= 1):
            raise ValueError(f"warmup_steps must be an integer >= 1, got {warmup_steps!r}")
        if mode == "graph" and not all(g.get("capturable", False) for g in optimizer.param_groups):
            raise ValueError("graph mode needs a capturable optimizer: make_optimizer(..., capturable=True)")
        self.model, self.scene, self.optimizer, self.scheduler = model, scene, optimizer, scheduler
        self.cfg, self.weights = cfg, weights
        self.device, self.mode = device, mode
        self.amp = bool(amp) and device.type == "cuda"
        self.channels_last = bool(channels_last) and device.type == "cuda"
        self.warmup_steps, self.say = warmup_steps, say
        self.fallback: str | None = None
        B, N, H = cfg.train.batch_size, cfg.sampling.views, cfg.detector.size
        self.shape = (B, N, H)
        self.gen = torch.Generator()
        self.dev_gen = torch.Generator(device=device) if device.type == "cuda" else self.gen
        # Fixed buffers: the captured graph reads its random inputs from these addresses.
        self._z = torch.zeros(B, N, 6, dtype=torch.float64, device=device)
        self._mu = distribution.mean(torch.float64, device)
        self._sigma = distribution.std(torch.float64, device)
        self._k = distribution.twist_variance_factor
        self._mult = torch.ones((), dtype=torch.float64, device=device)
        self._noise_max = float(cfg.data.noise_max)
        if self._noise_max > 0:
            self._level = torch.zeros(B * N, 1, 1, 1, device=device)
            self._noise = torch.zeros(B * N, 1, H, H, device=device)
        self._keys: list[str] | None = None  # log fields, known after the first step
        self._last: torch.Tensor | None = None  # this step's [loss, grad_norm, *parts]
        self._sum = torch.zeros((), dtype=torch.float64, device=device)  # Σ loss since the last read
        self._bad = torch.zeros((), dtype=torch.int64, device=device)  # non-finite losses since the last read
        self._since = 0  # steps since the last read
        self._graph: torch.cuda.CUDAGraph | None = None
        # the learning rates as device tensors, refilled from the scheduler before each step (capturable only)
        self._lr: list[torch.Tensor] = []
        if device.type == "cuda" and all(g.get("capturable", False) for g in optimizer.param_groups):
            self._lr = [torch.zeros((), dtype=torch.float32, device=device) for _ in optimizer.param_groups]
        self._eager_done = 0
        self._side = torch.cuda.Stream(device) if mode == "graph" else None
        self.multiplier = float("nan")

    @property
    def captured(self) -> bool:
        """Whether steps now replay a captured CUDA graph."""
        return self._graph is not None

    # -- host side -------------------------------------------------------------------------------------------

    def _sample(self, seed: int) -> float:
        """Seed, and draw this step's random inputs into the fixed buffers (the order of training_step's draws,
        so that on the CPU, where both generators are one, the same numbers come out)."""
        self.gen.manual_seed(seed)
        if self.dev_gen is not self.gen:
            self.dev_gen.manual_seed(seed ^ 0x5DEECE66D)
        torch.randn(self._z.shape, generator=self.dev_gen, dtype=torch.float64, out=self._z)
        lo, hi = self.cfg.data.bone_multiplier
        multiplier = lo + (hi - lo) * float(torch.rand((), generator=self.gen))  # a CPU draw: no sync
        self._mult.fill_(multiplier)
        if self._noise_max > 0:
            torch.rand(self._level.shape, generator=self.dev_gen, out=self._level)
            self._level.mul_(self._noise_max)
            torch.randn(self._noise.shape, generator=self.dev_gen, out=self._noise)
        return multiplier

    def step(self, seed: int) -> float:
        """One optimisation step seeded by ``seed`` (:func:`step_seed`); returns the bone multiplier used."""
        multiplier = self._sample(seed)
        for t, group in zip(self._lr, self.optimizer.param_groups):
            t.fill_(group["lr"])  # the scheduler's rate for this step, without a sync
        if self.mode == "graph":
            self._graph_step()
        else:
            self._compute()
        self.scheduler.step()
        self._since += 1
        self.multiplier = multiplier
        return multiplier

    __call__ = step

    def _graph_step(self) -> None:
        if self._graph is not None:
            self._graph.replay()
            return
        if self._eager_done < self.warmup_steps:
            # Side-stream warm-up (torch.cuda.graph's rule): nothing that loads modules, autotunes or grows a
            # pool may happen during the capture.
            side = self._side
            side.wait_stream(torch.cuda.current_stream(self.device))
            with torch.cuda.stream(side), warnings.catch_warnings():
                warnings.filterwarnings("ignore", message=".*capturable=True.*")
                self._compute()
            torch.cuda.current_stream(self.device).wait_stream(side)
            self._eager_done += 1
            return
        try:
            self._capture()
        except Exception as exc:  # noqa: BLE001 - any capture failure degrades to eager steps
            self._abandon(exc)
            self._compute()
            return
        self._graph_step()

    def _capture(self) -> None:
        graph = torch.cuda.CUDAGraph()
        self.optimizer.zero_grad(set_to_none=True)  # the captured backward allocates the gradients
        # torch's default ("global") capture mode: an unsafe CUDA call from any thread fails the capture (and
        # so falls back to eager) instead of slipping into the graph
        with torch.cuda.graph(graph):
            self._compute()
        self._graph = graph

    def _abandon(self, exc: BaseException) -> None:
        """After a failed capture: back to eager steps, nothing of the capture kept."""
        self.fallback = _first_line(exc)
        self.say(f"[mvreg.train] CUDA graph capture failed ({self.fallback}); continuing with eager steps")
        self._graph, self._lr, self.mode = None, [], "eager"
        self.optimizer.zero_grad(set_to_none=True)  # gradients the capture allocated hold nothing
        set_capturable(self.optimizer, False)  # eager Adam is faster with its step counters on the host
        torch.cuda.synchronize(self.device)

    # -- device side -----------------------------------------------------------------------------------------

    def _compute(self) -> None:
        """The step's device work, from the fixed buffers to the optimizer step: no host synchronisation."""
        cfg, scene = self.cfg, self.scene
        B, N, H = self.shape
        M = B * N
        eps = twists_from_normal(self._z, self._mu, self._sigma, self._k).float()
        scene.drr.set_volume(scene.contrast.at(self._mult), check=False)
        with torch.no_grad():
            images = scene.render(scene.poses(eps).reshape(M, 4, 4)).reshape(B, N, 1, H, H)
        inputs = images.reshape(M, 1, H, H)
        if self._noise_max > 0:
            std = inputs.flatten(1).std(1).view(M, 1, 1, 1)
            inputs = inputs + self._level * std * self._noise
        if self.channels_last:
            inputs = inputs.contiguous(memory_format=torch.channels_last)
        # cache_enabled=False: autocast's weight-cast cache must not outlive a captured region
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.amp, cache_enabled=False):
            pred = self.model(inputs).reshape(B, N, 6)
        out = multiview_loss(
            images,
            eps,
            pred.float(),
            poses=scene.poses,
            render=scene.render,
            focal_length=cfg.detector.sdd,
            weights=self.weights,
        )
        self.optimizer.zero_grad(set_to_none=True)
        out.total.backward()
        clip = cfg.optim.grad_clip if cfg.optim.grad_clip > 0 else float("inf")
        grad_norm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), clip)
        self._optimizer_step()
        total = out.total.detach()
        if self._keys is None:
            self._keys = sorted(out.parts)
            self._last = torch.zeros(2 + len(self._keys), device=self.device)
        values = torch.stack([total.float(), grad_norm.float(), *(out.parts[k].float() for k in self._keys)])
        self._last.copy_(values)
        self._sum.add_(total)
        self._bad.add_((~torch.isfinite(total)).long())

    def _optimizer_step(self) -> None:
        """``optimizer.step()``; a capturable one with its learning rates in the device tensors ``_lr``.

        A captured Adam must read its rate from a tensor (the graph replays whatever it holds); given the same
        rate as a Python number it rounds otherwise: on CUDA ``torch._foreach_div_`` by a number multiplies by
        the number's reciprocal, by a tensor it divides, so the step sizes differ in the last bit, and a few
        steps of ResNet18 on 2–4 images grow that past 1e-4 of the gradient norm. So every step of a
        capturable optimizer, eager (the warm-up ones too) or captured, uses the tensors.
        """
        if not self._lr:
            self.optimizer.step()
            return
        groups = self.optimizer.param_groups
        rates = [group["lr"] for group in groups]
        try:
            for group, t in zip(groups, self._lr):
                group["lr"] = t
            self.optimizer.step()
        finally:
            for group, r in zip(groups, rates):
                group["lr"] = r  # the scheduler and checkpoints keep the plain number

    # -- log path ----------------------------------------------------------------------------------------------

    def read_log(self) -> dict[str, float]:
        """The last step's loss, gradient norm and loss parts, the mean loss and the count of non-finite losses
        since the previous read (``loss_mean``, ``nonfinite``), in one device-to-host transfer (the only
        synchronisation of the loop between validations); resets the running sums."""
        if self._last is None:
            raise RuntimeError("read_log() before the first step")
        packed = torch.cat([self._last.double(), self._sum.view(1), self._bad.double().view(1)]).tolist()
        self._sum.zero_()
        self._bad.zero_()
        since, self._since = self._since, 0
        rec = {"loss": packed[0], "grad_norm": packed[1]}
        rec.update(zip(self._keys, packed[2 : 2 + len(self._keys)]))
        rec["loss_mean"] = packed[-2] / max(since, 1)
        rec["nonfinite"] = int(packed[-1])
        return rec
