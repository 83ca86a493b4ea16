"""The public :func:`register`: one run of the optimisation loop, then the restarts that ``cfg.restarts`` asks
for, each view keeping its best run."""

from __future__ import annotations

import dataclasses
import math

import torch

from .checks import warn_implausible
from .config import RegisterConfig
from .global_search import CandidateScorer, global_search
from .loop import RegistrationResult, judge_views, register_once
from .scales import bone_labels
from .poses import PoseModel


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
    bone: torch.Tensor | None = None,
) -> RegistrationResult:
    """Fine registration of ``G`` groups of ``N`` views.

    Args:
        volume: ``(X, Y, Z)`` what the DRR integrates (e.g. ``ContrastVolume(hu, "diffdrr")(2.5)``), on the device
            the optimisation runs on.
        affine: ``(4, 4)`` voxel → world (mm).
        detector: the ``warp_drr.Detector`` of every target image (all views share it).
        targets: ``(G, N, 1, H, W)`` fixed X-rays in the line-integral domain (any scale: NCC is affine-invariant).
        model: the :class:`PoseModel` (initial poses and parametrisation). An independent model
            (:meth:`PoseModel.independent`) is optimised by the analytic tangent-space step (``LocalSteps``);
            tied models by autograd.
        cfg: :class:`RegisterConfig` (default: the paper's).
        method: renderer, ``"siddon"`` or ``"trilinear"``.
        progress: ``None``, or a callable ``progress(done, total, similarity)`` called after every iteration
            with the iterations done, their planned total and the ``(G, N)`` similarities of that iteration
            (e.g. :class:`mvreg._cli.Progress`, which prints a line now and then on a terminal).
        bone: ``(X, Y, Z)`` bool, the bone voxels (:func:`registration_bone`); needed by ``cfg.fit_bone`` only.

    Returns:
        :class:`RegistrationResult`.

    Raises:
        ValueError: targets of the wrong shape, with NaN / Inf or constant images, or a size that disagrees with
            the detector.

    With ``cfg.restarts = R > 0`` the first run is followed by ``R`` more from its result perturbed by
    ``N(0, restart_rot_deg²)`` / ``N(0, restart_trans_mm²)`` per twist component (all ``R × G`` groups in one
    batch), and each view (each group, for tied models) keeps the run with the highest full-resolution
    similarity: the similarity alone decides, never the truth.

    With ``cfg.global_candidates = K > 0`` a global stage comes first (:mod:`mvreg.register.global_search`): ``K``
    candidate poses per view and round around the starts, scored in one batched low-resolution render; the local
    stage then runs from its tracks' best (``cfg.global_keep``, times ``cfg.global_grid_keep`` with a
    translation grid; one batch), each view keeping the best by full-resolution similarity
    (``result.global_search`` lists them). The restarts, if any, follow from that result.

    With ``cfg.retries = R > 0`` the groups whose similarity is still below ``cfg.retry_below`` run both
    stages again from the given starts, the global stage re-seeded and widened, up to ``R`` times
    (:func:`_retry`; ``result.retries`` lists the runs); the views of a group still below it after them are
    warnings (:func:`warn_low_similarity`).
    """
    cfg = RegisterConfig() if cfg is None else cfg
    kw = {"method": method, "progress": progress, "bone": bone}
    if cfg.global_candidates:
        first = _global_then_local(volume, affine, detector, targets, model, cfg, kw)
    else:
        first = register_once(volume, affine, detector, targets, model, cfg, **kw)
    res = first if cfg.restarts == 0 else _restart(first, volume, affine, detector, targets, model, cfg, kw)
    if cfg.retries:
        res = _retry(res, volume, affine, detector, targets, model, cfg, kw)
    warn_implausible(
        res.status, res.reasons, res.T_initial, res.T_world_from_cam, volume.shape, affine, detector, cfg
    )
    if cfg.retries:
        warn_low_similarity(res, model.center is None, cfg)
    return res


