"""The optimisation loop (:func:`register_once`), its result (:class:`RegistrationResult`) and the checks that
flag a registration as failed."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import torch

from ..preprocess import check_image
from .config import RegisterConfig
from .graph import StaticLevel, resolve_engine
from .optim import LocalSteps, TiedSteps, adam_update
from .scales import Scales, TrajectoryLog
from .similarity import view_weights


@dataclass
class RegistrationResult:
    """Output of :func:`register` for ``G`` groups of ``N`` views.

    Attributes:
        T_world_from_cam: ``(G, N, 4, 4)`` float64 returned poses (mm).
        T_initial: ``(G, N, 4, 4)`` the starting poses.
        similarity_initial, similarity: ``(G, N)`` at the full resolution, at the start and at the returned poses.
        similarity_last: ``(G, N)`` of the last iteration (at its scale, before its update).
        status: per group, per view ``"ok"``, ``"warning"`` (registered, but implausibly: see
            :mod:`mvreg.register.checks`) or ``"failed"``; ``reasons`` the reasons (``""`` if ok).
        iterations: per group, the iterations run (early stopping may end a group sooner).
        time_s: optimisation wall time (device synchronised), ``setup_s`` the preparation before it.
        trajectory: ``{"iteration": (T,), "scale": (T,), "similarity": (T, G, N), "pose_iteration": (P,),
            "T_world_from_cam": (P, G, N, 4, 4), "lr_factor": (T, G)}`` tensors on the CPU (``lr_factor``: the
            schedule's factor, without the scale's ``scale_lr``); with restarts or global tracks, the first
            run's.
        restarts: ``None`` without restarts; else ``{"similarity": (R + 1, G, N), "T_world_from_cam":
            (R + 1, G, N, 4, 4), "chosen": (G, N)}``: every run's full-resolution similarity and pose (run 0 the
            first, from the given starts) and the run each returned pose comes from.
        global_search: ``None`` without the global stage (``cfg.global_candidates = 0``); else ``{"score_initial":
            (G, N), "score": (M, G, N), "T_world_from_cam": (M, G, N, 4, 4), "similarity": (M, G, N), "chosen":
            (G, N), "candidates": int, "time_s": float}``: the low-resolution scores of the starts and of the ``M``
            tracks' best candidates, those candidates' poses, the full-resolution similarity each track reached
            after the local stage, the track each view kept, the candidates scored per view and the search's time
            (s, included in ``time_s``).
        retries: ``None`` without retries (``cfg.retries = 0``); else ``{"retried": (R, G) bool,
            "similarity": (R + 1, G, N), "chosen": (G, N), "still_below": (G, N) bool}``: the groups
            each retry ran (those still below ``cfg.retry_below``), every run's full-resolution similarity
            (run 0 the first; NaN where a retry did not run), the run each returned pose comes from and the
            views below the threshold at the end (tied: by their group's mean; they are warnings:
            ``"low final similarity"``).
        bone_factor: ``None`` without ``fit_bone``; else ``(G, N)`` the bone factor fitted at the returned poses
            (relative to the config's ``bone_multiplier``).
        engine: what ran the iterations (``cfg.engine`` resolved): ``"loop"``, ``"static"``, ``"graph"``, or
            ``"static (CUDA graph capture failed: ...)"``; several scales that ran differently are listed.
        engine_timing: ``None`` for ``"loop"``; else ``{"capture_s", "launch_s", "call_s", "device_s",
            "iterations_launched"}``: warm-up and capture (s), host time issuing the iterations without
            synchronising (s), the host time of one iteration's launch or graph replay (s; the median of a scale's
            first 32, the largest over the scales), their device time by CUDA events (s; ``None`` on CPU) and how
            many were issued.
    """

    T_world_from_cam: torch.Tensor
    T_initial: torch.Tensor
    similarity_initial: torch.Tensor
    similarity: torch.Tensor
    similarity_last: torch.Tensor
    status: list[list[str]]
    reasons: list[list[str]]
    iterations: list[int]
    time_s: float
    setup_s: float
    trajectory: dict[str, torch.Tensor] = field(repr=False)
    restarts: dict[str, torch.Tensor] | None = field(default=None, repr=False)
    global_search: dict[str, Any] | None = field(default=None, repr=False)
    retries: dict[str, torch.Tensor] | None = field(default=None, repr=False)
    bone_factor: torch.Tensor | None = None
    engine: str = "loop"
    engine_timing: dict | None = field(default=None, repr=False)

    def group_json(self, g: int, names=None) -> dict[str, Any]:
        """One group's result as JSON-ready data (poses as nested lists, mm)."""
        N = self.T_world_from_cam.shape[1]
        names = names or [f"view{i}" for i in range(N)]
        tr = self.trajectory
        views = []
        for i in range(N):
            views.append(
                {
                    "name": names[i],
                    "status": self.status[g][i],
                    "reason": self.reasons[g][i],
                    "T_world_from_cam": self.T_world_from_cam[g, i].tolist(),
                    "T_world_from_cam_initial": self.T_initial[g, i].tolist(),
                    "similarity_initial": float(self.similarity_initial[g, i]),
                    "similarity": float(self.similarity[g, i]),
                    "similarity_last_iteration": float(self.similarity_last[g, i]),
                }
            )
        if self.bone_factor is not None:
            for i, view in enumerate(views):
                view["bone_factor"] = float(self.bone_factor[g, i])
        if self.restarts is not None:
            for i, view in enumerate(views):
                view["restarts"] = {
                    "chosen_run": int(self.restarts["chosen"][g, i]),
                    "similarity_per_run": self.restarts["similarity"][:, g, i].tolist(),
                }
        if self.retries is not None:
            for i, view in enumerate(views):
                sims = self.retries["similarity"][:, g, i].tolist()
                view["retries"] = {
                    "chosen_run": int(self.retries["chosen"][g, i]),
                    "similarity_per_run": [None if math.isnan(x) else x for x in sims],
                    "still_below_threshold": bool(self.retries["still_below"][g, i]),
                }
        if self.global_search is not None:
            gs = self.global_search
            for i, view in enumerate(views):
                view["global_search"] = {
                    "score_initial": float(gs["score_initial"][g, i]),
                    "score_per_track": gs["score"][:, g, i].tolist(),
                    "similarity_per_track": gs["similarity"][:, g, i].tolist(),
                    "chosen_track": int(gs["chosen"][g, i]),
                    "candidates": int(gs["candidates"]),
                }
        return {
            "status": next((s for s in ("failed", "warning") if s in self.status[g]), "ok"),
            "iterations": self.iterations[g],
            "time_s": self.time_s,
            "setup_s": self.setup_s,
            "views": views,
            "trajectory": {
                "iteration": tr["iteration"].tolist(),
                "scale": tr["scale"].tolist(),
                "similarity": tr["similarity"][:, g].tolist(),
                "lr_factor": tr["lr_factor"][:, g].tolist(),
                "pose_iteration": tr["pose_iteration"].tolist(),
                "T_world_from_cam": [[T.tolist() for T in step] for step in tr["T_world_from_cam"][:, g]],
            },
        }


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def pose_problems(
    T: torch.Tensor, image: torch.Tensor, detector, K: torch.Tensor, shape, affine
) -> list[str]:
    """Why a view's pose left the volume (an empty list if it did not): ``T (4, 4)``, its DRR ``(H, W)``.

    Failures: a non-finite pose, the source inside the CT's box, the whole CT box behind the source or
    projecting entirely off the detector, an empty DRR. (The CT *centre* may legitimately project off a small
    detector: only losing the whole CT counts.)"""
    if not torch.isfinite(T).all():
        return ["the pose is not finite"]
    affine = torch.as_tensor(affine, dtype=torch.float64).cpu()
    T = T.double().cpu()
    problems = []
    src = T[:3, 3]
    index_from_world = torch.linalg.inv(affine)
    idx = index_from_world[:3, :3] @ src + index_from_world[:3, 3]
    if all(-0.5 <= float(idx[a]) < shape[a] - 0.5 for a in range(3)):
        problems.append("the source lies inside the CT")
    corners = torch.tensor(
        [
            [i, j, k]
            for i in (-0.5, shape[0] - 0.5)
            for j in (-0.5, shape[1] - 0.5)
            for k in (-0.5, shape[2] - 0.5)
        ],
        dtype=torch.float64,
    )
    world = corners @ affine[:3, :3].T + affine[:3, 3]
    cam = (world - src) @ T[:3, :3]  # Rᵀ (p − s), row form
    front = cam[:, 2] > 1e-6
    if not bool(front.any()):
        problems.append("the CT lies behind the source")
    else:
        # corners behind the source make the projected box unbounded: only a box wholly in front is tested
        if bool(front.all()):
            uvw = cam @ K.double().cpu().T
            uv = uvw[:, :2] / uvw[:, 2:]
            lo, hi = uv.min(0).values, uv.max(0).values
            if hi[0] < -0.5 or lo[0] > detector.width - 0.5 or hi[1] < -0.5 or lo[1] > detector.height - 0.5:
                problems.append("the CT projects entirely outside the detector")
    if not float(image.max()) > 0:
        problems.append("the DRR is empty (no ray meets the CT)")
    return problems


