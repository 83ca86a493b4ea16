"""The local stage: one coarse-to-fine optimisation of the poses from a pose model's starts
(:func:`run_local`). Every engine runs one iteration body, :meth:`.static_level.StaticLevel.step`: the host
loop (``engine="loop"``) calls it eagerly and stops a scale early on the host, ``"static"`` calls it for every
iteration without reading anything back, ``"graph"`` replays it as a CUDA graph."""

from __future__ import annotations

import time

import torch

from .optim import LocalSteps, TiedSteps
from .result import RegistrationResult, judge_views
from .scales import Scales, TrajectoryLog
from .static_level import StaticLevel, resolve_engine


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _log_level(prog, factor, logs: TrajectoryLog, timing: dict | None, global_it: int, cfg, device) -> int:
    """Log the iterations one scale's :class:`StaticLevel` executed and (unless ``timing`` is ``None``: the
    host loop) its timings; returns the next global iteration."""
    n_exec = prog.executed()
    if timing is not None:
        timing["capture_s"] += prog.capture_s
        timing["launch_s"] += prog.launch_s
        timing["call_s"] = max(timing["call_s"], prog.call_s)
        timing["iterations_launched"] += prog.n_it
        if device.type == "cuda":
            timing["device_s"] = (timing["device_s"] or 0.0) + prog.device_s()
    logs.sims += list(prog.sim_log[:n_exec])
    logs.lr += list(prog.lr_log[:n_exec])
    for k in range(n_exec):
        logs.its.append(global_it)
        logs.scale.append(factor)
        if global_it % cfg.trajectory_every == 0:
            logs.poses.append(prog.pose_log[k])
            logs.pose_its.append(global_it)
        global_it += 1
    return global_it


def run_local(problem, model, cfg, checks, progress=None) -> RegistrationResult:
    """One optimisation of ``problem`` (a :class:`~.problem.RegistrationProblem`) from ``model``'s starts by
    the local stage ``cfg`` (a :class:`~.config.LocalConfig`: its iterations, levels, optimiser, similarity and
    engine), its views judged by ``checks`` (:class:`~.config.Checks`): the local stage of
    :func:`mvreg.register.register`, whose docstring gives the other arguments."""
    t_setup = time.perf_counter()
    device = problem.device
    G, N = model.shape
    detector = problem.detector
    H, W = detector.height, detector.width
    targets = problem.checked_targets(model)
    T_init = model.initial_poses()
    steps = LocalSteps(T_init, model.center, device) if model.center is not None else TiedSteps(model, device)
    opt = cfg.optimizer
    lr = torch.tensor([opt.lr_rot] * 3 + [opt.lr_trans] * 3, device=device, dtype=torch.float64)
    scales = Scales(problem, targets, cfg)
    with torch.no_grad():
        sim0, _ = scales(scales.full_drr, scales.sim_full, steps.poses()[0].detach())

    rows = steps.shape[1]
    logs = TrajectoryLog()
    active = torch.ones(G, dtype=torch.bool, device=device)
    done_its = torch.zeros(G, dtype=torch.long, device=device)
    _sync(device)
    setup_s = time.perf_counter() - t_setup
    t0 = time.perf_counter()
    global_it = 0
    total_its = sum(n for *_, n, _ in scales.levels)
    engine = resolve_engine(cfg.engine, device)
    ran = []  # what each scale's iterations ran as
    timing = {"capture_s": 0.0, "launch_s": 0.0, "call_s": 0.0, "device_s": None, "iterations_launched": 0}
    moments = None  # Adam's (m, v, steps taken) carried from one level to the next with carry_moments
    for level, ((drr, sim_fn, n_it, factor), lr_factor) in enumerate(zip(scales.levels, cfg.lr_per_level())):
        lr_level = lr * lr_factor
        carried = moments if opt.carry_moments else None
        prog = StaticLevel(
            steps, lambda T, d=drr, f=sim_fn: scales(d, f, T)[0], cfg, lr_level, n_it, G, N, active,
            done_its, moments=carried,
        )
        start_it = global_it
        report = None
        if engine == "loop" and progress is not None:  # the host loop reports every iteration
            def report(k, start_it=start_it, prog=prog):
                progress(start_it + k + 1, total_its, prog.sim_log[k])
        ran.append(prog.run(engine, report))
        steps.state = prog.state
        active, done_its, best_score, best_state = prog.active, prog.done_its, prog.best_score, prog.best_state
        global_it = _log_level(prog, factor, logs, None if engine == "loop" else timing, global_it, cfg, device)
        moments = (prog.m, prog.v, prog.t0 + global_it - start_it)  # the steps the scale executed
        if engine != "loop" and progress is not None and global_it > start_it:
            progress(global_it, total_its, logs.sims[-1])
        if cfg.return_best and level == len(scales.levels) - 1:
            # the last iterate has not been scored: score it and keep the better of it and the best
            with torch.no_grad():
                s_last, _ = scales(drr, sim_fn, steps.poses()[0].detach())
                score = s_last if rows == N else s_last.mean(1, keepdim=True)
                keep = (score >= best_score).view(G, rows, *([1] * (steps.state.ndim - 2)))
                steps.state = torch.where(keep, steps.state, best_state)
        if level < len(scales.levels) - 1:
            active = torch.ones(G, dtype=torch.bool, device=device)  # a new scale starts every group again
    _sync(device)
    time_s = time.perf_counter() - t0
    T_end = steps.final(steps.state).double()
    with torch.no_grad():
        sim_last = logs.sims[-1] if logs.sims else sim0
        sim_end, img_end = scales(scales.full_drr, scales.sim_full, T_end.to(device).float())
    bone_factor = scales.fitted["factor"].view(G, N).double().cpu() if cfg.similarity.fit_bone else None
    status, reasons = judge_views(
        # (with fit_bone the channels add up to the plain render, which the 'left the volume' checks look at)
        T_end, sim_end, img_end.sum(1).view(G, N, H, W), sim0, detector, problem.volume.shape, problem.affine, checks
    )
    return RegistrationResult(
        T_world_from_cam=T_end.detach().cpu(),
        T_initial=T_init.detach().double().cpu(),
        similarity_initial=sim0.cpu().double(),
        similarity=sim_end.cpu().double(),
        similarity_last=sim_last.cpu().double(),
        status=status,
        reasons=reasons,
        iterations=[int(n) for n in done_its.cpu()],
        time_s=time_s,
        setup_s=setup_s,
        trajectory=logs.trajectory(G, N),
        bone_factor=bone_factor,
        engine=ran[0] if len(set(ran)) == 1 else ", ".join(ran),
        engine_timing=timing if engine != "loop" else None,
    )