def _global_then_local(volume, affine, detector, targets, model, cfg, kw) -> RegistrationResult:
    """The global stage (:func:`global_search`), then the local stage from each of its ``M`` tracks' starts (all
    ``M · G`` groups in one batch), each view keeping the track of highest full-resolution similarity; the result
    is reported against the given starts (``T_initial``, ``similarity_initial``)."""
    G, N = model.shape
    found = global_search(volume, affine, detector, targets, model, cfg, method=kw["method"], bone=kw["bone"])
    M = found.score.shape[0]  # the tracks: global_keep, times global_grid_keep with the grid
    once = dataclasses.replace(cfg, restarts=0, global_candidates=0, global_grid=0, retries=0, retry_grid=0)
    runs = register_once(volume, affine, detector, targets.repeat(M, 1, 1, 1, 1), found.model, once, **kw)
    labels = bone_labels(kw["bone"], volume) if cfg.fit_bone else None
    full = CandidateScorer(volume, affine, detector, targets.reshape(G * N, *targets.shape[2:]).to(volume.device).float(),
                   cfg, 1, kw["method"], labels)  # fmt: skip
    T0 = model.initial_poses().double().cpu()
    sim0 = full(T0.reshape(1, G * N, 4, 4)).view(G, N)
    res = _best_of(
        [(runs, M)], volume, affine, detector, targets, model, cfg, kw, T_initial=T0, sim0=sim0, record="global"
    )
    res.time_s += found.time_s
    res.global_search = {
        "score_initial": found.score_initial,
        "score": found.score,
        "T_world_from_cam": found.T_world_from_cam,
        "chosen": res.global_search["chosen"],
        "similarity": res.global_search["similarity"],
        "candidates": found.candidates,
        "time_s": found.time_s,
    }
    return res


def group_score(similarity: torch.Tensor, tied: bool) -> torch.Tensor:
    """``(G,)`` float64: what a retry judges a group by, from its ``(G, N)`` similarities — the mean over its
    views when they are tied (they move together), else its lowest view."""
    s = similarity.double()
    return s.mean(1) if tied else s.min(1).values


def retry_groups(similarity: torch.Tensor, tied: bool, below: float) -> torch.Tensor:
    """``(G,)`` bool: the groups a retry runs again, those whose :func:`group_score` is below ``below``; a
    non-finite similarity always counts as below."""
    return _below(group_score(similarity, tied), below)


def _below(score: torch.Tensor, below: float) -> torch.Tensor:
    """Where ``score`` is below ``below`` or not finite."""
    return ~(torch.isfinite(score) & (score >= below))


def warn_low_similarity(res: RegistrationResult, tied: bool, cfg: RegisterConfig) -> None:
    """After the retries: the views still below ``cfg.retry_below`` that did not fail become ``"warning"``s
    whose reason starts ``"low final similarity"`` (in place) — every view of a tied group below it (they
    share one pose), else each view below it by its own similarity; ``res.retries["still_below"]`` the
    ``(G, N)`` bool of those views. On the simulated X-rays of docs/results.md such pairs were mostly gross
    failures, which nothing else flags: their similarity had risen from the start."""
    sim = res.similarity.cpu().double()
    G, N = sim.shape
    score = group_score(sim, tied)[:, None].expand(G, N) if tied else sim
    low = _below(score, cfg.retry_below)
    res.retries["still_below"] = low
    what = "the mean of its tied views" if tied else "this view"
    for g, i in low.nonzero().tolist():
        if res.status[g][i] != "failed":
            s = float(score[g, i])
            why = (
                f"low final similarity: {s:.3f} ({what}) is still below retry_below = {cfg.retry_below:g} "
                f"after {cfg.retries} retries; likely a local optimum, check the overlay"
            )
            res.status[g][i] = "warning"
            res.reasons[g][i] = f"{res.reasons[g][i]}; {why}" if res.reasons[g][i] else why


