"""The training loop (:func:`train`): set-up, the steps, validation, checkpoints, the time budget and Ctrl-C."""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch

from .. import training_config as C
from ..files.atomic import save_atomic, write_text_atomic
from ..files.checkpoints import CHECKPOINT_FORMAT, MODEL_FORMAT, load_training_state
from ..files.datafiles import record_data_files
from ..losses import LossWeights
from ..model import PoseRegressor
from .dist import Dist, record_replicas, setup_distributed, unwrap
from .log import RunLog, fmt_time, say, summary_table, val_line
from .resume import resume_config
from .stopping import StopSignals, TimeBudget
from .step import TrainStep, sync_time, lr_factor, make_optimizer, resolve_step_mode, set_capturable, step_seed
from .validation import validation_set, validate


def _reference_info(scene, data_files: dict | None = None) -> dict[str, Any]:
    det = scene.detector
    return {
        "T_world_from_iso": scene.T_world_from_iso.cpu(),
        "T_iso_from_cam": scene.T_iso_from_cam.cpu(),
        "detector": asdict(det),
        "points": scene.points.cpu(),
        "point_names": list(scene.point_names),
        "source": scene.source,
        # What registration checks a CT and images against (a checkpoint is patient- and geometry-specific).
        "volume_shape": list(scene.hu.shape),
        "affine": scene.affine.cpu(),
        "world": scene.world,
        "view_refs": None if scene.view_refs is None else scene.view_refs.cpu(),
        # absolute and checkpoint-relative paths and fingerprints: read from anywhere, moved files caught
        "data_files": data_files or {},
    }


def _checkpoint(
    step, cfg, model, optimizer, scheduler, scene, history, dist_: Dist, data_files=None
) -> dict[str, Any]:
    state = {
        "format": CHECKPOINT_FORMAT,
        "step": step,
        "config": C.to_dict(cfg),
        "model": unwrap(model).state_dict(),
        "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(),
        "torch_rng": torch.get_rng_state(),
        "world_size": dist_.world,
        "history": history,
        "reference": _reference_info(scene, data_files),
    }
    if torch.cuda.is_available():
        state["cuda_rng"] = torch.cuda.get_rng_state_all()
    return state


def train(
    cfg: C.Config,
    *,
    resume: str | None = None,
    stop_after: int | None = None,
    time_budget: float | None = None,
    overrides: dict | None = None,
    file_data: dict | None = None,
) -> dict[str, Any]:
    """Run training. Returns a summary: final step, last validation metrics, throughput, paths.

    Args:
        cfg: the resolved config (ignored in favour of the checkpoint's when resuming).
        resume: a checkpoint path, or ``"auto"`` for ``<out>/last.pt``.
        stop_after: stop (with a checkpoint) after this many steps in this session.
        time_budget: wall-clock seconds this call may take, counted from its start (setup, validation and
            checkpoints included). Training stops at the last step that leaves time for a final validation and
            the checkpoints (``last.pt`` and ``model.pt``); the summary's ``stopped_by`` is then
            ``"time_budget"``. ``None``: no limit.
        overrides, file_data: the command line's and config file's settings, checked against the
            checkpoint's config when resuming.
    """
    t_start = time.perf_counter()
    if time_budget is not None and not (math.isfinite(time_budget) and time_budget > 0):
        raise C.ConfigError(f"--time-budget must be a positive number of seconds, got {time_budget!r}")
    ckpt = None
    if resume is not None:
        path = Path(cfg.train.out) / "last.pt" if resume == "auto" else Path(resume)
        ckpt = load_training_state(path)
        cfg = resume_config(ckpt["config"], overrides or {}, file_data or {})
    dist_, device = setup_distributed(cfg.train.device)
    try:
        budget = None if time_budget is None else TimeBudget(t_start, time_budget, dist_.enabled)
        return _train(cfg, ckpt, stop_after, dist_, device, budget)
    finally:
        if dist_.enabled:
            import torch.distributed as dist

            dist.destroy_process_group()


@dataclass
class TrainingRun:
    """What one training call sets up and its loop advances: the scene, the model and its optimiser, the step, the
    validation set, the log and the validation history. Built by :func:`setup_run`."""

    cfg: C.Config
    dist: Dist
    device: torch.device
    out: Path
    scene: Any
    model: torch.nn.Module
    optimizer: torch.optim.Optimizer
    scheduler: Any
    run_step: TrainStep
    val: Any
    log: RunLog
    data_files: dict
    history: list
    start_step: int
    views_per_step: int


@dataclass
class LoopOutcome:
    """How the loop ended: the last step, the steps this session ran, the training time (validation and
    checkpoints excluded, s) and why it stopped (``steps``, ``time_budget``, ``signal`` or ``stop_after``)."""

    step: int
    session_steps: int
    train_s: float
    stopped_by: str

    @property
    def interrupted(self) -> bool:
        return self.stopped_by in ("signal", "stop_after")


