"""The public :func:`register`: one run of the optimisation loop, then the restarts that ``cfg.restarts`` asks
for, each view keeping its best run."""

from __future__ import annotations

import dataclasses
import math

import torch

from .checks import warn_implausible
from .config import RegisterConfig
from .loop import RegistrationResult, _judge, register_once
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
            (:meth:`PoseModel.independent`) is optimised by the analytic tangent-space step (``_LocalSteps``);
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
    """
    cfg = RegisterConfig() if cfg is None else cfg
    kw = {"method": method, "progress": progress, "bone": bone}
    first = register_once(volume, affine, detector, targets, model, cfg, **kw)
    res = first if cfg.restarts == 0 else _restart(first, volume, affine, detector, targets, model, cfg, kw)
    warn_implausible(
        res.status, res.reasons, res.T_initial, res.T_world_from_cam, volume.shape, affine, detector, cfg
    )
    return res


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
    import warp_drr

    R = cfg.restarts
    G, N = model.shape
    once = dataclasses.replace(cfg, restarts=0)
    rest = register_once(
        volume, affine, detector, targets.repeat(R, 1, 1, 1, 1), _restart_model(first, model, cfg), once, **kw
    )  # fmt: skip
    sims = torch.cat([first.similarity[None], rest.similarity.view(R, G, N)])
    poses = torch.cat([first.T_world_from_cam[None].double(), rest.T_world_from_cam.view(R, G, N, 4, 4)])
    last = torch.cat([first.similarity_last[None], rest.similarity_last.view(R, G, N)])
    valid = torch.tensor(
        [_pose_ok(first.reasons)] + [_pose_ok(rest.reasons[r * G : (r + 1) * G]) for r in range(R)]
    )
    chosen = choose_runs(sims, valid, tied=model.center is None)
    pick = chosen[None, ..., None, None].expand(1, G, N, 4, 4)
    T_end = poses.gather(0, pick)[0]
    sim_end = sims.gather(0, chosen[None])[0]
    H, W = targets.shape[-2:]
    with torch.no_grad():
        drr = warp_drr.DRR(volume, affine, detector, method=kw["method"], check=False)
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
        bone_factor=None
        if first.bone_factor is None
        else torch.cat([first.bone_factor[None], rest.bone_factor.view(R, G, N)]).gather(0, chosen[None])[0],
        engine=first.engine if first.engine == rest.engine else f"{first.engine}; restarts: {rest.engine}",
        engine_timing=_add_timing(first.engine_timing, rest.engine_timing),
    )


def _add_timing(a, b):
    """The sum of two runs' ``engine_timing`` (``None`` stays ``None``)."""
    if a is None or b is None:
        return a or b
    out = {k: a[k] + b[k] for k in ("capture_s", "launch_s", "iterations_launched")}
    out["call_s"] = max(a["call_s"], b["call_s"])
    out["device_s"] = None if a["device_s"] is None else a["device_s"] + b["device_s"]
    return out
