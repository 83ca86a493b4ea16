"""The stages of a registration, as objects that :mod:`.pipeline` runs in order: the first stage registers from
the pose model's starts — :class:`LocalStage` (the paper's local optimisation alone) or :class:`GlobalStage`
(a global search, then the local stage from each of its tracks) — and each later one, :class:`RestartStage`,
:class:`RetryStage`, :class:`PartnerStage` and :class:`RecaptureStage`, runs more and keeps, per view, the better
result (:mod:`.selection`).

Every stage reads the part of the :class:`RegisterConfig` that is its own; a stage absent from a registration
is simply not in its list."""

from __future__ import annotations

import dataclasses
import math

import torch

from .checks import blank_views
from .config import Checks, GlobalSearch, Grid, LocalConfig, Partner, Recapture, Restarts, Retries, Similarity
from .global_search import CandidateScorer, global_search
from .local import run_local
from .poses import PoseModel
from .result import RegistrationResult
from .selection import best_of, group_score, is_below, merge_runs, merge_views, retry_groups


class Stage:
    """A stage of :func:`~.pipeline.register`. The first stage's ``run(problem, model, progress)`` registers
    from ``model``'s starts; a later stage's ``run(problem, model, result, progress)`` returns ``result``
    improved. After every stage has run and the plausibility checks (:mod:`.checks`) have, each stage may
    :meth:`flag` views of the final result."""

    def flag(self, res: RegistrationResult, model: PoseModel) -> None:
        """Turn views of ``res`` into warnings (in place); by default none."""


class LocalStage(Stage):
    """The local optimisation from the model's starts (:func:`~.local.run_local`) by ``local`` (a
    :class:`~.config.LocalConfig`), its views judged by ``checks``."""

    def __init__(self, local: LocalConfig, checks: Checks):
        self.local, self.checks = local, checks

    def run(self, problem, model: PoseModel, progress=None) -> RegistrationResult:
        return run_local(problem, model, self.local, self.checks, progress)


class GlobalStage(Stage):
    """The global search ``search`` (:func:`~.global_search.global_search`), then the local stage from each of
    its ``M`` tracks' starts (all ``M · G`` groups in one batch), each view keeping the track of highest
    full-resolution similarity; the result is reported against the given starts (``T_initial``,
    ``similarity_initial``)."""

    def __init__(self, search: GlobalSearch, local: LocalConfig, checks: Checks):
        self.search, self.local, self.checks = search, local, checks

    def widened(self, k: int, widen: float, grid: Grid | None) -> GlobalStage:
        """This stage for retry ``k`` (:meth:`~.config.GlobalSearch.widened`)."""
        return GlobalStage(self.search.widened(k, widen, grid), self.local, self.checks)

    def run(self, problem, model: PoseModel, progress=None) -> RegistrationResult:
        G, N = model.shape
        similarity = self.local.similarity
        found = global_search(problem, model, self.search, similarity)
        M = found.score.shape[0]  # the tracks: keep, times the grid's keep with a grid
        runs = run_local(problem.repeat(M), found.model, self.local, self.checks, progress)
        labels = problem.bone_labels() if similarity.fit_bone else None
        full = CandidateScorer(problem, problem.checked_targets(model), similarity, 1, labels)
        T0 = model.initial_poses().double().cpu()
        sim0 = full(T0.reshape(1, G * N, 4, 4)).view(G, N)
        res = best_of([(runs, M)], problem, model, self.checks, T_initial=T0, sim0=sim0, record="global")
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


class RestartStage(Stage):
    """``restarts.count`` more local runs from the first result's poses perturbed by ``N(0, rot_deg²)`` /
    ``N(0, trans_mm²)`` per twist component (all ``R × G`` groups in one batch); each view (each group, for
    tied models) keeps the run with the highest full-resolution similarity."""

    def __init__(self, restarts: Restarts, local: LocalConfig, checks: Checks):
        self.restarts, self.local, self.checks = restarts, local, checks

    def run(self, problem, model: PoseModel, first: RegistrationResult, progress=None) -> RegistrationResult:
        R = self.restarts.count
        rest = run_local(problem.repeat(R), restart_model(first, model, self.restarts), self.local, self.checks,
                         progress)  # fmt: skip
        res = best_of(
            [(first, 1), (rest, R)], problem, model, self.checks,
            T_initial=first.T_initial, sim0=first.similarity_initial, record="restarts",
        )  # fmt: skip
        res.global_search = first.global_search
        return res