def _train(
    cfg: C.Config, ckpt, stop_after, dist_: Dist, device: torch.device, budget: TimeBudget | None = None
) -> dict[str, Any]:
    run = setup_run(cfg, ckpt, dist_, device, budget)
    outcome = run_steps(run, stop_after, budget)
    return finish_run(run, outcome, budget)


def _build_model(cfg: C.Config, distribution, device: torch.device, channels_last: bool) -> torch.nn.Module:
    torch.manual_seed(cfg.train.seed)  # identical initial weights on every process
    scale = distribution.std() if cfg.model.standardize_outputs else None
    bias = distribution.mean() if cfg.model.standardize_outputs else None
    model = PoseRegressor(
        norm=cfg.model.norm,
        norm_groups=cfg.model.norm_groups,
        hidden=cfg.model.hidden,
        out_scale=scale,
        out_bias=bias,
    ).to(device)
    if channels_last:  # before DDP and the optimizer, which keep references to the parameters
        model = model.to(memory_format=torch.channels_last)
    return model


def _restore(ckpt, model, optimizer, scheduler, graph_steps: bool, dist_: Dist) -> tuple[int, list]:
    """Load a checkpoint's model, optimiser, schedule and RNG; returns (its step, its validation history)."""
    unwrap(model).load_state_dict(ckpt["model"])
    optimizer.load_state_dict(ckpt["optimizer"])
    set_capturable(optimizer, graph_steps)  # the checkpoint may come from the other mode
    scheduler.load_state_dict(ckpt["scheduler"])
    torch.set_rng_state(ckpt["torch_rng"])
    if ckpt.get("world_size", 1) != dist_.world:
        say(
            dist_,
            f"[mvreg.train] note: checkpoint written by {ckpt.get('world_size')} process(es), resuming "
            f"with {dist_.world}: training continues, but not sample-for-sample as the original run",
        )
    return int(ckpt["step"]), list(ckpt.get("history", []))


def _wrap_ddp(model: torch.nn.Module, cfg: C.Config, device: torch.device) -> torch.nn.Module:
    from torch.nn.parallel import DistributedDataParallel as DDP

    # Buffers are broadcast only for batch norm (its running statistics); the regressor's other buffers
    # (output scale and bias) are constants, and broadcasting them would add a collective to every forward.
    return DDP(
        model,
        device_ids=[device.index] if device.type == "cuda" else None,
        broadcast_buffers=cfg.model.norm == "batch",
    )


def setup_run(
    cfg: C.Config, ckpt, dist_: Dist, device: torch.device, budget: TimeBudget | None = None
) -> TrainingRun:
    """Everything before the first step: the scene, the model (restored from ``ckpt`` when resuming), the
    optimiser and schedule, the output folder, the log, the validation set, and step 0's validation."""
    from ..scene import build_scene_from_config

    if cfg.train.threads:
        torch.set_num_threads(cfg.train.threads)
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = True  # fixed input size: let cuDNN pick the fastest convolutions
    out = Path(cfg.train.out)
    t_setup = time.perf_counter()
    scene = build_scene_from_config(cfg, device)
    distribution = cfg.sampling.distribution()
    step_mode, mode_note = resolve_step_mode(cfg.train.step_mode, device, dist_.enabled)
    channels_last = cfg.train.channels_last and device.type == "cuda"
    model = _build_model(cfg, distribution, device, channels_last)
    optimizer = make_optimizer(model.parameters(), cfg, capturable=step_mode == "graph")
    total = cfg.train.steps
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: lr_factor(s, total, cfg.optim.warmup_steps, cfg.optim.final_lr_ratio)
    )
    start_step, history = 0, []
    if ckpt is not None:
        start_step, history = _restore(ckpt, model, optimizer, scheduler, step_mode == "graph", dist_)
    if dist_.enabled:
        model = _wrap_ddp(model, cfg, device)

    if dist_.main:
        out.mkdir(parents=True, exist_ok=True)
        write_text_atomic(out / "config.toml", C.dump_toml(cfg))
    data_files = record_data_files(cfg.data, out) if dist_.main else {}
    log = RunLog(out, dist_.main, start_step if ckpt is not None else None)
    weights = LossWeights(cfg.loss.beta_local, cfg.loss.beta_cross, cfg.loss.gamma, cfg.loss.single_view)
    val = validation_set(cfg, scene, dist_)
    B, N, H = cfg.train.batch_size, cfg.sampling.views, cfg.detector.size
    use_amp = cfg.train.amp and device.type == "cuda"
    if mode_note:
        say(dist_, f"[mvreg.train] {mode_note}")
    say(
        dist_,
        f"[mvreg.train] {scene.source} {tuple(scene.hu.shape)} | {H}x{H} DRRs, {N} views x {B} samples x "
        f"{dist_.world} process(es) per step | {'single-view baseline' if cfg.loss.single_view else 'cross-view loss'}"
        f"{' | fixed PA+LAT views' if cfg.sampling.mode == 'fixed' else ''} | "
        f"device {device} | {step_mode} steps{' | bf16 network' if use_amp else ''}"
        f"{' | channels-last' if channels_last else ''} | steps {start_step}->{total} | "
        f"setup {time.perf_counter() - t_setup:.1f}s | out {out}",
    )
    if total < cfg.optim.warmup_steps:
        say(
            dist_,
            f"[mvreg.train] warning: --steps {total} is below the {cfg.optim.warmup_steps} warm-up steps "
            f"(optim.warmup_steps): the learning rate never reaches its peak {cfg.optim.lr:g}",
        )
    run_step = TrainStep(
        model,
        scene,
        optimizer,
        scheduler,
        cfg,
        distribution,
        weights,
        mode=step_mode,
        amp=use_amp,
        channels_last=channels_last,
        say=lambda line: say(dist_, line),
    )
    run = TrainingRun(cfg, dist_, device, out, scene, model, optimizer, scheduler, run_step, val, log, data_files,
                      history, start_step, B * N * dist_.world)
    if start_step == 0 and not history:
        t_val = time.perf_counter()
        _validate_and_log(run, 0)
        if budget is not None:
            budget.validation_s = time.perf_counter() - t_val
    return run