def judge_views(T_end, sim_end, img_end, sim0, detector, shape, affine, cfg) -> tuple[list, list]:
    """Per view ``"ok"`` / ``"failed"`` and the reasons: poses ``(G, N, 4, 4)``, full-resolution similarities
    ``(G, N)`` at the end and at the start, DRRs ``(G, N, H, W)`` at the end."""
    status, reasons = [], []
    G, N = sim_end.shape
    for g in range(G):
        row_s, row_r = [], []
        for i in range(N):
            problems = pose_problems(T_end[g, i], img_end[g, i], detector, detector.K, tuple(shape), affine)
            if not problems and float(sim_end[g, i]) < float(sim0[g, i]) - cfg.fail_drop:
                problems.append(
                    f"the similarity fell from {float(sim0[g, i]):.4f} to {float(sim_end[g, i]):.4f}"
                )
            row_s.append("failed" if problems else "ok")
            row_r.append("; ".join(problems))
        status.append(row_s)
        reasons.append(row_r)
    return status, reasons


def _checked_targets(targets, detector, model, device) -> torch.Tensor:
    """The X-rays ``(G, N, 1, H, W)`` checked against their detector and the pose model, as ``(G·N, 1, H, W)``
    float32 on ``device``."""
    if targets.ndim != 5 or targets.shape[2] != 1:
        raise ValueError(f"targets must be (G, N, 1, H, W), got {tuple(targets.shape)}")
    G, N, _, H, W = targets.shape
    if (H, W) != (detector.height, detector.width):
        raise ValueError(
            f"the images are {H}x{W} pixels but their detector is {detector.height}x{detector.width}"
        )
    if model.shape != (G, N):
        raise ValueError(f"the pose model has {model.shape} groups x views, the targets {(G, N)}")
    return check_image(targets.to(device).float(), "X-ray").reshape(G * N, 1, H, W)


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


