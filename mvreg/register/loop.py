"""The optimisation loop (:func:`register`), its result (:class:`RegistrationResult`) and the checks that flag
a registration as failed."""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Any

import torch

from ..preprocess import border_mask, check_image, resize, resize_detector
from .config import RegisterConfig
from .optim import _LocalSteps, _TiedSteps, adam_update
from .poses import PoseModel
from .similarity import similarity_target, view_weights


@dataclass
class RegistrationResult:
    """Output of :func:`register` for ``G`` groups of ``N`` views.

    Attributes:
        T_world_from_cam: ``(G, N, 4, 4)`` float64 returned poses (mm).
        T_initial: ``(G, N, 4, 4)`` the starting poses.
        similarity_initial, similarity: ``(G, N)`` at the full resolution, at the start and at the returned poses.
        similarity_last: ``(G, N)`` of the last iteration (at its scale, before its update).
        status: per group, per view ``"ok"`` or ``"failed"``; ``reasons`` the failure reasons (``""`` if ok).
        iterations: per group, the iterations run (early stopping may end a group sooner).
        time_s: optimisation wall time (device synchronised), ``setup_s`` the preparation before it.
        trajectory: ``{"iteration": (T,), "scale": (T,), "similarity": (T, G, N), "pose_iteration": (P,),
            "T_world_from_cam": (P, G, N, 4, 4), "lr_factor": (T, G)}`` tensors on the CPU; with restarts, the
            first run's.
        restarts: ``None`` without restarts; else ``{"similarity": (R + 1, G, N), "T_world_from_cam":
            (R + 1, G, N, 4, 4), "chosen": (G, N)}``: every run's full-resolution similarity and pose (run 0 the
            first, from the given starts) and the run each returned pose comes from.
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
        if self.restarts is not None:
            for i, view in enumerate(views):
                view["restarts"] = {
                    "chosen_run": int(self.restarts["chosen"][g, i]),
                    "similarity_per_run": self.restarts["similarity"][:, g, i].tolist(),
                }
        return {
            "status": "ok" if all(s == "ok" for s in self.status[g]) else "failed",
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


def _volume_box(shape, affine: torch.Tensor):
    """Centre (3,) and the world → index map of a volume, for the 'left the volume' checks."""
    affine = torch.as_tensor(affine, dtype=torch.float64).cpu()
    idx = torch.tensor([(n - 1) / 2 for n in shape] + [1.0], dtype=torch.float64)
    return (affine @ idx)[:3], torch.linalg.inv(affine)


def _pose_problems(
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


def _judge(T_end, sim_end, img_end, sim0, detector, shape, affine, cfg) -> tuple[list, list]:
    """Per view ``"ok"`` / ``"failed"`` and the reasons: poses ``(G, N, 4, 4)``, full-resolution similarities
    ``(G, N)`` at the end and at the start, DRRs ``(G, N, H, W)`` at the end."""
    status, reasons = [], []
    G, N = sim_end.shape
    for g in range(G):
        row_s, row_r = [], []
        for i in range(N):
            problems = _pose_problems(T_end[g, i], img_end[g, i], detector, detector.K, tuple(shape), affine)
            if not problems and float(sim_end[g, i]) < float(sim0[g, i]) - cfg.fail_drop:
                problems.append(
                    f"the similarity fell from {float(sim0[g, i]):.4f} to {float(sim_end[g, i]):.4f}"
                )
            row_s.append("failed" if problems else "ok")
            row_r.append("; ".join(problems))
        status.append(row_s)
        reasons.append(row_r)
    return status, reasons


def register(
    volume: torch.Tensor,
    affine: torch.Tensor,
    detector,
    targets: torch.Tensor,
    model: PoseModel,
    cfg: RegisterConfig | None = None,
    *,
    method: str = "siddon",
    progress=None,
) -> RegistrationResult:
    """Fine registration of ``G`` groups of ``N`` views.

    Args:
        volume: ``(X, Y, Z)`` what the DRR integrates (e.g. ``ContrastVolume(hu, "diffdrr")(2.5)``), on the device
            the optimisation runs on.
        affine: ``(4, 4)`` voxel → world (mm).
        detector: the ``warp_drr.Detector`` of every target image (all views share it).
        targets: ``(G, N, 1, H, W)`` fixed X-rays in the line-integral domain (any scale: NCC is affine-invariant).
        model: the :class:`PoseModel` (initial poses and parametrisation). An independent model
            (:meth:`PoseModel.independent`) is optimised by the analytic tangent-space step (``_LocalSteps``);
            tied models by autograd.
        cfg: :class:`RegisterConfig` (default: the paper's).
        method: renderer, ``"siddon"`` or ``"trilinear"``.
        progress: ``None``, or a callable ``progress(done, total, similarity)`` called after every iteration
            with the iterations done, their planned total and the ``(G, N)`` similarities of that iteration
            (e.g. :class:`mvreg._cli.Progress`, which prints a line now and then on a terminal).

    Returns:
        :class:`RegistrationResult`.

    Raises:
        ValueError: targets of the wrong shape, with NaN / Inf or constant images, or a size that disagrees with
            the detector.

    With ``cfg.restarts = R > 0`` the first run is followed by ``R`` more from its result perturbed by
    ``N(0, restart_rot_deg²)`` / ``N(0, restart_trans_mm²)`` per twist component (all ``R × G`` groups in one
    batch), and each view (each group, for tied models) keeps the run with the highest full-resolution
    similarity: the similarity alone decides, never the truth.
    """
    cfg = RegisterConfig() if cfg is None else cfg
    first = _register_once(volume, affine, detector, targets, model, cfg, method=method, progress=progress)
    if cfg.restarts == 0:
        return first
    return _restart(first, volume, affine, detector, targets, model, cfg, method, progress)


def _restart_model(first: RegistrationResult, model: PoseModel, cfg: RegisterConfig) -> PoseModel:
    """The ``R · G`` groups of the restarts (run-major: group ``r · G + g``), started around ``first``'s poses."""
    R = cfg.restarts
    G, N = model.shape
    gen = torch.Generator().manual_seed(cfg.restart_seed)
    std = torch.tensor(
        [math.radians(cfg.restart_rot_deg)] * 3 + [cfg.restart_trans_mm] * 3, dtype=torch.float64
    )
    T1 = first.T_world_from_cam.double()
    if model.center is not None:
        noise = torch.randn(R * G * N, 6, generator=gen, dtype=torch.float64) * std
        around = PoseModel.independent(T1.repeat(R, 1, 1, 1).reshape(1, R * G * N, 4, 4), model.center.cpu())
        starts = around.poses(noise[None]).reshape(R * G, N, 4, 4)
        return PoseModel.independent(starts, model.center.cpu())
    A, B, d = (t.double().cpu() for t in (model.A, model.B, model.offsets))
    x1 = PoseModel.tied_from_poses(T1, A, B, d).x0  # the first run's shared twist, (G, 1, 6)
    noise = torch.randn(R * G, 1, 6, generator=gen, dtype=torch.float64) * std
    rep = (R, 1, 1, 1)
    return PoseModel(
        A=A.repeat(rep), B=B.repeat(rep), offsets=d.repeat(R, 1, 1), x0=x1.repeat(R, 1, 1) + noise
    )


def _restart(first, volume, affine, detector, targets, model, cfg, method, progress) -> RegistrationResult:
    """Run the restarts of :func:`register` and keep, per view (per group when tied), the best run."""
    import warp_drr

    R = cfg.restarts
    G, N = model.shape
    once = dataclasses.replace(cfg, restarts=0)
    rest = _register_once(
        volume, affine, detector, targets.repeat(R, 1, 1, 1, 1), _restart_model(first, model, cfg), once,
        method=method, progress=progress,
    )  # fmt: skip
    sims = torch.cat([first.similarity[None], rest.similarity.view(R, G, N)])
    poses = torch.cat([first.T_world_from_cam[None].double(), rest.T_world_from_cam.view(R, G, N, 4, 4)])
    last = torch.cat([first.similarity_last[None], rest.similarity_last.view(R, G, N)])
    score = sims if model.center is not None else sims.mean(2, keepdim=True).expand(-1, -1, N)
    chosen = score.argmax(0)  # (G, N): the first run wins ties
    pick = chosen[None, ..., None, None].expand(1, G, N, 4, 4)
    T_end = poses.gather(0, pick)[0]
    sim_end = sims.gather(0, chosen[None])[0]
    H, W = targets.shape[-2:]
    with torch.no_grad():
        drr = warp_drr.DRR(volume, affine, detector, method=method, check=False)
        img_end = drr(T_end.reshape(G * N, 4, 4).to(volume.device).float()).view(G, N, H, W)
    status, reasons = _judge(
        T_end, sim_end, img_end, first.similarity_initial, detector, volume.shape, affine, cfg
    )
    its = torch.tensor(rest.iterations).view(R, G).sum(0)
    return RegistrationResult(
        T_world_from_cam=T_end,
        T_initial=first.T_initial,
        similarity_initial=first.similarity_initial,
        similarity=sim_end,
        similarity_last=last.gather(0, chosen[None])[0],
        status=status,
        reasons=reasons,
        iterations=[int(a) + int(b) for a, b in zip(first.iterations, its)],
        time_s=first.time_s + rest.time_s,
        setup_s=first.setup_s + rest.setup_s,
        trajectory=first.trajectory,
        restarts={"similarity": sims, "T_world_from_cam": poses, "chosen": chosen},
    )


def _register_once(volume, affine, detector, targets, model, cfg, *, method, progress) -> RegistrationResult:
    """One optimisation from ``model``'s starts (:func:`register` without restarts)."""
    import warp_drr

    t_setup = time.perf_counter()
    device = volume.device
    if targets.ndim != 5 or targets.shape[2] != 1:
        raise ValueError(f"targets must be (G, N, 1, H, W), got {tuple(targets.shape)}")
    G, N, _, H, W = targets.shape
    if (H, W) != (detector.height, detector.width):
        raise ValueError(
            f"the images are {H}x{W} pixels but their detector is {detector.height}x{detector.width}"
        )
    if model.shape != (G, N):
        raise ValueError(f"the pose model has {model.shape} groups x views, the targets {(G, N)}")
    targets = check_image(targets.to(device).float(), "X-ray").reshape(G * N, 1, H, W)
    T_init = model.initial_poses()
    if model.center is not None:
        steps = _LocalSteps(T_init, model.center, device)
    else:
        steps = _TiedSteps(model, device)
    lr = torch.tensor([cfg.lr_rot] * 3 + [cfg.lr_trans] * 3, device=device, dtype=torch.float64)
    full_drr = warp_drr.DRR(volume, affine, detector, method=method, check=False)

    def mask(h, w):
        return border_mask(h, w, cfg.border, device) if cfg.border > 0 else None

    sim_full = similarity_target(targets, cfg.similarity, cfg.patch_size, cfg.patch_weight, mask(H, W))

    def similarity(drr, sim_fn, T):
        img = drr(T.reshape(G * N, 4, 4))
        return sim_fn(img).view(G, N), img

    with torch.no_grad():
        sim0, _ = similarity(full_drr, sim_full, steps.poses()[0].detach())
    levels = []
    for factor, n_it in zip(cfg.scales, cfg.iterations_per_scale()):
        if factor == 1:
            levels.append((full_drr, sim_full, n_it, factor))
            continue
        h, w = max(2, round(H / factor)), max(2, round(W / factor))
        det_s = resize_detector(detector, h, w)
        drr_s = warp_drr.DRR(volume, affine, det_s, method=method, check=False)
        # the patch window scales with the image (13 px at full size → 7 at half size), at least 3 px
        patch = max(3, min(round(cfg.patch_size / factor), h, w))
        sim_s = similarity_target(
            resize(targets, (h, w)), cfg.similarity, patch, cfg.patch_weight, mask(h, w)
        )
        levels.append((drr_s, sim_s, n_it, factor))

    rows = steps.shape[1]
    sims, lr_log, its, scale_log, pose_log, pose_its = [], [], [], [], [], []
    active = torch.ones(G, dtype=torch.bool, device=device)
    done_its = torch.zeros(G, dtype=torch.long, device=device)
    _sync(device)
    setup_s = time.perf_counter() - t_setup
    t0 = time.perf_counter()
    global_it = 0
    total_its = sum(n for *_, n, _ in levels)
    for level, (drr, sim_fn, n_it, factor) in enumerate(levels):
        # Every scale starts a fresh optimiser (moments, schedule, plateau counters), as xvr does.
        m = torch.zeros(steps.shape, dtype=torch.float64, device=device)
        v = torch.zeros_like(m)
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
                    it + 1,
                    lr * factor_it.view(G, 1, 1),
                    active=active.view(G, 1, 1),
                )
                steps.apply(delta)  # delta = −lr · m̂ / (√v̂ + eps): the descent step
                done_its += active.long()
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
                if not bool(finite.all()):
                    # a diverged group: back to its best iterate, and stop it
                    keep = finite.view(G, *([1] * (steps.state.ndim - 1)))
                    steps.state = torch.where(keep, steps.state, best_state)
                    active = active & finite
                if not bool(active.any()):
                    break
        if cfg.return_best and level == len(levels) - 1:
            # the last iterate has not been scored: score it and keep the better of it and the best
            with torch.no_grad():
                s_last, _ = similarity(drr, sim_fn, steps.poses()[0].detach())
                score = s_last if rows == N else s_last.mean(1, keepdim=True)
                keep = (score >= best_score).view(G, rows, *([1] * (steps.state.ndim - 2)))
                steps.state = torch.where(keep, steps.state, best_state)
        if level < len(levels) - 1:
            active = torch.ones(G, dtype=torch.bool, device=device)  # a new scale starts every group again
    _sync(device)
    time_s = time.perf_counter() - t0
    T_end = steps.final(steps.state).double()
    with torch.no_grad():
        sim_last = sims[-1] if sims else sim0
        sim_end, img_end = similarity(full_drr, sim_full, T_end.to(device).float())
    status, reasons = _judge(
        T_end, sim_end, img_end.view(G, N, H, W), sim0, detector, volume.shape, affine, cfg
    )
    traj = {
        "iteration": torch.tensor(its, dtype=torch.long),
        "scale": torch.tensor(scale_log, dtype=torch.long),
        "similarity": torch.stack(sims).cpu().double() if sims else torch.empty(0, G, N),
        "lr_factor": torch.stack(lr_log).cpu().double() if lr_log else torch.empty(0, G),
        "pose_iteration": torch.tensor(pose_its, dtype=torch.long),
        "T_world_from_cam": torch.stack(pose_log).cpu().double() if pose_log else torch.empty(0, G, N, 4, 4),
    }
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
        trajectory=traj,
    )


def registration_volume(scene, cfg: RegisterConfig) -> torch.Tensor:
    """The ``(X, Y, Z)`` volume the registration DRRs integrate: the scene's CT (HU) converted by
    ``cfg.intensity`` with ``cfg.bone_multiplier``, on the scene's device; zero outside the scene's structure
    mask when it has one (``--mask`` / ``--labels``)."""
    from ..scene import intensity_volume

    volume = intensity_volume(scene.hu, cfg.intensity, cfg.bone_multiplier)
    structure = scene.contrast.structure
    return volume if structure is None else volume * structure