def _validate_and_log(run: TrainingRun, step: int) -> None:
    metrics = validate(run.model, run.scene, run.cfg, run.val, run.dist)
    run.history.append({"step": step, **metrics})
    run.log.write("val", {"step": step, "epoch": step / run.cfg.train.steps_per_epoch, **metrics})
    say(run.dist, val_line(step, metrics))


def save_run(run: TrainingRun, step: int, final: bool = False) -> None:
    """``last.pt`` (everything to resume) and, when ``final``, ``model.pt`` (what registration reads); atomic."""
    state = _checkpoint(step, run.cfg, run.model, run.optimizer, run.scheduler, run.scene, run.history, run.dist,
                        run.data_files)
    if run.dist.main:
        save_atomic(state, run.out / "last.pt")
        if final:
            model_state = {k: state[k] for k in ("step", "config", "model", "reference")}
            save_atomic({"format": MODEL_FORMAT, **model_state}, run.out / "model.pt")


def _all_agree(flag: bool, device: torch.device) -> bool:
    """Under DDP: whether any process raised ``flag`` (every process must stop at the same step, or the others
    would wait forever in all-reduce)."""
    import torch.distributed as dist

    t = torch.tensor([1.0 if flag else 0.0], device=device)
    dist.all_reduce(t)
    return bool(t.item() > 0)


def _log_progress(run: TrainingRun, step: int, multiplier, rate: float, eta: float) -> None:
    """Read the step's statistics back (the loop's one host sync between validations), log and print them."""
    stats = run.run_step.read_log()
    loss_v = stats.pop("loss")
    bad = stats.pop("nonfinite")
    if bad or not math.isfinite(loss_v):
        raise FloatingPointError(
            f"training loss became non-finite ({bad} step(s) up to step {step}, last {loss_v}); "
            "lower --lr or check the CT"
        )
    rec = {
        "step": step,
        "epoch": step / run.cfg.train.steps_per_epoch,
        "loss": loss_v,
        "lr": run.scheduler.get_last_lr()[0],
        "views_per_s": rate,
        "bone_multiplier": multiplier,
        **stats,
    }
    run.log.write("train", rec)
    cross = f" cross {rec['loss_cross']:.3f}" if "loss_cross" in rec else ""
    say(
        run.dist,
        f"[train] step {step:>6}/{run.cfg.train.steps} | loss {loss_v:.4f} (local {rec['loss_local']:.3f}{cross}) "
        f"| ncc {rec['ncc_local']:.3f} | lr {rec['lr']:.2e} | |g| {rec['grad_norm']:.2f} "
        f"| {rate:.1f} views/s | eta {fmt_time(eta)}",
    )


