"""The stages of a registration, as objects that :mod:`.pipeline` runs in order: the first stage registers from
the pose model's starts — :class:`LocalStage` (the paper's local optimisation alone) or :class:`GlobalStage`
(a global search, then the local stage from each of its tracks) — and each later one, :class:`Restarts` and
:class:`Retries`, runs more and keeps, per view, the better result (:mod:`.selection`).

Every stage reads the part of the :class:`RegisterConfig` that is its own; a stage absent from a registration
is simply not in its list."""

from __future__ import annotations

import dataclasses
import math

import torch

from .config import RegisterConfig
from .global_search import CandidateScorer, global_search
from .local import run_local
from .poses import PoseModel
from .result import RegistrationResult
from .selection import best_of, group_score, is_below, merge_runs, retry_groups


class Stage:
    """A stage of :func:`~.pipeline.register`. The first stage's ``run(problem, model, progress)`` registers
    from ``model``'s starts; a later stage's ``run(problem, model, result, progress)`` returns ``result``
    improved. After every stage has run and the plausibility checks (:mod:`.checks`) have, each stage may
    :meth:`flag` views of the final result."""

    def flag(self, res: RegistrationResult, model: PoseModel) -> None:
        """Turn views of ``res`` into warnings (in place); by default none."""


class LocalStage(Stage):
    """The local optimisation from the model's starts (:func:`~.local.run_local`): ``cfg``'s iterations,
    scales, optimiser, schedule, similarity and engine."""

    def __init__(self, cfg: RegisterConfig):
        self.cfg = cfg

    def run(self, problem, model: PoseModel, progress=None) -> RegistrationResult:
        return run_local(problem, model, self.cfg, progress)


class GlobalStage(Stage):
    """The global search (:func:`~.global_search.global_search`: ``cfg.global_*``), then the local stage from
    each of its ``M`` tracks' starts (all ``M · G`` groups in one batch), each view keeping the track of highest
    full-resolution similarity; the result is reported against the given starts (``T_initial``,
    ``similarity_initial``)."""

    def __init__(self, cfg: RegisterConfig):
        self.cfg = cfg

    def widened(self, k: int, widen: float, grid: int) -> GlobalStage:
        """The stage of retry ``k``: seeded ``global_seed + k``, its spread × ``widen``, its translation grid
        ``grid`` points per axis (0: none)."""
        cfg = self.cfg
        return GlobalStage(dataclasses.replace(
            cfg, global_seed=cfg.global_seed + k, global_rot_deg=cfg.global_rot_deg * widen,
            global_trans_mm=cfg.global_trans_mm * widen, global_grid=grid,
        ))  # fmt: skip

    def run(self, problem, model: PoseModel, progress=None) -> RegistrationResult:
        cfg = self.cfg
        G, N = model.shape
        found = global_search(problem, model, cfg)
        M = found.score.shape[0]  # the tracks: global_keep, times global_grid_keep with the grid
        runs = run_local(problem.repeat(M), found.model, cfg, progress)
        labels = problem.bone_labels() if cfg.fit_bone else None
        full = CandidateScorer(problem, problem.checked_targets(model), cfg, 1, labels)
        T0 = model.initial_poses().double().cpu()
        sim0 = full(T0.reshape(1, G * N, 4, 4)).view(G, N)
        res = best_of([(runs, M)], problem, model, cfg, T_initial=T0, sim0=sim0, record="global")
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


class Restarts(Stage):
    """``cfg.restarts`` more local runs from the first result's poses perturbed by ``N(0, restart_rot_deg²)``
    / ``N(0, restart_trans_mm²)`` per twist component (all ``R × G`` groups in one batch); each view (each
    group, for tied models) keeps the run with the highest full-resolution similarity."""

    def __init__(self, cfg: RegisterConfig):
        self.cfg = cfg

    def run(self, problem, model: PoseModel, first: RegistrationResult, progress=None) -> RegistrationResult:
        cfg = self.cfg
        R = cfg.restarts
        rest = run_local(problem.repeat(R), restart_model(first, model, cfg), cfg, progress)
        res = best_of(
            [(first, 1), (rest, R)], problem, model, cfg,
            T_initial=first.T_initial, sim0=first.similarity_initial, record="restarts",
        )  # fmt: skip
        res.global_search = first.global_search
        return res


class Retries(Stage):
    """Up to ``cfg.retries`` more runs of ``search`` (the :class:`GlobalStage`) for the groups still below
    ``cfg.retry_below``: retry ``k`` from the given starts, its global stage seeded ``global_seed + k`` at
    ``retry_widen ** k`` × the spread (after ``cfg.retry_grid``'s translation grid where one is set, else the
    global stage's); the better run by similarity is kept after each (:func:`~.selection.choose_runs`). A
    group's retries do not depend on which other groups are retried with it (the global stage shares its
    offsets across groups). The views still below the threshold at the end are warnings (:meth:`flag`)."""

    def __init__(self, cfg: RegisterConfig, search: GlobalStage):
        self.cfg, self.search = cfg, search

    def run(self, problem, model: PoseModel, res: RegistrationResult, progress=None) -> RegistrationResult:
        cfg = self.cfg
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
            stage = self.search.widened(k, cfg.retry_widen**k, cfg.retry_grid or cfg.global_grid)
            again = stage.run(problem.select(idx), model.select(idx), progress)
            retried[k - 1, idx] = True
            sims[k, idx] = again.similarity.double().cpu()
            res, won = merge_runs(res, again, idx, tied)
            chosen[idx] = torch.where(won, k, chosen[idx])
        res.retries = {"retried": retried, "similarity": sims, "chosen": chosen}
        return res

    def flag(self, res: RegistrationResult, model: PoseModel) -> None:
        """After the plausibility checks: the views still below ``retry_below`` (:func:`warn_low_similarity`)."""
        warn_low_similarity(res, model.center is None, self.cfg)


def warn_low_similarity(res: RegistrationResult, tied: bool, cfg: RegisterConfig) -> None:
    """After the retries: the views still below ``cfg.retry_below`` that did not fail become ``"warning"``s
    whose reason starts ``"low final similarity"`` (in place) — every view of a tied group below it (they
    share one pose), else each view below it by its own similarity; ``res.retries["still_below"]`` the
    ``(G, N)`` bool of those views. On the simulated X-rays of docs/results.md such pairs were mostly gross
    failures, which nothing else flags: their similarity had risen from the start."""
    sim = res.similarity.cpu().double()
    G, N = sim.shape
    score = group_score(sim, tied)[:, None].expand(G, N) if tied else sim
    low = is_below(score, cfg.retry_below)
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


def restart_model(first: RegistrationResult, model: PoseModel, cfg: RegisterConfig) -> PoseModel:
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