class RetryStage(Stage):
    """Up to ``retries.count`` more runs of ``search`` (the :class:`GlobalStage`) for the groups still below
    ``retries.below``: retry ``k`` from the given starts, its global search seeded ``seed + k`` at
    ``retries.widen ** k`` × the spread (after ``retries.grid``'s translation grid where one is set, else the
    global search's); the better run by similarity is kept after each (:func:`~.selection.choose_runs`). A
    group's retries do not depend on which other groups are retried with it (the global stage shares its
    offsets across groups). With ``retries.score = "verification"`` the threshold holds the views' verification
    scores (``similarity`` and ``checks``' measure at the final pose), not their similarity; the better run is
    still the higher similarity. A view whose X-ray shows no structure (``checks.min_structure``,
    :func:`~.checks.blank_views`) does not make its group run again; its group is judged by its other views.
    The views still below the threshold at the end are warnings (:meth:`flag`)."""

    def __init__(self, retries: Retries, search: GlobalStage, similarity: Similarity | None = None,
                 checks: Checks | None = None):  # fmt: skip
        self.retries, self.search, self.similarity, self.checks = retries, search, similarity, checks
        if retries.score == "verification" and (similarity is None or checks is None):
            raise ValueError("retries by the verification score need the similarity settings and the checks")

    def trigger(self, problem):
        """``trigger(result) → (G, N)``, what ``retries.below`` holds: the final similarity, or the verification
        score at the final poses (its targets prepared once for every round)."""
        if self.retries.score == "similarity":
            return lambda res: res.similarity.double().cpu()
        from .verify import Verifier

        verify = Verifier(problem, self.similarity, self.checks)
        return lambda res: verify(res.T_world_from_cam)

    def run(self, problem, model: PoseModel, res: RegistrationResult, progress=None) -> RegistrationResult:
        cfg = self.retries
        G, N = model.shape
        tied = model.center is None
        R = cfg.count
        grid = cfg.grid or self.search.search.grid
        sims = torch.full((R + 1, G, N), math.nan, dtype=torch.float64)
        sims[0] = res.similarity.double().cpu()
        chosen = torch.zeros(G, N, dtype=torch.long)
        retried = torch.zeros(R, G, dtype=torch.bool)
        trigger = self.trigger(problem)
        score = trigger(res)
        blank = blank_views(problem, self.checks or Checks())  # without checks: none
        for k in range(1, R + 1):
            need = retry_groups(score, tied, cfg.below, skip=blank)
            if not need.any():
                break
            idx = need.nonzero().flatten()
            again = self.search.widened(k, cfg.widen**k, grid).run(problem.select(idx), model.select(idx), progress)
            retried[k - 1, idx] = True
            sims[k, idx] = again.similarity.double().cpu()
            res, won = merge_runs(res, again, idx, tied)
            chosen[idx] = torch.where(won, k, chosen[idx])
            score = trigger(res)
        res.retries = {"retried": retried, "similarity": sims, "chosen": chosen, "score": score}
        return res

    def flag(self, res: RegistrationResult, model: PoseModel) -> None:
        """After the plausibility checks: the views still below ``retries.below`` (:func:`warn_low_similarity`)."""
        warn_low_similarity(res, model.center is None, self.retries)


class PartnerStage(Stage):
    """Temporal pairs: each view below the verification threshold whose partner view scores above it starts
    again from the partner's registered pose (the two frames show one patient from nearly one view), through
    ``search`` (the :class:`GlobalStage`, or the :class:`LocalStage` without a global search); the view keeps
    the new run only where its verification score is higher (the other views are left as they are). A pair
    restarted in a batch ends as it does alone. ``partner.rounds`` times, each from the latest poses. A view
    whose X-ray shows no structure (``checks.min_structure``) is not restarted.
    ``result.partner`` lists ``{"restarted": (R, G, N) bool, "score": (R + 1, G, N), "chosen": (G, N)}``."""

    def __init__(self, partner: Partner, search: Stage, similarity: Similarity, checks: Checks):
        self.partner, self.search, self.similarity, self.checks = partner, search, similarity, checks

    def run(self, problem, model: PoseModel, res: RegistrationResult, progress=None) -> RegistrationResult:
        from .verify import Verifier, unverified

        G, N = model.shape
        R = self.partner.rounds
        score = Verifier(problem, self.similarity, self.checks)(res.T_world_from_cam)
        scores = torch.full((R + 1, G, N), math.nan, dtype=torch.float64)
        scores[0] = score
        restarted = torch.zeros(R, G, N, dtype=torch.bool)
        chosen = torch.zeros(G, N, dtype=torch.long)
        blank = blank_views(problem, self.checks)
        for k in range(1, R + 1):
            low = unverified(score, self.checks)
            need = low & ~blank & (~low).any(1, keepdim=True)  # a partner above the threshold to start from
            if not need.any():
                break
            idx = need.any(1).nonzero().flatten()
            T = res.T_world_from_cam.double()
            best = torch.where(low, -torch.inf, score).argmax(1)  # each pair's best verified view
            partner_pose = T[torch.arange(G), best][:, None].expand(G, N, 4, 4)
            starts = torch.where(need[..., None, None], partner_pose, T)[idx]
            sub = problem.select(idx)
            again = self.search.run(sub, PoseModel.independent(starts, model.center.cpu()), progress)
            new = Verifier(sub, self.similarity, self.checks)(again.T_world_from_cam)
            won = need[idx] & (new > score[idx])
            res, _ = merge_runs(res, again, idx, False, won=won)
            restarted[k - 1, idx] = need[idx]
            score = score.clone()
            score[idx] = torch.where(won, new, score[idx])
            scores[k, idx] = torch.where(need[idx], new, torch.full_like(new, math.nan))
            chosen[idx] = torch.where(won, k, chosen[idx])
        res.partner = {"restarted": restarted, "score": scores, "chosen": chosen}
        return res


