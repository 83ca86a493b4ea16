"""Cross-view hypotheses: each view's start chosen among every view's regressor estimate, carried through the
views' known relation and scored by the similarity.

The cross-view regressor predicts every view of a group on its own, but the views are tied: temporal views by
their known twists (``ε_i = ε_1 + d_i``, as training samples them), a fixed PA + LAT rig by one shared patient
pose (``d = 0``). So each view's estimate implies a pose for every other view of its group, and a group of
``N`` views gives each view ``N`` hypotheses: its own estimate and its partners'. Where the regressor erred on
one view (an unusual field of view, a shutter, a metal implant) its partner's estimate may still lie inside
the capture range. Two things follow from the hypotheses:

- their **disagreement** (:func:`disagreement_mm`): how far, in mm, a partner's hypothesis moves the CT's
  points from the view's own estimate — a test of the estimate that needs no truth (consistent views need not
  be right, but inconsistent ones cannot both be);
- a **choice** (:func:`choose_twists`): every hypothesis of every view rendered in one batched low-resolution
  call and scored by the similarity the local stage ascends; each view starts from its best
  (``mode="independent"``), or each group from the shared twist whose views score best on average
  (``mode="joint"``, where the mean of the views' estimates, the joint mode's usual start, is one more
  hypothesis).

The similarity alone chooses, never the truth; a tie keeps the usual start (a view's own estimate; joint: the
views' mean). With ``cfg.hypotheses = "own"`` (the default) nothing changes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .config import RegisterConfig
from .global_search import CandidateScorer
from .problem import RegistrationProblem, bone_labels

_F64 = torch.float64


def implied_twists(eps_hat: torch.Tensor, offsets: torch.Tensor | None = None) -> torch.Tensor:
    """Every view's twist as each view's estimate implies it.

    Args:
        eps_hat: ``(G, N, 6)`` the regressor's twists (ω rad, v mm), view ``j`` of group ``g``.
        offsets: ``(G, N, 6)`` the views' known twists relative to a reference, ``d_i`` with
            ``ε_i = x + d_i`` for the group's shared ``x`` (temporal views: ``twists_i − twists_0``);
            ``None`` for a fixed rig (``d = 0``: one shared patient pose).

    Returns:
        ``(G, N, N, 6)`` float64: ``[g, i, j] = ε̂_j − d_j + d_i``, view ``i``'s twist implied by view ``j``'s
        estimate (the diagonal is each view's own estimate).
    """
    eps = torch.as_tensor(eps_hat, dtype=_F64)
    if eps.ndim != 3 or eps.shape[-1] != 6:
        raise ValueError(f"eps_hat must be (G, N, 6) twists, got {tuple(eps.shape)}")
    if not torch.isfinite(eps).all():
        raise ValueError("eps_hat holds NaN or Inf: the regressor's estimate is not usable")
    d = torch.zeros_like(eps) if offsets is None else torch.as_tensor(offsets, dtype=_F64, device=eps.device)
    if d.shape != eps.shape:
        raise ValueError(f"offsets must have eps_hat's shape {tuple(eps.shape)}, got {tuple(d.shape)}")
    x = eps - d  # (G, N, 6): the shared twist each view's estimate implies
    return x[:, None, :, :] + d[:, :, None, :]


def disagreement_mm(T_hyp: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """How far each hypothesis lies from the view's own estimate: the mean distance (mm) the CT's ``points``
    move in the camera's frame between ``T_hyp[g, i, i]`` and ``T_hyp[g, i, j]`` (a 3D mTRE between the two
    poses).

    Args:
        T_hyp: ``(G, N, N, 4, 4)`` ``T_world_from_cam`` of view ``i`` as implied by view ``j`` (mm).
        points: ``(P, 3)`` world points (mm), e.g. the CT's landmarks.

    Returns:
        ``(G, N, N)`` float64 mm (the diagonal is zero).
    """
    T = torch.as_tensor(T_hyp, dtype=_F64)
    p = torch.as_tensor(points, dtype=_F64, device=T.device)
    N = T.shape[1]
    if T.ndim != 5 or T.shape[2] != N or T.shape[-2:] != (4, 4):
        raise ValueError(f"T_hyp must be (G, N, N, 4, 4), got {tuple(T.shape)}")
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] == 0:
        raise ValueError(f"points must be (P, 3) with P >= 1, got {tuple(p.shape)}")
    inv = torch.linalg.inv(T)  # cam_from_world
    cam = inv[..., :3, :3] @ p.T + inv[..., :3, 3:]  # (G, N, N, 3, P)
    own = torch.diagonal(cam, dim1=1, dim2=2).permute(0, 3, 1, 2)[:, :, None]  # (G, N, 1, 3, P)
    return (cam - own).norm(dim=-2).mean(-1)


@dataclass
class HypothesisChoice:
    """What :func:`choose_twists` chose for ``G`` groups of ``N`` views among ``J`` hypotheses each.

    Attributes:
        eps_start: ``(G, N, 6)`` float64 twists to start the local stage from (ω rad, v mm).
        chosen: ``(G, N)`` the hypothesis each view starts from: ``j < N`` is view ``j``'s estimate; in joint
            mode ``j = N`` is the mean of the views' estimates.
        score: ``(G, N, J)`` the low-resolution similarity of every hypothesis (joint: the group's mean,
            repeated over its views).
    """

    eps_start: torch.Tensor
    chosen: torch.Tensor
    score: torch.Tensor


def choose_twists(
    volume: torch.Tensor,
    affine: torch.Tensor,
    detector,
    targets: torch.Tensor,
    eps_hat: torch.Tensor,
    poses_of,
    cfg: RegisterConfig,
    *,
    offsets: torch.Tensor | None = None,
    mode: str = "independent",
    method: str = "siddon",
    labels: torch.Tensor | None = None,
) -> HypothesisChoice:
    """Each view's (each group's, in joint mode) start among the cross-view hypotheses, by the similarity.

    Args:
        volume: ``(X, Y, Z)`` what the DRRs integrate, on the device the scoring runs on.
        affine: ``(4, 4)`` voxel → world (mm).
        detector: the ``warp_drr.Detector`` of the targets.
        targets: ``(G, N, 1, H, W)`` X-rays in the line-integral domain.
        eps_hat: ``(G, N, 6)`` the regressor's twists.
        poses_of: twists ``(G, N, J, 6)`` → ``T_world_from_cam (G, N, J, 4, 4)`` with view ``i`` on axis 1
            (e.g. :meth:`mvreg.scene.Scene.poses`).
        cfg: the registration's settings; reads the local stage's similarity and
            :attr:`~.config.RegisterConfig.score_scale`, the scoring render's downsampling factor.
        offsets: ``(G, N, 6)`` the views' known relative twists (:func:`implied_twists`); ``None``: a fixed
            rig.
        mode: ``"independent"`` (each view its best hypothesis) or ``"joint"`` (each group the shared twist of
            best mean score; the mean of the views' estimates is hypothesis ``N``).
        method: renderer, ``"siddon"`` or ``"trilinear"``.
        labels: bone labels of the volume for the fitted bone contrast (``cfg.local.similarity.fit_bone``), else ``None``.

    Returns:
        :class:`HypothesisChoice`.
    """
    if mode not in ("independent", "joint"):
        raise ValueError(f"mode must be 'independent' or 'joint', got {mode!r}")
    if targets.ndim != 5 or targets.shape[2] != 1:
        raise ValueError(f"targets must be (G, N, 1, H, W), got {tuple(targets.shape)}")
    G, N = targets.shape[:2]
    eps = torch.as_tensor(eps_hat, dtype=_F64).cpu()
    if eps.shape[:2] != (G, N):
        raise ValueError(f"eps_hat is {tuple(eps.shape)} but the targets hold {G} groups of {N} views")
    d = None if offsets is None else torch.as_tensor(offsets, dtype=_F64).cpu()
    hyp = implied_twists(eps, d)  # (G, N, N, 6)
    if mode == "joint":
        zero = torch.zeros_like(eps) if d is None else d
        mean = (eps - zero).mean(1, keepdim=True) + zero  # (G, N, 6): the shared mean estimate, per view
        hyp = torch.cat([hyp, mean[:, :, None]], 2)
    J = hyp.shape[2]
    T = torch.as_tensor(poses_of(hyp), dtype=_F64).cpu()  # (G, N, J, 4, 4)
    if T.shape != (G, N, J, 4, 4):
        raise ValueError(f"poses_of gave {tuple(T.shape)}, expected {(G, N, J, 4, 4)}")
    problem = RegistrationProblem(volume, affine, detector, targets, method, pyramid=cfg.drr.pyramid)
    scorer = CandidateScorer(problem, problem.checked_targets(), cfg.local.similarity, cfg.score_scale, labels)
    score = scorer(T.permute(2, 0, 1, 3, 4).reshape(J, G * N, 4, 4)).view(J, G, N).permute(1, 2, 0)
    score = score.nan_to_num(-math.inf)
    if mode == "joint":
        score = score.mean(1, keepdim=True).expand(G, N, J)
    chosen = score.argmax(-1)
    # a tie keeps the usual start: each view's own estimate, or in joint mode the views' mean
    usual = torch.full((G, N), N, dtype=torch.long) if mode == "joint" else torch.arange(N).expand(G, N)
    keep = score.gather(-1, usual[..., None])[..., 0] >= score.gather(-1, chosen[..., None])[..., 0]
    chosen = torch.where(keep, usual, chosen)
    if mode == "joint":
        chosen = chosen[:, :1].expand(G, N)
    start = hyp.gather(2, chosen[:, :, None, None].expand(G, N, 1, 6))[:, :, 0]
    return HypothesisChoice(eps_start=start, chosen=chosen.clone(), score=score.clone())


def choose_for_scene(scene, volume, detector, targets, eps_hat, cfg: RegisterConfig, *, offsets=None,
                     method: str = "siddon", bone: torch.Tensor | None = None):
    """:func:`choose_twists` for the views of a :class:`mvreg.scene.Scene` (its poses, its CT's landmarks),
    with the bone labels ``fit_bone`` needs made from ``bone``. Returns the :class:`HypothesisChoice` and the
    ``(G, N, N)`` :func:`disagreement_mm` of the estimates — the one path the command lines share."""
    def poses_of(e):
        return scene.poses(e.to(scene.device)).cpu().double()

    labels = bone_labels(bone, volume) if cfg.local.similarity.fit_bone else None
    choice = choose_twists(volume, scene.affine, detector, targets, eps_hat, poses_of, cfg, offsets=offsets,
                           mode=cfg.mode, method=method, labels=labels)  # fmt: skip
    gap = disagreement_mm(poses_of(implied_twists(eps_hat, offsets)), scene.points.cpu())
    return choice, gap
