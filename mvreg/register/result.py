"""A registration's result (:class:`RegistrationResult`) and the checks that flag a view as failed
(:func:`judge_views`)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import torch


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
        global_search: ``None`` without the global stage (``cfg.global_search = None``); else ``{"score_initial":
            (G, N), "score": (M, G, N), "T_world_from_cam": (M, G, N, 4, 4), "similarity": (M, G, N), "chosen":
            (G, N), "candidates": int, "time_s": float}``: the low-resolution scores of the starts and of the ``M``
            tracks' best candidates, those candidates' poses, the full-resolution similarity each track reached
            after the local stage, the track each view kept, the candidates scored per view and the search's time
            (s, included in ``time_s``).
        retries: ``None`` without retries (``cfg.retries = None``); else ``{"retried": (R, G) bool,
            "similarity": (R + 1, G, N), "chosen": (G, N), "still_below": (G, N) bool}``: the groups
            each retry ran (those still below ``cfg.retries.below``), every run's full-resolution similarity
            (run 0 the first; NaN where a retry did not run), the run each returned pose comes from and the
            views below the threshold at the end (tied: by their group's mean; they are warnings:
            ``"low final similarity"``).
        partner: ``None`` without the partner stage; else ``{"restarted": (R, G, N) bool, "score": (R + 1, G,
            N), "chosen": (G, N)}``: the views each round restarted from their partner's pose, every run's
            verification score (NaN where a view was not restarted) and the run each view kept.
        recapture: ``None`` without the recapture stage; else ``{"searched": (G, N) bool, "score": (2, G, N),
            "won": (G, N) bool}``: the views searched again, their verification score before and after (NaN
            where not searched) and whether the new pose was kept.
        bone_factor: ``None`` without ``fit_bone``; else ``(G, N)`` the bone factor fitted at the returned poses
            (relative to the config's ``bone_multiplier``).
        verification: ``(G, N)`` float64 each view's verification score at the returned pose
            (:mod:`mvreg.register.verify`), or ``None`` before the pipeline's checks.
        structure: ``(G, N)`` float64 how much each view's X-ray shows
            (:func:`mvreg.preprocess.structure_share` at the working size; ``Checks.min_structure`` flags
            those below it), or ``None`` before the pipeline's checks.
        engine: what ran the iterations (``cfg.local.engine`` resolved): ``"loop"``, ``"static"``, ``"graph"``, or
            ``"static (CUDA graph capture failed: ...)"``; several scales that ran differently are listed.
        engine_timing: ``None`` for ``"loop"``; else ``{"capture_s", "launch_s", "call_s", "device_s",
            "iterations_launched"}``: warm-up and capture (s), host time issuing the iterations without
            synchronising (s), the host time of one iteration's launch or graph replay (s; the median of a scale's
            first 32, the largest over the scales), their device time by CUDA events (s; ``None`` on CPU) and how
            many were issued.
        stage_s: wall time (s, device synchronised) of each stage that ran, in order (:func:`~.pipeline.stage_name`:
            ``"setup"`` the problem's preparation, then e.g. ``"global"``, ``"retry"``, ``"recapture"``, and
            ``"checks"`` the plausibility checks and the final verification); empty until the pipeline has run.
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
    partner: dict[str, torch.Tensor] | None = field(default=None, repr=False)
    recapture: dict[str, torch.Tensor] | None = field(default=None, repr=False)
    bone_factor: torch.Tensor | None = None
    verification: torch.Tensor | None = None
    structure: torch.Tensor | None = None
    engine: str = "loop"
    engine_timing: dict | None = field(default=None, repr=False)
    stage_s: dict[str, float] = field(default_factory=dict)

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
        if self.partner is not None:
            for i, view in enumerate(views):
                sc = self.partner["score"][:, g, i].tolist()
                view["partner"] = {
                    "chosen_run": int(self.partner["chosen"][g, i]),
                    "score_per_run": [None if math.isnan(x) else x for x in sc],
                }
        if self.recapture is not None:
            for i, view in enumerate(views):
                before, after = self.recapture["score"][:, g, i].tolist()
                view["recapture"] = {
                    "searched": bool(self.recapture["searched"][g, i]),
                    "score_before": None if math.isnan(before) else before,
                    "score_after": None if math.isnan(after) else after,
                    "kept": bool(self.recapture["won"][g, i]),
                }
        if self.verification is not None:
            for i, view in enumerate(views):
                view["verification_score"] = float(self.verification[g, i])
        if self.structure is not None:
            for i, view in enumerate(views):
                view["structure"] = float(self.structure[g, i])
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
            "stage_s": dict(self.stage_s),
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


def judge_views(T_end, sim_end, img_end, sim0, detector, shape, affine, checks) -> tuple[list, list]:
    """Per view ``"ok"`` / ``"failed"`` and the reasons: poses ``(G, N, 4, 4)``, full-resolution similarities
    ``(G, N)`` at the end and at the start, DRRs ``(G, N, H, W)`` at the end; ``checks`` the
    :class:`~.config.Checks`."""
    status, reasons = [], []
    G, N = sim_end.shape
    for g in range(G):
        row_s, row_r = [], []
        for i in range(N):
            problems = pose_problems(T_end[g, i], img_end[g, i], detector, detector.K, tuple(shape), affine)
            if not problems and float(sim_end[g, i]) < float(sim0[g, i]) - checks.fail_drop:
                problems.append(
                    f"the similarity fell from {float(sim0[g, i]):.4f} to {float(sim_end[g, i]):.4f}"
                )
            row_s.append("failed" if problems else "ok")
            row_r.append("; ".join(problems))
        status.append(row_s)
        reasons.append(row_r)
    return status, reasons