class RecaptureStage(Stage):
    """Each view whose verification score is left below ``recapture.below`` searched again on its own
    (:class:`~.config.Recapture`): ``search`` (the :class:`GlobalStage`) from the view's own start after
    ``recapture.grid``, then the local stage from each of its maxima; the view keeps the new pose only where its
    verification score rises (its partner view, verified or not, is left as it is: each searched view is a
    one-view group of its own, so a view recaptured in a batch ends as it does alone); a view whose X-ray
    shows no structure (``checks.min_structure``) is not searched. ``result.recapture``
    lists ``{"searched": (G, N) bool, "score": (2, G, N) before / after (NaN where not searched), "won": (G, N)
    bool}``; ``result.global_search`` still describes the first stage's search."""

    def __init__(self, recapture: Recapture, search: GlobalStage, similarity: Similarity, checks: Checks):
        self.recapture, self.similarity, self.checks = recapture, similarity, checks
        self.search = GlobalStage(
            dataclasses.replace(search.search, grid=recapture.grid), search.local, search.checks
        )

    def run(self, problem, model: PoseModel, res: RegistrationResult, progress=None) -> RegistrationResult:
        from .verify import Verifier

        G, N = model.shape
        score = Verifier(problem, self.similarity, self.checks)(res.T_world_from_cam)
        low = is_below(score, self.recapture.below) & ~blank_views(problem, self.checks)
        scores = torch.full((2, G, N), math.nan, dtype=torch.float64)
        scores[0] = score
        won_all = torch.zeros(G, N, dtype=torch.bool)
        if low.any():
            views = low.nonzero()  # (k, 2): each view searched on its own, as a one-view group
            g, i = views[:, 0], views[:, 1]
            sub = dataclasses.replace(problem, targets=problem.targets[g.to(problem.targets.device),
                                                                       i.to(problem.targets.device)][:, None])  # fmt: skip
            starts = PoseModel.independent(model.initial_poses().double().cpu()[g, i][:, None], model.center.cpu())
            again = self.search.run(sub, starts, progress)
            new = Verifier(sub, self.similarity, self.checks)(again.T_world_from_cam)[:, 0]
            old = score[g, i]
            won = torch.isfinite(new) & (~torch.isfinite(old) | (new > old))
            res = merge_views(res, again, views, won)
            scores[1, g, i] = new
            won_all[g, i] = won
        res.recapture = {"searched": low, "score": scores, "won": won_all}
        return res


def warn_low_similarity(res: RegistrationResult, tied: bool, retries: Retries) -> None:
    """After the retries: ``res.retries["still_below"]``, the ``(G, N)`` bool of the views still below
    ``retries.below`` — every view of a tied group below it (they share one pose), else each view below it by its
    own score (``retries.score``: its similarity or its verification score); with ``retries.flag`` those that did not fail become ``"warning"``s whose reason starts
    ``"low final similarity"`` (in place). On the simulated X-rays of docs/results.md such pairs were mostly
    gross failures, which nothing else flags: their similarity had risen from the start."""
    sim = res.retries["score"] if retries.score == "verification" else res.similarity.cpu().double()
    G, N = sim.shape
    score = group_score(sim, tied)[:, None].expand(G, N) if tied else sim
    low = is_below(score, retries.below)
    res.retries["still_below"] = low
    if not retries.flag:
        return
    what = "the mean of its tied views" if tied else "this view"
    for g, i in low.nonzero().tolist():
        if res.status[g][i] != "failed":
            s = float(score[g, i])
            why = (
                f"low final {retries.score}: {s:.3f} ({what}) is still below retries.below = {retries.below:g} "
                f"after {retries.count} retries; likely a local optimum, check the overlay"
            )
            res.status[g][i] = "warning"
            res.reasons[g][i] = f"{res.reasons[g][i]}; {why}" if res.reasons[g][i] else why


def restart_model(first: RegistrationResult, model: PoseModel, cfg: Restarts) -> PoseModel:
    """The ``R · G`` groups of the restarts (run-major: group ``r · G + g``), started around ``first``'s poses.

    Every group draws the same perturbations (one generator seeded with the restarts' ``seed`` per group), so a group
    registered in a batch restarts exactly as it would alone."""
    R = cfg.count
    G, N = model.shape
    std = torch.tensor(
        [math.radians(cfg.rot_deg)] * 3 + [cfg.trans_mm] * 3, dtype=torch.float64
    )

    def per_group(*shape):  # (R, G, *shape) perturbations, the same for every group
        noise = torch.randn(R, 1, *shape, generator=torch.Generator().manual_seed(cfg.seed),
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
