"""The public :func:`register`: a registration as a pipeline of stages (:mod:`.stages`) run on one
:class:`~.problem.RegistrationProblem`, then the checks that flag implausible views (:mod:`.checks`)."""

from __future__ import annotations

import time

import torch

from .checks import flag_blank, warn_implausible
from .config import Checks, RegisterConfig, Similarity
from .poses import PoseModel
from .problem import RegistrationProblem
from .result import RegistrationResult
from .stages import GlobalStage, LocalStage, PartnerStage, RecaptureStage, RestartStage, RetryStage, Stage
from .verify import Verifier, flag_unverified


def stages_of(cfg: RegisterConfig) -> list[Stage]:
    """The stages ``cfg`` asks for, in the order they run: the global stage (``cfg.global_search``) or the
    local stage alone, then the restarts (``cfg.restarts``), the retries (``cfg.retries``), the partner
    stage (``cfg.partner``) and the recapture stage (``cfg.recapture``)."""
    local, checks = cfg.local, cfg.checks
    search = None if cfg.global_search is None else GlobalStage(cfg.global_search, local, checks)
    stages: list[Stage] = [search or LocalStage(local, checks)]
    if cfg.restarts is not None:
        stages.append(RestartStage(cfg.restarts, local, checks))
    if cfg.retries is not None:
        stages.append(RetryStage(cfg.retries, search, local.similarity, checks))
    if cfg.partner is not None:
        stages.append(PartnerStage(cfg.partner, stages[0], local.similarity, checks))
    if cfg.recapture is not None:
        stages.append(RecaptureStage(cfg.recapture, search, local.similarity, checks))
    return stages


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
        bone: ``(X, Y, Z)`` bool, the bone voxels (:func:`registration_bone`); needed by ``fit_bone`` only.

    Returns:
        :class:`RegistrationResult`.

    Raises:
        ValueError: targets of the wrong shape, with NaN / Inf or constant images, or a size that disagrees with
            the detector.

    The stages (:func:`stages_of`), each present when its part of ``cfg`` is: with ``cfg.global_search``
    a global stage comes first (:mod:`mvreg.register.global_search`): its candidate poses per view and round
    around the starts, scored in one batched low-resolution render; the local stage then runs from its
    tracks' best (``keep``, times the grid's ``keep`` with a translation grid; one batch), each view keeping
    the best by full-resolution similarity (``result.global_search`` lists them). Without it, the local stage
    alone (the paper's).

    With ``cfg.restarts`` (``count = R``) the first result is followed by ``R`` more runs from it perturbed by
    ``N(0, rot_deg²)`` / ``N(0, trans_mm²)`` per twist component (all ``R × G`` groups in one batch), and each
    view (each group, for tied models) keeps the run with the highest full-resolution similarity: the
    similarity alone decides, never the truth.

    With ``cfg.retries`` the groups whose similarity is still below ``retries.below`` run the global and local
    stages again from the given starts, the global search re-seeded and widened, up to ``retries.count`` times
    (:class:`~.stages.RetryStage`; ``result.retries`` lists the runs); the views of a group still below it after
    them are warnings (:func:`~.stages.warn_low_similarity`).
    """
    cfg = RegisterConfig() if cfg is None else cfg
    clock = StageClock(volume.device)  # where the stages run (targets may come from the host)
    problem = RegistrationProblem(volume, affine, detector, targets, method, bone, pyramid=cfg.drr.pyramid)
    clock.lap("setup")
    return run_stages(problem, model, stages_of(cfg), cfg.checks, cfg.local.similarity, progress, clock)


def stage_name(stage: Stage) -> str:
    """A stage's name in ``result.stage_s``: its class's, less ``Stage``, lower case (``RetryStage`` → ``"retry"``)."""
    return type(stage).__name__.removesuffix("Stage").lower()


class StageClock:
    """Wall time per stage (s), the device synchronised at every lap so that queued kernels count where they ran."""

    def __init__(self, device):
        self.device = torch.device(device)
        self.laps: dict[str, float] = {}
        self._t = time.perf_counter()

    def lap(self, name: str) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        now = time.perf_counter()
        self.laps[name] = self.laps.get(name, 0.0) + now - self._t
        self._t = now


def run_stages(problem: RegistrationProblem, model: PoseModel, stages: list[Stage], checks: Checks,
               similarity: Similarity, progress=None, clock: StageClock | None = None) -> RegistrationResult:
    """Run ``stages`` (:func:`stages_of`) on ``problem`` from ``model``'s starts, then flag the implausible
    views (:func:`~.checks.warn_implausible` by ``checks``), let every stage flag its own, and score every view
    once more at its final pose (:mod:`.verify`, ``similarity`` with ``checks.verify_measure``), flagging those
    below ``checks.verify_below`` and those whose X-ray shows no structure (:func:`~.checks.flag_blank`).
    ``result.stage_s`` gets each stage's wall time (``clock``'s laps so far first)."""
    clock = clock or StageClock(problem.device)
    first, *later = stages
    res = first.run(problem, model, progress)
    clock.lap(stage_name(first))
    for stage in later:
        res = stage.run(problem, model, res, progress)
        clock.lap(stage_name(stage))
    warn_implausible(
        res.status, res.reasons, res.T_initial, res.T_world_from_cam, problem.volume.shape, problem.affine,
        problem.detector, checks,
    )  # fmt: skip
    for stage in stages:
        stage.flag(res, model)
    flag_unverified(res, Verifier(problem, similarity, checks)(res.T_world_from_cam), checks)
    flag_blank(res, problem, checks)
    clock.lap("checks")
    res.stage_s = dict(clock.laps)
    return res