def register_once(
    volume, affine, detector, targets, model, cfg, *, method: str, progress, bone
) -> RegistrationResult:
    """One optimisation from ``model``'s starts: :func:`mvreg.register.register` without restarts (whose
    docstring gives the arguments)."""
    t_setup = time.perf_counter()
    device = volume.device
    G, N = model.shape
    H, W = detector.height, detector.width
    targets = _checked_targets(targets, detector, model, device)
    T_init = model.initial_poses()
    steps = LocalSteps(T_init, model.center, device) if model.center is not None else TiedSteps(model, device)
    lr = torch.tensor([cfg.lr_rot] * 3 + [cfg.lr_trans] * 3, device=device, dtype=torch.float64)
    scales = Scales(volume, affine, detector, targets, cfg, method, bone, G, N)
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
        T_end, sim_end, img_end.sum(1).view(G, N, H, W), sim0, detector, volume.shape, affine, cfg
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


def registration_bone(scene) -> torch.Tensor:
    """``(X, Y, Z)`` bool: the voxels ``--fit-bone`` treats as bone (above 350 HU, the threshold of both
    intensity models)."""
    from ..scene import BONE_HU

    return scene.hu > BONE_HU


def registration_volume(scene, cfg: RegisterConfig) -> torch.Tensor:
    """The ``(X, Y, Z)`` volume the registration DRRs integrate: the scene's CT (HU) converted by
    ``cfg.intensity`` with ``cfg.bone_multiplier``, on the scene's device; zero outside the scene's structure
    mask when it has one (``--mask`` / ``--labels``)."""
    from ..scene import intensity_volume

    volume = intensity_volume(scene.hu, cfg.intensity, cfg.bone_multiplier)
    structure = scene.contrast.structure
    return volume if structure is None else volume * structure