def _retry(res, volume, affine, detector, targets, model, cfg, kw) -> RegistrationResult:
    """Up to ``cfg.retries`` more global + local runs of the groups still below ``cfg.retry_below``: retry
    ``k`` from the given starts, its global stage seeded ``global_seed + k`` at ``retry_widen ** k`` × the
    spread (after ``cfg.retry_grid``'s translation grid where one is set); the better run by similarity is
    kept after each (:func:`choose_runs`). A group's retries do not
    depend on which other groups are retried with it (the global stage shares its offsets across groups)."""
    G, N = model.shape
    tied = model.center is None
    R = cfg.retries
    sims = torch.full((R + 1, G, N), math.nan, dtype=torch.float64)
    sims[0] = res.similarity.double().cpu()
    chosen = torch.zeros(G, N, dtype=torch.long)
    retried = torch.zeros(R, G, dtype=torch.bool)
    for k in range(1, R + 1):
        need = retry_groups(res.similarity.cpu(), tied, cfg.retry_below)
        if not need.any():
            break
        idx = need.nonzero().flatten()
        w = cfg.retry_widen**k
        cfg_k = dataclasses.replace(
            cfg, restarts=0, retries=0, global_seed=cfg.global_seed + k,
            global_rot_deg=cfg.global_rot_deg * w, global_trans_mm=cfg.global_trans_mm * w,
            global_grid=cfg.retry_grid or cfg.global_grid, retry_grid=0,
        )  # fmt: skip
        sub_targets = targets[idx.to(targets.device)]
        again = _global_then_local(volume, affine, detector, sub_targets, model.select(idx), cfg_k, kw)
        retried[k - 1, idx] = True
        sims[k, idx] = again.similarity.double().cpu()
        res, won = _merge_retry(res, again, idx, tied)
        chosen[idx] = torch.where(won, k, chosen[idx])
    res.retries = {"retried": retried, "similarity": sims, "chosen": chosen}
    return res


def _merge_retry(res: RegistrationResult, again: RegistrationResult, idx: torch.Tensor, tied: bool):
    """``res`` with the groups ``idx`` replaced, view by view (group by group when tied), by ``again``'s
    runs where those are better (:func:`choose_runs`); returns it and the ``(len(idx), N)`` bool of the
    views won."""
    rows = idx.tolist()
    cur_sim = res.similarity.double().cpu()[idx]
    valid = torch.tensor([_pose_ok([res.reasons[g] for g in rows]), _pose_ok(again.reasons)])
    won = choose_runs(torch.stack([cur_sim, again.similarity.double().cpu()]), valid, tied) == 1

    def put(old, new):  # old (G, N, ...) with rows idx taken from new (len(idx), N, ...) where won
        out = old.clone()
        w = won.to(old.device).reshape(*won.shape, *([1] * (old.ndim - 2)))
        i = idx.to(old.device)
        out[i] = torch.where(w, new.to(old), old[i])
        return out

    status = [list(r) for r in res.status]
    reasons = [list(r) for r in res.reasons]
    iterations = list(res.iterations)
    for s, g in enumerate(rows):
        iterations[g] += again.iterations[s]
        for i in range(won.shape[1]):
            if won[s, i]:
                status[g][i], reasons[g][i] = again.status[s][i], again.reasons[s][i]
    bone = None
    if res.bone_factor is not None and again.bone_factor is not None:
        bone = put(res.bone_factor, again.bone_factor)
    merged = dataclasses.replace(
        res,
        T_world_from_cam=put(res.T_world_from_cam, again.T_world_from_cam),
        similarity=put(res.similarity, again.similarity),
        similarity_last=put(res.similarity_last, again.similarity_last),
        status=status,
        reasons=reasons,
        iterations=iterations,
        time_s=res.time_s + again.time_s,
        setup_s=res.setup_s + again.setup_s,
        bone_factor=bone,
        engine_timing=_add_timing(res.engine_timing, again.engine_timing),
    )
    return merged, won