def run_steps(run: TrainingRun, stop_after: int | None, budget: TimeBudget | None) -> LoopOutcome:
    """The steps from ``run.start_step`` to the schedule's end, with logs every ``log_every`` steps, validation
    every epoch and checkpoints every ``ckpt_every``; stops early, with a checkpoint, at the time budget, a
    signal, or ``stop_after`` steps of this session."""
    cfg, dist_, device, out = run.cfg, run.dist, run.device, run.out
    total, step, session_steps = cfg.train.steps, run.start_step, 0
    t_loop = sync_time(device)
    t_last, steps_since, t_excluded = t_loop, 0, 0.0
    stopped_by = "steps"
    decide_every = cfg.train.log_every if dist_.enabled else 1
    if budget is not None:
        budget.paused(time.perf_counter())
    run.model.train()
    with StopSignals() as stop:
        while step < total:
            # Setup alone used the budget (one process only: under DDP the ranks' clocks could disagree here).
            first = step == run.start_step and not dist_.enabled
            if first and budget is not None and budget.exhausted(time.perf_counter(), 0):
                say(dist_, "[mvreg.train] the time budget ran out before the first step of this session")
                stopped_by = "time_budget"
                break
            multiplier = run.run_step(step_seed(cfg.train.seed, dist_.rank, step))
            step += 1
            session_steps += 1
            steps_since += 1
            budget_hit = False
            if budget is not None:
                now = time.perf_counter()
                budget.step_done(now)
                if step < total and (step - run.start_step) % decide_every == 0:
                    budget_hit = budget.exhausted(now, decide_every)
                    if dist_.enabled:
                        budget_hit = _all_agree(budget_hit, device)
            last = step == total or budget_hit

            if step % cfg.train.log_every == 0 or last:
                now = time.perf_counter()
                rate = steps_since * run.views_per_step / max(now - t_last, 1e-9)
                eta = (total - step) * (now - t_last) / max(steps_since, 1)
                _log_progress(run, step, multiplier, rate, eta)
                t_last, steps_since = time.perf_counter(), 0

            if step % cfg.train.steps_per_epoch == 0 or last:
                t_pause = sync_time(device)
                _validate_and_log(run, step)
                t_last = time.perf_counter()
                t_excluded += t_last - t_pause
                if budget is not None:
                    budget.validation_s = t_last - t_pause
                    budget.paused(t_last)

            stop_now = stop.flag or (stop_after is not None and session_steps >= stop_after)
            if dist_.enabled:
                # the flags are combined at log points (and every step with --stop-after, which tests use)
                if step % cfg.train.log_every == 0 or stop_after is not None or step == total:
                    stop_now = _all_agree(stop_now, device)
                else:
                    stop_now = False
            if step % cfg.train.ckpt_every == 0 or last or stop_now:
                t_pause = sync_time(device)
                save_run(run, step, final=last)
                t_done = time.perf_counter()
                t_excluded += t_done - t_pause
                if budget is not None:
                    budget.save_s = t_done - t_pause
                    budget.paused(t_done)
            if budget_hit:
                stopped_by = "time_budget"
                say(
                    dist_,
                    f"[mvreg.train] time budget of {budget.seconds:.0f} s reached at step {step}/{total} "
                    f"({budget.elapsed():.0f} s elapsed): wrote {out / 'model.pt'} and {out / 'last.pt'} "
                    "(continue with --resume)",
                )
                break
            if stop_now and step < total:
                stopped_by = "signal" if stop.flag else "stop_after"
                say(
                    dist_,
                    f"[mvreg.train] stopped at step {step}; checkpoint {out / 'last.pt'} (continue with --resume)",
                )
                break
    return LoopOutcome(step, session_steps, sync_time(device) - t_loop - t_excluded, stopped_by)


def finish_run(run: TrainingRun, outcome: LoopOutcome, budget: TimeBudget | None) -> dict[str, Any]:
    """Close the log, write ``summary.json`` (however the run stopped) and return the summary."""
    run.log.close()
    if run.dist.enabled:
        record_replicas(run.model, run.out, run.dist)
    history = run.history
    final = history[-1] if history else {}
    t_train = outcome.train_s
    rate = outcome.session_steps * run.views_per_step / t_train if t_train > 0 else float("nan")
    summary = {
        "step": outcome.step,
        "total_steps": run.cfg.train.steps,
        "interrupted": outcome.interrupted,
        "stopped_by": outcome.stopped_by,
        "time_budget_s": None if budget is None else budget.seconds,
        "elapsed_s": None if budget is None else budget.elapsed(),
        "views_per_s": rate,
        "step_mode": run.run_step.mode,  # what ran: "graph" or "eager" (after a failed capture too)
        "val": final,
        "history": history,
        "out": str(run.out),
    }
    if run.dist.main:
        if not outcome.interrupted:
            say(run.dist, summary_table(history, rate, run.device))
        # written however the run stopped: stopped_by tells a signal or --stop-after from a finished run
        write_text_atomic(run.out / "summary.json", json.dumps(summary, indent=2))
    summary["model"] = unwrap(run.model)
    return summary
