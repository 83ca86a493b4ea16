"""Choosing among runs: which of several runs of the same groups each view keeps (:func:`choose_runs`,
:func:`best_of`, :func:`merge_runs`) and how a group is judged (:func:`group_score`). The similarity alone
decides, never the truth."""

from __future__ import annotations

import dataclasses
import math

import torch

from .result import RegistrationResult, judge_views


def group_score(similarity: torch.Tensor, tied: bool) -> torch.Tensor:
    """``(G,)`` float64: what a retry judges a group by, from its ``(G, N)`` similarities — the mean over its
    views when they are tied (they move together), else its lowest view."""
    s = similarity.double()
    return s.mean(1) if tied else s.min(1).values


def retry_groups(
    similarity: torch.Tensor, tied: bool, below: float, skip: torch.Tensor | None = None
) -> torch.Tensor:
    """``(G,)`` bool: the groups a retry runs again, those whose :func:`group_score` is below ``below``; a
    non-finite similarity always counts as below. ``skip``: ``(G, N)`` bool views left out: a group is judged by
    its other views alone (each skipped view counted at the mean of the others), and one with none left is not
    run again."""
    s = similarity.double()
    if skip is None or not skip.any():
        return is_below(group_score(s, tied), below)
    keep = ~skip
    others = torch.where(keep, s, torch.zeros_like(s)).sum(1) / keep.sum(1).clamp_min(1)
    s = torch.where(skip, others[:, None], s)
    return is_below(group_score(s, tied), below) & keep.any(1)


def is_below(score: torch.Tensor, below: float) -> torch.Tensor:
    """Where ``score`` is below ``below`` or not finite."""
    return ~(torch.isfinite(score) & (score >= below))


def pose_usable(reasons) -> list[list[bool]]:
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


def best_of(parts, problem, model, checks, *, T_initial, sim0, record) -> RegistrationResult:
    """Each view's best run (each group's, for tied models) among ``parts``, a list of ``(result, runs)`` whose
    results hold ``runs · G`` groups run-major; judged afresh at full resolution by ``checks``
    (:class:`~.config.Checks`) against ``sim0 (G, N)``, the similarity at the starts ``T_initial (G, N, 4,
    4)``. Every run is listed under ``record`` (``"restarts"`` or ``"global"``: ``{"similarity": (R, G, N),
    "T_world_from_cam": (R, G, N, 4, 4), "chosen": (G, N)}``); the trajectory is the first run's."""
    G, N = model.shape
    R = sum(r for _, r in parts)
    sims = torch.cat([p.similarity.view(r, G, N) for p, r in parts])
    poses = torch.cat([p.T_world_from_cam.double().view(r, G, N, 4, 4) for p, r in parts])
    last = torch.cat([p.similarity_last.view(r, G, N) for p, r in parts])
    valid = torch.tensor([pose_usable(p.reasons[k * G : (k + 1) * G]) for p, r in parts for k in range(r)])
    chosen = choose_runs(sims, valid, tied=model.center is None)
    pick = chosen[None, ..., None, None].expand(1, G, N, 4, 4)
    T_end = poses.gather(0, pick)[0]
    sim_end = sims.gather(0, chosen[None])[0]
    H, W = problem.targets.shape[-2:]
    with torch.no_grad():
        img_end = problem.drr()(T_end.reshape(G * N, 4, 4).to(problem.device).float()).view(G, N, H, W)
    status, reasons = judge_views(
        T_end, sim_end, img_end, sim0, problem.detector, problem.volume.shape, problem.affine, checks
    )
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
        timing = add_timing(timing, p.engine_timing)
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


def merge_runs(res: RegistrationResult, again: RegistrationResult, idx: torch.Tensor, tied: bool,
               won: torch.Tensor | None = None):
    """``res`` with the groups ``idx`` replaced, view by view (group by group when tied), by ``again``'s
    runs where those are better (:func:`choose_runs`, by similarity; or where ``won``, ``(len(idx), N)``
    bool, says so); returns it and the ``(len(idx), N)`` bool of the views won."""
    rows = idx.tolist()
    if won is None:
        cur_sim = res.similarity.double().cpu()[idx]
        valid = torch.tensor([pose_usable([res.reasons[g] for g in rows]), pose_usable(again.reasons)])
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
        engine_timing=add_timing(res.engine_timing, again.engine_timing),
    )
    return merged, won


def merge_views(res: RegistrationResult, again: RegistrationResult, views: torch.Tensor, won: torch.Tensor):
    """``res`` with single views replaced by ``again``'s where ``won``: ``views`` ``(k, 2)`` the ``(group,
    view)`` of each of ``again``'s ``k`` one-view groups, ``won`` ``(k,)`` bool."""
    T = res.T_world_from_cam.clone()
    sim, last = res.similarity.clone(), res.similarity_last.clone()
    bone = None if res.bone_factor is None or again.bone_factor is None else res.bone_factor.clone()
    status = [list(r) for r in res.status]
    reasons = [list(r) for r in res.reasons]
    iterations = list(res.iterations)
    for k, (g, i) in enumerate(views.tolist()):
        iterations[g] += again.iterations[k]
        if not won[k]:
            continue
        T[g, i] = again.T_world_from_cam[k, 0].to(T)
        sim[g, i] = again.similarity[k, 0].to(sim)
        last[g, i] = again.similarity_last[k, 0].to(last)
        if bone is not None:
            bone[g, i] = again.bone_factor[k, 0].to(bone)
        status[g][i], reasons[g][i] = again.status[k][0], again.reasons[k][0]
    return dataclasses.replace(
        res, T_world_from_cam=T, similarity=sim, similarity_last=last, status=status, reasons=reasons,
        iterations=iterations, time_s=res.time_s + again.time_s, setup_s=res.setup_s + again.setup_s,
        bone_factor=bone, engine_timing=add_timing(res.engine_timing, again.engine_timing),
    )  # fmt: skip


def add_timing(a, b):
    """The sum of two runs' ``engine_timing`` (``None`` stays ``None``)."""
    if a is None or b is None:
        return a or b
    out = {k: a[k] + b[k] for k in ("capture_s", "launch_s", "iterations_launched")}
    out["call_s"] = max(a["call_s"], b["call_s"])
    out["device_s"] = None if a["device_s"] is None else a["device_s"] + b["device_s"]
    return out