def _restart_model(first: RegistrationResult, model: PoseModel, cfg: RegisterConfig) -> PoseModel:
    """The ``R · G`` groups of the restarts (run-major: group ``r · G + g``), started around ``first``'s poses.

    Every group draws the same perturbations (one generator seeded with ``restart_seed`` per group), so a group
    registered in a batch restarts exactly as it would alone."""
    R = cfg.restarts
    G, N = model.shape
    std = torch.tensor(
        [math.radians(cfg.restart_rot_deg)] * 3 + [cfg.restart_trans_mm] * 3, dtype=torch.float64
    )

    def per_group(*shape):  # (R, G, *shape) perturbations, the same for every group
        noise = torch.randn(R, 1, *shape, generator=torch.Generator().manual_seed(cfg.restart_seed),
                            dtype=torch.float64)  # fmt: skip
        return noise.expand(R, G, *shape) * std

    T1 = first.T_world_from_cam.double()
    if model.center is not None:
        noise = per_group(N, 6).reshape(R * G * N, 6)
        around = PoseModel.independent(T1.repeat(R, 1, 1, 1).reshape(1, R * G * N, 4, 4), model.center.cpu())
        starts = around.poses(noise[None]).reshape(R * G, N, 4, 4)
        return PoseModel.independent(starts, model.center.cpu())
    A, B, d = (t.double().cpu() for t in (model.A, model.B, model.offsets))
    x1 = PoseModel.tied_from_poses(T1, A, B, d).x0  # the first run's shared twist, (G, 1, 6)
    noise = per_group(1, 6).reshape(R * G, 1, 6)
    rep = (R, 1, 1, 1)
    return PoseModel(
        A=A.repeat(rep), B=B.repeat(rep), offsets=d.repeat(R, 1, 1), x0=x1.repeat(R, 1, 1) + noise
    )


def _pose_ok(reasons) -> list[list[bool]]:
    """Per view of ``G`` groups: whether its pose is usable — no reason, or only that its similarity fell below
    its own start (a restart's start is a perturbation; the fall is judged against the first run's start)."""
    return [[not r or r.startswith("the similarity fell") for r in row] for row in reasons]


def choose_runs(similarity: torch.Tensor, valid: torch.Tensor, tied: bool = False) -> torch.Tensor:
    """The run each view keeps: ``similarity`` and ``valid`` ``(R + 1, G, N)`` → ``(G, N)`` indices.

    The highest similarity among the valid, finite runs wins (per group, by the mean over its views, when the
    views are ``tied``: they move together); ties and groups with no valid run keep run 0, the first."""
    score = torch.where(valid & torch.isfinite(similarity), similarity.double(), -math.inf)
    if tied:
        score = torch.where(
            (valid & torch.isfinite(similarity)).all(2, keepdim=True), score.mean(2, keepdim=True), -math.inf
        ).expand_as(score)
    return score.argmax(0)  # torch.argmax returns the first of equal maxima: run 0 when all are −inf


def _restart(first, volume, affine, detector, targets, model, cfg, kw) -> RegistrationResult:
    """Run the restarts of :func:`register` and keep, per view (per group when tied), the best run."""
    R = cfg.restarts
    once = dataclasses.replace(cfg, restarts=0, global_candidates=0, global_grid=0, retries=0, retry_grid=0)
    rest = register_once(
        volume, affine, detector, targets.repeat(R, 1, 1, 1, 1), _restart_model(first, model, cfg), once, **kw
    )  # fmt: skip
    res = _best_of(
        [(first, 1), (rest, R)], volume, affine, detector, targets, model, cfg, kw,
        T_initial=first.T_initial, sim0=first.similarity_initial, record="restarts",
    )  # fmt: skip
    res.global_search = first.global_search
    return res


