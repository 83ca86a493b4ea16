"""The local stage: one coarse-to-fine optimisation of the poses from a pose model's starts
(:func:`run_local`), driven by the host (``engine="loop"``) or as a static-state program
(:mod:`.static_level`)."""

from __future__ import annotations

import time

import torch

from .optim import LocalSteps, TiedSteps, adam_update
from .result import RegistrationResult, judge_views
from .scales import Scales, TrajectoryLog
from .similarity import view_weights
from .static_level import StaticLevel, resolve_engine


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _static_level(prog, factor, logs: TrajectoryLog, timing: dict, global_it: int, cfg, device) -> int:
    """Log the iterations a static-state program executed for one scale and its timings; returns the next
    global iteration."""
    n_exec = prog.executed()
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


def run_local(problem, model, cfg, progress=None) -> RegistrationResult:
    """One optimisation of ``problem`` (a :class:`~.problem.RegistrationProblem`) from ``model``'s starts by
    ``cfg``'s local stage (its iterations, scales, optimiser, schedule, similarity and engine): the local stage
    of :func:`mvreg.register.register`, whose docstring gives the arguments."""
    t_setup = time.perf_counter()
    device = problem.device
    G, N = model.shape
    detector = problem.detector
    H, W = detector.height, detector.width
    targets = problem.checked_targets(model)
    T_init = model.initial_poses()
    steps = LocalSteps(T_init, model.center, device) if model.center is not None else TiedSteps(model, device)
    lr = torch.tensor([cfg.lr_rot] * 3 + [cfg.lr_trans] * 3, device=device, dtype=torch.float64)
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
    moments = None  # Adam's (m, v, steps taken) carried from one scale to the next with cfg.carry_moments
    for level, ((drr, sim_fn, n_it, factor), lr_factor) in enumerate(zip(scales.levels, cfg.lr_per_scale())):
        lr_level = lr * lr_factor
        carried = moments if cfg.carry_moments else None
        if engine != "loop":
            prog = StaticLevel(
                steps, lambda T, d=drr, f=sim_fn: scales(d, f, T)[0], cfg, lr_level, n_it, G, N, active,
                done_its, moments=carried,
            )
            ran.append(prog.run(engine))
            steps.state = prog.state
            active, done_its, best_score, best_state = prog.active, prog.done_its, prog.best_score, prog.best_state
            start_it = global_it
            global_it = _static_level(prog, factor, logs, timing, global_it, cfg, device)
            moments = (prog.m, prog.v, prog.t0 + global_it - start_it)  # the steps the scale executed
            if progress is not None and global_it > start_it:
                progress(global_it, total_its, logs.sims[-1])
        else:
            ran.append("loop")
            state_out = _host_level(
                steps, drr, sim_fn, n_it, factor, scales, cfg, lr_level, G, N, rows, active, done_its,
                logs.lists(), global_it, total_its, progress, carried,
            )  # fmt: skip
            active, done_its, best_score, best_state, global_it, moments = state_out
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
    bone_factor = scales.fitted["factor"].view(G, N).double().cpu() if cfg.fit_bone else None
    status, reasons = judge_views(
        # (with --fit-bone the channels add up to the plain render, which the 'left the volume' checks look at)
        T_end, sim_end, img_end.sum(1).view(G, N, H, W), sim0, detector, problem.volume.shape, problem.affine, cfg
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


def _host_level(
    steps, drr, sim_fn, n_it, factor, similarity, cfg, lr, G, N, rows, active, done_its, logs, global_it,
    total_its, progress, moments=None,
):
    """One scale's iterations driven by the host (``engine="loop"``): returns ``(active, done_its, best_score,
    best_state, global_it, moments)`` and appends to the trajectory ``logs`` (sims, lr factors, iterations,
    scales, poses, pose iterations). ``moments``: Adam's ``(m, v, steps taken)`` to continue from (``None``: a
    fresh Adam); the returned ones are this scale's at its end."""
    sims, lr_log, its, scale_log, pose_log, pose_its = logs
    device = steps.state.device
    # Every scale starts a fresh schedule and plateau counters, as xvr does, and, unless its moments are
    # carried over (cfg.carry_moments), a fresh Adam.
    if moments is None:
        m = torch.zeros(steps.shape, dtype=torch.float64, device=device)
        v, t0 = torch.zeros_like(m), 0
    else:
        m, v, t0 = moments[0].clone(), moments[1].clone(), int(moments[2])
    lr_scale = torch.ones(G, dtype=torch.float64, device=device)
    plateau_best = torch.full((G,), float("inf"), device=device)
    plateau_bad = torch.zeros(G, device=device)
    plateaus = torch.zeros(G, device=device)
    best_score = torch.full((G, rows), -float("inf"), device=device)
    best_state = steps.state.clone()
    for it in range(n_it):
        T, leaf = steps.poses()
        sim, _ = similarity(drr, sim_fn, T)
        weights = view_weights(sim.detach(), cfg.weighting, cfg.worst_weight)
        loss_g = (weights * (1 - sim)).sum(1)
        grad = steps.grad(loss_g.sum(), leaf)
        with torch.no_grad():
            s = sim.detach()
            score = s if rows == N else s.mean(1, keepdim=True)
            better = (score > best_score) & active[:, None]
            best_score = torch.where(better, score, best_score)
            mask = better.view(G, rows, *([1] * (steps.state.ndim - 2)))
            best_state = torch.where(mask, steps.state, best_state)
            factor_it = lr_scale
            if cfg.schedule == "step":
                factor_it = lr_scale * cfg.step_gamma ** (it // cfg.step_size)
            delta = torch.zeros_like(m)
            adam_update(
                delta,
                grad.double(),
                m,
                v,
                t0 + it + 1,
                lr * factor_it.view(G, 1, 1),
                active=active.view(G, 1, 1),
            )
            steps.apply(delta)  # delta = −lr · m̂ / (√v̂ + eps): the descent step
            done_its += active.long()
            held = ~active  # groups that no longer move (they took a zero step)
            if cfg.schedule == "plateau":
                lv = loss_g.detach()
                improved = lv < plateau_best - cfg.plateau_threshold * plateau_best.abs().clamp_max(1e30)
                plateau_best = torch.where(improved & active, lv, plateau_best)
                plateau_bad = torch.where(
                    improved | ~active, torch.zeros_like(plateau_bad), plateau_bad + 1
                )
                hit = plateau_bad > cfg.plateau_patience
                lr_scale = torch.where(hit, lr_scale * cfg.plateau_factor, lr_scale)
                plateaus = plateaus + hit.float()
                plateau_bad = torch.where(hit, torch.zeros_like(plateau_bad), plateau_bad)
                active = active & (plateaus < cfg.max_plateaus)
            sims.append(s)
            lr_log.append(factor_it)
            its.append(global_it)
            scale_log.append(factor)
            if global_it % cfg.trajectory_every == 0:
                pose_log.append(T.detach())
                pose_its.append(global_it)
        global_it += 1
        if progress is not None:
            progress(global_it, total_its, s)
        if (it + 1) % cfg.check_every == 0 or it == n_it - 1:
            finite = torch.isfinite(steps.state).flatten(1).all(1)
            back = ~finite | held
            if bool(back.any()):
                # a diverged group, or one stopped early: back to its best iterate of the scale (and stopped)
                keep = (~back).view(G, *([1] * (steps.state.ndim - 1)))
                steps.state = torch.where(keep, steps.state, best_state)
                active = active & finite
            if not bool(active.any()):
                break
    # every scale has at least one iteration (RegisterConfig checks), so ``it`` is the last one executed
    return active, done_its, best_score, best_state, global_it, (m, v, t0 + it + 1)