def _best_of(parts, volume, affine, detector, targets, model, cfg, kw, *, T_initial, sim0, record):
    """Each view's best run (each group's, for tied models) among ``parts``, a list of ``(result, runs)`` whose
    results hold ``runs · G`` groups run-major; judged afresh at full resolution against ``sim0 (G, N)``, the
    similarity at the starts ``T_initial (G, N, 4, 4)``. Every run is listed under ``record`` (``"restarts"`` or
    ``"global"``: ``{"similarity": (R, G, N), "T_world_from_cam": (R, G, N, 4, 4), "chosen": (G, N)}``); the
    trajectory is the first run's."""
    import warp_drr

    G, N = model.shape
    R = sum(r for _, r in parts)
    sims = torch.cat([p.similarity.view(r, G, N) for p, r in parts])
    poses = torch.cat([p.T_world_from_cam.double().view(r, G, N, 4, 4) for p, r in parts])
    last = torch.cat([p.similarity_last.view(r, G, N) for p, r in parts])
    valid = torch.tensor([_pose_ok(p.reasons[k * G : (k + 1) * G]) for p, r in parts for k in range(r)])
    chosen = choose_runs(sims, valid, tied=model.center is None)
    pick = chosen[None, ..., None, None].expand(1, G, N, 4, 4)
    T_end = poses.gather(0, pick)[0]
    sim_end = sims.gather(0, chosen[None])[0]
    H, W = targets.shape[-2:]
    with torch.no_grad():
        drr = warp_drr.DRR(volume, affine, detector, method=kw["method"], check=False)
        img_end = drr(T_end.reshape(G * N, 4, 4).to(volume.device).float()).view(G, N, H, W)
    status, reasons = judge_views(T_end, sim_end, img_end, sim0, detector, volume.shape, affine, cfg)
    its = sum(torch.tensor(p.iterations).view(r, G).sum(0) for p, r in parts)
    bones = [p.bone_factor for p, _ in parts]
    bone_factor = None
    if all(b is not None for b in bones):
        bone_factor = torch.cat([b.view(r, G, N) for b, (_, r) in zip(bones, parts)]).gather(0, chosen[None])[0]
    first = parts[0][0]
    traj = first.trajectory
    if first.T_world_from_cam.shape[0] != G:  # the first run of a batch of runs: its first G groups
        traj = {
            **traj,
            "similarity": traj["similarity"][:, :G],
            "lr_factor": traj["lr_factor"][:, :G],
            "T_world_from_cam": traj["T_world_from_cam"][:, :G],
        }
    engines = list(dict.fromkeys(p.engine for p, _ in parts))
    timing = None
    for p, _ in parts:
        timing = _add_timing(timing, p.engine_timing)
    runs = {"similarity": sims, "T_world_from_cam": poses, "chosen": chosen}
    return RegistrationResult(
        T_world_from_cam=T_end,
        T_initial=T_initial,
        similarity_initial=sim0,
        similarity=sim_end,
        similarity_last=last.gather(0, chosen[None])[0],
        status=status,
        reasons=reasons,
        iterations=[int(n) for n in its],
        time_s=sum(p.time_s for p, _ in parts),
        setup_s=sum(p.setup_s for p, _ in parts),
        trajectory=traj,
        restarts=runs if record == "restarts" else first.restarts,
        global_search=runs if record == "global" else None,
        bone_factor=bone_factor,
        engine=engines[0] if len(engines) == 1 else f"{engines[0]}; restarts: {engines[1]}",
        engine_timing=timing,
    )


def _add_timing(a, b):
    """The sum of two runs' ``engine_timing`` (``None`` stays ``None``)."""
    if a is None or b is None:
        return a or b
    out = {k: a[k] + b[k] for k in ("capture_s", "launch_s", "iterations_launched")}
    out["call_s"] = max(a["call_s"], b["call_s"])
    out["device_s"] = None if a["device_s"] is None else a["device_s"] + b["device_s"]
    return out
