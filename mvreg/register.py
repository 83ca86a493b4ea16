"""``python -m mvreg.register``: multi-view fine registration of X-rays to a CT (the paper's §3B.3 and §3C).

Start from the regressor's prediction for each view (or from given poses), then optimise the poses by gradient
ascent on the image similarity between each X-ray and the DRR at its pose, all views of all groups rendered in
**one** ``warp_drr.DRR`` call per iteration.

The paper's method (:class:`RegisterConfig` defaults): every view's pose in se(3), Adam with learning rate
7e-3 for the rotation (rad) and 7 for the translation (mm), NCC, and per iteration the view with the lower NCC
weighted 0.8, the other 0.2; 500 iterations. Options, to measure which is best: DiffPose's multiscale NCC
(global + 13 × 13 patches, 0.5 / 0.5), coarse-to-fine resolutions, StepLR(25, 0.9) or a plateau schedule with
early stopping, and joint modes that tie the views of a group through their known relation.

Pose parametrisations (:class:`PoseModel`), each ``T[g, i] = A[g, i] · Exp(x[g, k] + d[g, i]) · B[g, i]``:

- ``independent`` (the paper's): one twist per view, ``k = i``, around its initial pose ``T0`` in a frame at the
  rotation centre ``c`` (the CT centre) with the initial camera's axes: ``A = [R0, c]``, ``B = A⁻¹ T0``, ``d = 0``,
  ``x0 = 0`` — the rotation turns the camera about the CT centre (rad about its column / row / depth axes), the
  translation moves it along them (mm).
- ``joint``: one twist per group, ``k = 0``: for temporal views ``A = T_world_from_iso``, ``B = T_iso_from_cam_ref``
  and ``d_i`` the known twist of view ``i`` relative to view 1 (``ε_i = ε_1 + d_i``, as training samples them);
  for a fixed PA + LAT rig ``B_i`` the rig's per-view references and ``d = 0`` (one shared patient pose,
  :mod:`mvreg.fixed_views`).

Note on the 0.8 / 0.2 weighting: with independent poses each view's parameters see only their own loss term, and
Adam divides by the running gradient scale, so a constant per-view weight would change nothing; the weighting
acts through the switches between views and, in the joint modes, on the shared parameters.

A registration whose similarity falls below its start, whose pose is not finite, or whose pose leaves the
volume (the CT centre projects outside the detector, the source lies inside the CT, or the DRR is empty) is
reported with ``status = "failed"`` and the reason; the pose is still written, flagged.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F

from . import se3
from ._cli import Progress, argv_with_config
from .io.atomic import write_json_atomic
from .io.checkpoints import load_checkpoint, load_regressor
from .io.files import detector_dict, detector_from_dict, read_json, read_poses, read_twists
from .preprocess import border_mask, check_image, resize, resize_detector

__all__ = [
    "PoseModel",
    "RegisterConfig",
    "REGISTER_PRESETS",
    "RegistrationResult",
    "adam_update",
    "build_parser",
    "check_geometry",
    "load_checkpoint",
    "load_regressor",
    "main",
    "predict_twists",
    "register",
    "register_preset",
    "registration_volume",
    "similarity_target",
    "view_weights",
]

RESULT_FORMAT = "mvreg-registration-v1"


# ----------------------------------------------------------------------------------------------------------
# configuration
# ----------------------------------------------------------------------------------------------------------


@dataclass
class RegisterConfig:
    """Fine-registration settings (defaults: the paper's §3B.3).

    Attributes:
        iterations: optimisation steps in total (split over ``scales``: equal shares, the remainder to the last).
        lr_rot, lr_trans: Adam learning rates of the rotation (rad) and translation (mm) parameters.
        similarity: ``"ncc"`` (global NCC, the paper's) or ``"mncc"`` (DiffPose's multiscale NCC: global and the
            mean NCC of every ``patch_size²`` window, weighted ``1 − patch_weight`` and ``patch_weight``).
        patch_size, patch_weight: the patch term of ``"mncc"``.
        weighting: ``"paper"`` — per iteration the view with the lowest similarity of its group weighted
            ``worst_weight``, the others sharing the rest; ``"equal"`` — every view ``1/N``.
        worst_weight: the paper's 0.8.
        schedule: ``"none"`` (the paper's constant rates), ``"step"`` (× ``step_gamma`` every ``step_size``
            iterations, DiffPose's StepLR(25, 0.9)) or ``"plateau"`` (× ``plateau_factor`` after ``patience``
            iterations without a relative loss improvement of ``plateau_threshold``; a group stops after
            ``max_plateaus`` plateaus: early stopping, as xvr).
        border: the outer fraction of each image side that the similarity ignores (e.g. where collimator
            shutters may lie; DiffPose crops 50 of 1536 px, 3.3 %); 0 counts every pixel.
        scales: coarse-to-fine downsampling factors, e.g. ``(4, 2, 1)``; ``(1,)`` registers at the image size.
        mode: ``"independent"`` or ``"joint"`` (module docstring).
        intensity: what the DRRs integrate: ``"diffdrr"`` (DiffDRR's bone-weighted density, DiffPose's choice
            for real X-rays) or ``"mu"`` (linear attenuation, mm⁻¹) — see :func:`mvreg.scene.intensity_volume`.
        bone_multiplier: bone contrast of the DRRs (DiffPose's test-time 2.5).
        return_best: return each pose at its best similarity of the last scale; ``False`` (the paper's method)
            returns the last iterate.
        fail_drop: a view fails when its final similarity is below its initial one by more than this.
        check_every: iterations between the (host-synchronising) early-stopping and NaN checks.
        trajectory_every: record the poses every this many iterations (similarities are kept every iteration).
    """

    iterations: int = 500
    lr_rot: float = 7e-3
    lr_trans: float = 7.0
    similarity: str = "ncc"
    patch_size: int = 13
    patch_weight: float = 0.5
    weighting: str = "paper"
    worst_weight: float = 0.8
    schedule: str = "none"
    step_size: int = 25
    step_gamma: float = 0.9
    plateau_patience: int = 20
    plateau_factor: float = 0.5
    plateau_threshold: float = 1e-4
    max_plateaus: int = 3
    scales: tuple[int, ...] = (1,)
    border: float = 0.0
    mode: str = "independent"
    intensity: str = "diffdrr"
    bone_multiplier: float = 2.5
    return_best: bool = False
    fail_drop: float = 0.0
    check_every: int = 50
    trajectory_every: int = 1

    def __post_init__(self):
        self.scales = tuple(int(s) for s in self.scales)
        if not (isinstance(self.iterations, int) and self.iterations >= 1):
            raise ValueError(f"iterations must be a positive integer, got {self.iterations!r}")
        for name in ("lr_rot", "lr_trans", "bone_multiplier"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive, got {v}")
        choices = {
            "similarity": ("ncc", "mncc"),
            "weighting": ("paper", "equal"),
            "schedule": ("none", "step", "plateau"),
            "mode": ("independent", "joint"),
            "intensity": ("diffdrr", "mu"),
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {getattr(self, name)!r}")
        if not 0 <= self.worst_weight <= 1:
            raise ValueError(f"worst_weight must be in [0, 1], got {self.worst_weight}")
        if not 0 <= self.patch_weight <= 1:
            raise ValueError(f"patch_weight must be in [0, 1], got {self.patch_weight}")
        if self.patch_size < 2:
            raise ValueError(f"patch_size must be >= 2, got {self.patch_size}")
        if not 0 <= self.border < 0.5:
            raise ValueError(f"border must be a fraction in [0, 0.5), got {self.border}")
        if not self.scales or any(s < 1 for s in self.scales):
            raise ValueError(f"scales must be downsampling factors >= 1, got {self.scales}")
        if len(self.scales) > self.iterations:
            raise ValueError(
                f"{len(self.scales)} scales need at least as many iterations, got {self.iterations}"
            )
        for name in ("step_size", "plateau_patience", "max_plateaus", "check_every", "trajectory_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not (0 < self.step_gamma <= 1 and 0 < self.plateau_factor < 1):
            raise ValueError("step_gamma must be in (0, 1] and plateau_factor in (0, 1)")

    @property
    def returned_iterate(self) -> str:
        """``"last iterate"`` or ``"best-similarity iterate"``: which pose a registration returns."""
        return "best-similarity iterate" if self.return_best else "last iterate"

    def iterations_per_scale(self) -> list[int]:
        n = len(self.scales)
        base = self.iterations // n
        return [base] * (n - 1) + [self.iterations - base * (n - 1)]


#: Named fine-registration recipes (:func:`register_preset`); every field not named is the paper's default.
#: ``paper``: the paper's §3B.3. ``diffpose``: DiffPose's test-time optimisation — multiscale NCC (global + 13 × 13
#: patches), Adam 7.5e-3 rad / 7.5 mm, StepLR(25, 0.9), 500 iterations (its single view needs no weighting).
#: ``robust``: multiscale NCC, coarse-to-fine (4, 2, 1) and StepLR; on simulated X-rays with another physics than
#: the DRRs' it lowered the paper's median error, without reaching its goal yet (docs/results.md).
REGISTER_PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "diffpose": {"similarity": "mncc", "schedule": "step", "lr_rot": 7.5e-3, "lr_trans": 7.5, "weighting": "equal"},
    "robust": {"similarity": "mncc", "scales": (4, 2, 1), "schedule": "step"},
}

#: The :class:`RegisterConfig` fields a preset may set (the command-line options that default to the preset's).
_PRESET_FIELDS = (
    "iterations", "lr_rot", "lr_trans", "similarity", "patch_size", "weighting", "worst_weight", "schedule",
    "scales", "return_best",
)  # fmt: skip


def register_preset(name: str, **overrides) -> RegisterConfig:
    """The :class:`RegisterConfig` of a named preset (:data:`REGISTER_PRESETS`), then ``overrides``."""
    if name not in REGISTER_PRESETS:
        raise ValueError(f"unknown registration preset {name!r}; choose one of {sorted(REGISTER_PRESETS)}")
    return RegisterConfig(**{**REGISTER_PRESETS[name], **overrides})


# ----------------------------------------------------------------------------------------------------------
# similarity, weights, optimiser
# ----------------------------------------------------------------------------------------------------------


def _zscore(x: torch.Tensor, eps: float = 1e-8, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Per-image z-score of ``(M, 1, H, W)`` (population std); with a ``mask`` (broadcast, float 0 / 1) the
    statistics come from the masked pixels and the result is 0 outside them."""
    flat = x.flatten(1)
    if mask is None:
        mu = flat.mean(1, keepdim=True)
        var = flat.var(1, unbiased=False, keepdim=True)
        return ((flat - mu) / torch.sqrt(var + eps)).view_as(x)
    w = mask.expand_as(x).flatten(1)
    n = w.sum(1, keepdim=True)
    mu = (flat * w).sum(1, keepdim=True) / n
    var = (((flat - mu) * w) ** 2).sum(1, keepdim=True) / n
    return ((flat - mu) * w / torch.sqrt(var + eps)).view_as(x)


def similarity_target(
    target: torch.Tensor,
    kind: str = "ncc",
    patch_size: int = 13,
    patch_weight: float = 0.5,
    mask: torch.Tensor | None = None,
):
    """Prepare fixed images once; returns ``sim(moving (M, 1, H, W)) → (M,)`` in ``[−1, 1]``.

    ``"ncc"``: the mean of the product of the z-scored images (population std), as :func:`mvreg.losses.ncc`.
    ``"mncc"``: ``(1 − w)·NCC + w·mean over every patch_size² window (stride 1) of the window's NCC``, both
    images z-scored globally first; window statistics by box filters (DiffDRR's patch NCC, computed without
    unfolding). Windows with no contrast contribute 0.

    Args:
        target: ``(M, 1, H, W)`` fixed images.
        mask: optional ``(H, W)`` bool: only these pixels count (statistics and sums; for ``"mncc"`` only the
            windows lying wholly inside it), e.g. :func:`mvreg.preprocess.border_mask` against collimators.
    """
    if target.ndim != 4 or target.shape[1] != 1:
        raise ValueError(f"target must be (M, 1, H, W), got {tuple(target.shape)}")
    m = None
    if mask is not None:
        if tuple(mask.shape) != tuple(target.shape[-2:]):
            raise ValueError(f"mask must be {tuple(target.shape[-2:])}, got {tuple(mask.shape)}")
        if not bool(mask.any()):
            raise ValueError("the similarity mask keeps no pixel")
        m = mask.to(device=target.device, dtype=torch.float32)[None, None]
    zt = _zscore(target.float(), mask=m)
    count = float(m.sum()) if m is not None else float(target.shape[-1] * target.shape[-2])
    if kind == "ncc":

        def sim(moving: torch.Tensor) -> torch.Tensor:
            return (_zscore(moving, mask=m) * zt).flatten(1).sum(1) / count

        return sim
    if kind != "mncc":
        raise ValueError(f"similarity must be 'ncc' or 'mncc', got {kind!r}")
    p = int(patch_size)
    if p > min(target.shape[-2:]):
        raise ValueError(
            f"patch size {p} exceeds the {target.shape[-2]}x{target.shape[-1]} image (choose a smaller --patch-size)"
        )
    eps = 1e-5  # DiffDRR's InstanceNorm eps, in units of the global variance (the images are z-scored)

    def box(x):
        return F.avg_pool2d(x, p, stride=1)

    mt = box(zt)
    vt = (box(zt * zt) - mt * mt).clamp_min(0)
    w = float(patch_weight)
    # windows wholly inside the mask (all of them without one)
    inside = None if m is None else (box(m) > 1 - 1e-6).float()
    n_windows = float(inside.sum()) if inside is not None else float(mt.shape[-1] * mt.shape[-2])
    if n_windows == 0:
        raise ValueError(f"no {p}x{p} window fits inside the similarity mask")

    def sim(moving: torch.Tensor) -> torch.Tensor:
        zm = _zscore(moving, mask=m)
        glob = (zm * zt).flatten(1).sum(1) / count
        mm = box(zm)
        vm = (box(zm * zm) - mm * mm).clamp_min(0)
        cov = box(zm * zt) - mm * mt
        local = cov / torch.sqrt((vm + eps) * (vt + eps))
        if inside is not None:
            local = local * inside
        return (1 - w) * glob + w * local.flatten(1).sum(1) / n_windows

    return sim


def view_weights(sim: torch.Tensor, kind: str = "paper", worst_weight: float = 0.8) -> torch.Tensor:
    """Per-view loss weights ``(G, N)`` from the similarities ``(G, N)`` (no gradient).

    ``"paper"``: the view with the lowest similarity of its group gets ``worst_weight`` (0.8), the others share
    ``1 − worst_weight`` (0.2 for two views); a single view gets 1. ``"equal"``: ``1/N`` each.
    """
    N = sim.shape[1]
    if kind == "equal" or N == 1:
        return torch.full_like(sim, 1.0 / N)
    if kind != "paper":
        raise ValueError(f"weighting must be 'paper' or 'equal', got {kind!r}")
    # (exact ties, which do not occur with real images, would give every tied view the larger weight)
    worst = sim <= sim.amin(1, keepdim=True)
    return torch.where(worst, worst_weight, (1 - worst_weight) / (N - 1)).to(sim.dtype)


def adam_update(x, grad, m, v, step: int, lr, *, betas=(0.9, 0.999), eps=1e-8, active=None):
    """One in-place Adam step (the update of ``torch.optim.Adam``) with an elementwise learning rate ``lr``
    (broadcast against ``x``) and an optional ``active`` mask (broadcast; inactive entries do not move and keep
    their moments). ``step`` counts from 1."""
    b1, b2 = betas
    m_new = b1 * m + (1 - b1) * grad
    v_new = b2 * v + (1 - b2) * grad * grad
    m_hat = m_new / (1 - b1**step)
    v_hat = v_new / (1 - b2**step)
    delta = lr * m_hat / (torch.sqrt(v_hat) + eps)
    if active is not None:
        mask = active.to(x.dtype)
        delta = delta * mask
        m_new = torch.where(active, m_new, m)
        v_new = torch.where(active, v_new, v)
    m.copy_(m_new)
    v.copy_(v_new)
    x.sub_(delta)


# ----------------------------------------------------------------------------------------------------------
# pose parametrisations
# ----------------------------------------------------------------------------------------------------------


@dataclass
class PoseModel:
    """``T[g, i] = A[g, i] · Exp(x[g, k] + d[g, i]) · B[g, i]`` (module docstring); mm and rad.

    Attributes:
        A, B: ``(G, N, 4, 4)`` float64 frames.
        offsets: ``(G, N, 6)`` known twists ``d`` (ω rad, v mm).
        x0: ``(G, K, 6)`` initial parameters; ``K = N`` (independent) or 1 (tied).
        center: ``(3,)`` world mm, set by :meth:`independent`: the rotation centre of its local frames (such a
            model is optimised by the closed-form tangent-space step).
    """

    A: torch.Tensor
    B: torch.Tensor
    offsets: torch.Tensor
    x0: torch.Tensor
    center: torch.Tensor | None = None

    @property
    def tied(self) -> bool:
        return self.x0.shape[1] == 1 and self.A.shape[1] > 1

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.A.shape[:2])

    def poses(self, x: torch.Tensor) -> torch.Tensor:
        """Parameters ``(G, K, 6)`` → poses ``T_world_from_cam (G, N, 4, 4)`` in ``x``'s dtype and device."""
        G, N = self.shape
        xi = x.expand(G, N, 6) + self.offsets.to(x)
        return self.A.to(x) @ se3.se3_exp(xi) @ self.B.to(x)

    def initial_poses(self) -> torch.Tensor:
        return self.poses(self.x0.double())

    @classmethod
    def independent(cls, T0: torch.Tensor, center) -> PoseModel:
        """One twist per view around ``T0 (G, N, 4, 4)``, rotating about ``center`` (world mm)."""
        T0 = torch.as_tensor(T0, dtype=torch.float64)
        if T0.ndim != 4 or T0.shape[-2:] != (4, 4):
            raise ValueError(f"initial poses must be (G, N, 4, 4), got {tuple(T0.shape)}")
        se3.check_transform(T0, "initial T_world_from_cam")
        c = torch.as_tensor(center, dtype=torch.float64, device=T0.device).reshape(1, 1, 3)
        A = se3.make_transform(T0[..., :3, :3], c.expand(*T0.shape[:2], 3))
        B = se3.inverse(A) @ T0
        G, N = T0.shape[:2]
        zeros = torch.zeros(G, N, 6, dtype=torch.float64, device=T0.device)
        return cls(A=A, B=B, offsets=zeros, x0=zeros.clone(), center=c.reshape(3).clone())

    @classmethod
    def tied_from_poses(cls, T0, A, B, offsets=None) -> PoseModel:
        """One shared twist per group: ``A (4, 4)`` or ``(G, N, 4, 4)``, ``B (N, 4, 4)`` or ``(G, N, 4, 4)``,
        ``offsets (G, N, 6)`` (default 0); ``x0`` = the mean over views of ``Log(A⁻¹ T0_i B_i⁻¹) − d_i`` for initial
        poses ``T0 (G, N, 4, 4)`` (each view's own estimate of the shared twist)."""
        T0 = torch.as_tensor(T0, dtype=torch.float64)
        G, N = T0.shape[:2]
        A = torch.as_tensor(A, dtype=torch.float64, device=T0.device).expand(G, N, 4, 4)
        B = torch.as_tensor(B, dtype=torch.float64, device=T0.device).expand(G, N, 4, 4)
        d = (
            torch.zeros(G, N, 6, dtype=torch.float64, device=T0.device)
            if offsets is None
            else offsets.double()
        )
        est = se3.se3_log(se3.inverse(A) @ T0 @ se3.inverse(B)) - d
        return cls(A=A.clone(), B=B.clone(), offsets=d.clone(), x0=est.mean(1, keepdim=True))

    @classmethod
    def tied_from_twists(cls, eps_hat, A, B, offsets=None) -> PoseModel:
        """One shared twist per group from per-view twist estimates ``ε̂ (G, N, 6)`` in ``A``'s frame:
        ``x0 = mean_i(ε̂_i − d_i)``."""
        eps_hat = torch.as_tensor(eps_hat, dtype=torch.float64)
        G, N = eps_hat.shape[:2]
        A = torch.as_tensor(A, dtype=torch.float64, device=eps_hat.device).expand(G, N, 4, 4)
        B = torch.as_tensor(B, dtype=torch.float64, device=eps_hat.device).expand(G, N, 4, 4)
        d = torch.zeros_like(eps_hat) if offsets is None else offsets.double()
        return cls(A=A.clone(), B=B.clone(), offsets=d.clone(), x0=(eps_hat - d).mean(1, keepdim=True))


# ----------------------------------------------------------------------------------------------------------
# the optimisation
# ----------------------------------------------------------------------------------------------------------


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
            "T_world_from_cam": (P, G, N, 4, 4), "lr_factor": (T, G)}`` tensors on the CPU.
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


# The six generators of se(3) in the twist order (ω, v): hat(ξ) = Σ_k ξ_k E_k.
_BASIS = torch.zeros(6, 4, 4, dtype=torch.float64)
_BASIS[0, 2, 1], _BASIS[0, 1, 2] = 1.0, -1.0
_BASIS[1, 0, 2], _BASIS[1, 2, 0] = 1.0, -1.0
_BASIS[2, 1, 0], _BASIS[2, 0, 1] = 1.0, -1.0
_BASIS[3, 0, 3] = _BASIS[4, 1, 3] = _BASIS[5, 2, 3] = 1.0


_CONSTANTS: dict = {}


def _constants(device, dtype):
    """The se(3) generators ``(6, 4, 4)`` and ``I₃`` on a device, made once (a per-iteration host → device copy
    would cost a transfer on every step)."""
    key = (str(device), dtype)
    if key not in _CONSTANTS:
        _CONSTANTS[key] = (_BASIS.to(device=device, dtype=dtype), torch.eye(3, dtype=dtype, device=device))
    return _CONSTANTS[key]


def exp_step(xi: torch.Tensor) -> torch.Tensor:
    """``Exp`` of twists ``(..., 6)`` → ``(..., 4, 4)``, equal to :func:`mvreg.se3.se3_exp` but without gradient
    support and with fewer operations (it runs once per iteration; launch overhead dominates on a GPU).

    The closed forms need no small-angle branch here: the coefficients of ``[ω]×²`` lose relative precision as
    ``θ → 0`` (absolute error ~ε/θ²) but multiply a term of size θ², so the result stays accurate to ~ε·‖v‖; the
    ``1e-300`` keeps ``θ = 0`` finite. Use float64."""
    w, v = xi[..., :3], xi[..., 3:]
    t2 = (w * w).sum(-1)[..., None, None] + 1e-300
    t = torch.sqrt(t2)
    sin, cos = torch.sin(t), torch.cos(t)
    a = sin / t
    b = (1 - cos) / t2
    c = (t - sin) / (t2 * t)
    basis, eye = _constants(xi.device, xi.dtype)
    W = torch.einsum("...k,kij->...ij", w, basis[:3, :3, :3])
    W2 = W @ W
    out = torch.zeros(*xi.shape[:-1], 4, 4, dtype=xi.dtype, device=xi.device)
    out[..., :3, :3] = eye + a * W + b * W2
    out[..., :3, 3] = ((eye + b * W + c * W2) @ v[..., None])[..., 0]
    out[..., 3, 3] = 1.0
    return out


class _LocalSteps:
    """Independent views, optimised in the tangent space at the current pose (a retraction on SE(3)):
    ``T ← C · Exp(δ) · C⁻¹ · T`` with ``C = [R_T, c]`` (the camera's axes at the rotation centre ``c``), so ``δ``'s
    rotation turns the camera about ``c`` (rad about its column / row / depth axes) and its translation moves it
    along them (mm). The gradient at ``δ = 0`` is ``∂L/∂δ_k = ⟨Cᵀ G (C⁻¹T)ᵀ, E_k⟩`` for ``G = ∂L/∂T``: no autograd
    through the exponential. The state is float64; renders get float32."""

    def __init__(self, T0: torch.Tensor, center: torch.Tensor, device):
        self.state = T0.to(device=device, dtype=torch.float64).clone()
        self.c = torch.as_tensor(center, dtype=torch.float64, device=device)
        self.basis, self.eye = _constants(device, torch.float64)
        self.shape = tuple(T0.shape[:2]) + (6,)
        self.rows_are_views = True

    def poses(self):
        leaf = self.state.float().requires_grad_(True)
        return leaf, leaf

    def _frames(self):
        """``C = [R, c]`` and ``B = C⁻¹ T = [I, b]`` with ``b = Rᵀ (t − c)``, B's rotation exactly the identity (a
        computed ``Rᵀ R`` would feed R's round-off back into R at every step and make it grow geometrically)."""
        R, t = self.state[..., :3, :3], self.state[..., :3, 3]
        C = self.state.clone()
        C[..., :3, 3] = self.c
        b = (R.transpose(-1, -2) @ (t - self.c)[..., None])[..., 0]
        B = torch.zeros_like(self.state)
        B[..., :3, :3] = self.eye
        B[..., :3, 3] = b
        B[..., 3, 3] = 1.0
        return C, b, B

    def grad(self, loss, leaf):
        (G,) = torch.autograd.grad(loss, leaf)
        C, b, B = self._frames()
        self._cache = (C, b)
        M = C.transpose(-1, -2) @ G.double() @ B.transpose(-1, -2)
        return torch.einsum("...ij,kij->...k", M, self.basis)

    def apply(self, delta):
        # C · Exp(δ) · [I, b] = [R R_E, R (R_E b + t_E) + c]
        C, b = self._cache
        E = exp_step(delta)
        R = C[..., :3, :3]
        new = torch.zeros_like(self.state)
        new[..., :3, :3] = R @ E[..., :3, :3]
        new[..., :3, 3] = (R @ (E[..., :3, :3] @ b[..., None] + E[..., :3, 3:]))[..., 0] + self.c
        new[..., 3, 3] = 1.0
        self.state = new

    def final(self, state):
        return state


class _TiedSteps:
    """A general :class:`PoseModel` (e.g. views tied through known twists), differentiated by autograd through
    ``A · Exp(x + d) · B``; Adam acts on ``x`` directly."""

    def __init__(self, model: PoseModel, device):
        self.model = model
        self.fast = PoseModel(
            A=model.A.to(device, torch.float32),
            B=model.B.to(device, torch.float32),
            offsets=model.offsets.to(device, torch.float32),
            x0=model.x0,
        )
        self.state = model.x0.to(device=device, dtype=torch.float32).clone()
        self.shape = tuple(self.state.shape)
        self.rows_are_views = self.state.shape[1] == model.shape[1]

    def poses(self):
        leaf = self.state.detach().requires_grad_(True)
        return self.fast.poses(leaf), leaf

    def grad(self, loss, leaf):
        (g,) = torch.autograd.grad(loss, leaf)
        return g

    def apply(self, delta):
        self.state = self.state + delta.to(self.state.dtype)

    def final(self, state):
        return self.model.poses(state.double().to(self.model.A.device))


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
    """
    import warp_drr

    cfg = RegisterConfig() if cfg is None else cfg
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
    status, reasons = [], []
    K = detector.K
    img_end = img_end.view(G, N, H, W)
    for g in range(G):
        row_s, row_r = [], []
        for i in range(N):
            problems = _pose_problems(T_end[g, i], img_end[g, i], detector, K, tuple(volume.shape), affine)
            if not problems and float(sim_end[g, i]) < float(sim0[g, i]) - cfg.fail_drop:
                problems.append(
                    f"the similarity fell from {float(sim0[g, i]):.4f} to {float(sim_end[g, i]):.4f}"
                )
            row_s.append("failed" if problems else "ok")
            row_r.append("; ".join(problems))
        status.append(row_s)
        reasons.append(row_r)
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
    ``cfg.intensity`` with ``cfg.bone_multiplier``, on the scene's device."""
    from .scene import intensity_volume

    return intensity_volume(scene.hu, cfg.intensity, cfg.bone_multiplier)


# ----------------------------------------------------------------------------------------------------------
# checkpoints and the coarse (regressor) stage
# ----------------------------------------------------------------------------------------------------------


def check_geometry(trained, detector, *, what: str = "the images", tol_mm: float = 0.05) -> None:
    """Raise ``ValueError`` unless ``detector`` covers the same field as the ``trained`` one (any resolution):
    the same source-to-detector distance, detector extent and principal point, in mm."""

    def field_mm(det):
        return (
            det.sdd,
            det.height * det.row_spacing,
            det.width * det.col_spacing,
            (det.cx + 0.5) * det.col_spacing - det.width * det.col_spacing / 2,
            (det.cy + 0.5) * det.row_spacing - det.height * det.row_spacing / 2,
        )

    a, b = field_mm(trained), field_mm(detector)
    labels = (
        "sdd",
        "detector height",
        "detector width",
        "principal point x offset",
        "principal point y offset",
    )
    bad = [
        f"{n}: trained {x:.3f} mm, {what} {y:.3f} mm" for n, x, y in zip(labels, a, b) if abs(x - y) > tol_mm
    ]
    if bad:
        raise ValueError(
            f"the checkpoint was trained on another geometry than {what}: "
            + "; ".join(bad)
            + " (crop / resize the images to the trained field, or train on this geometry)"
        )


def check_ct(reference: dict[str, Any], scene, path: str = "checkpoint") -> None:
    """Raise ``ValueError`` if the scene's CT is not the one the checkpoint was trained on (shape and affine)."""
    shape = reference.get("volume_shape")
    if shape is not None and list(shape) != list(scene.hu.shape):
        raise ValueError(
            f"{path} was trained on a CT of shape {tuple(shape)} ({reference.get('source')}), but the CT given is "
            f"{tuple(scene.hu.shape)} ({scene.source}): a pose regressor is patient-specific"
        )
    affine = reference.get("affine")
    if affine is not None and not torch.allclose(
        torch.as_tensor(affine).double(), scene.affine.cpu(), atol=1e-4
    ):
        raise ValueError(
            f"{path} was trained on a CT with another affine ({reference.get('source')}) than the one given "
            f"({scene.source})"
        )


@torch.no_grad()
def predict_twists(model: torch.nn.Module, images: torch.Tensor, size: int) -> torch.Tensor:
    """The regressor's twists ``ε̂ (M, 6)`` (float64) for images ``(M, 1, H, W)``, resized to ``size``² first."""
    x = resize(images.float(), (size, size)) if tuple(images.shape[-2:]) != (size, size) else images.float()
    return model(x).double()


# ----------------------------------------------------------------------------------------------------------
# command line
# ----------------------------------------------------------------------------------------------------------


def _add_register_options(p: argparse.ArgumentParser, *, simulated: bool = False) -> None:
    """The :class:`RegisterConfig` options (shared with ``mvreg.evaluate``; ``simulated=True`` leaves the DRR
    intensity and bone multiplier unset, for the caller to match them to its simulation)."""
    d = RegisterConfig()
    g = p.add_argument_group("fine registration (defaults: the --preset's; paper: the paper's)")
    g.add_argument(
        "--preset",
        choices=tuple(REGISTER_PRESETS),
        default="paper",
        help="paper: the paper's refinement (reproducible default); diffpose: DiffPose's (mncc, StepLR, "
        "7.5e-3 / 7.5); robust: measured best on X-rays whose physics differ from the DRRs'. Options below "
        "override single settings",
    )
    g.add_argument("--iterations", type=int, help=f"optimisation steps (over all scales; paper: {d.iterations})")
    g.add_argument("--lr-rot", type=float, help=f"Adam learning rate of the rotation, rad (paper: {d.lr_rot})")
    g.add_argument(
        "--lr-trans", type=float, help=f"Adam learning rate of the translation, mm (paper: {d.lr_trans})"
    )
    g.add_argument(
        "--similarity", choices=("ncc", "mncc"), help="NCC (paper) or DiffPose's multiscale NCC"
    )
    g.add_argument("--patch-size", type=int, help=f"window of the mncc patch term, px ({d.patch_size})")
    g.add_argument(
        "--weighting",
        choices=("paper", "equal"),
        help="paper: per iteration the view with the lower similarity weighted --worst-weight, the other the rest",
    )
    g.add_argument("--worst-weight", type=float, help=f"the paper's {d.worst_weight}")
    g.add_argument(
        "--schedule",
        choices=("none", "step", "plateau"),
        help="learning-rate schedule: none (the paper), step (StepLR 25, 0.9: DiffPose), plateau (+ early stop)",
    )
    g.add_argument(
        "--border",
        type=float,
        default=None if simulated else d.border,
        help="outer fraction of each side the similarity ignores (collimator shutters)"
        + ("; default: the simulation's maximum --collimation" if simulated else ""),
    )
    g.add_argument(
        "--scales",
        help="coarse-to-fine downsampling factors, e.g. 4,2,1 (iterations split equally; paper: 1)",
    )
    g.add_argument(
        "--mode",
        choices=("independent", "joint"),
        default=d.mode,
        help="independent: one pose per view (the paper); joint: one shared pose tied through the views' known "
        "relation (the rig for fixed PA + LAT views; for temporal views --twists, oracle twists: the true twists "
        "between the views, which real pairs do not have)",
    )
    g.add_argument(
        "--drr-intensity",
        choices=("diffdrr", "mu"),
        default=None if simulated else d.intensity,
        help="what the DRRs integrate: DiffDRR's bone-weighted density or linear attenuation (mm^-1)"
        + (
            "; default: the simulation's model on simulated X-rays, diffdrr on DeepFluoro"
            if simulated
            else ""
        ),
    )
    g.add_argument(
        "--bone-multiplier",
        type=float,
        default=None if simulated else d.bone_multiplier,
        help="bone contrast of the DRRs"
        + ("; default: --sim-bone on simulated X-rays, 2.5 on DeepFluoro" if simulated else ""),
    )
    g.add_argument(
        "--return-iterate",
        choices=("last", "best"),
        help="the pose returned: the last iterate (the paper's method) or the one with the best similarity of "
        "the last scale",
    )
    g.add_argument(
        "--trajectory-every", type=int, default=d.trajectory_every, help="record poses every N iterations"
    )


def register_config_from_args(args: argparse.Namespace) -> RegisterConfig:
    """The :class:`RegisterConfig` of ``--preset``, with every option given on the command line applied over it."""
    given = {}
    if args.scales is not None:
        try:
            given["scales"] = tuple(int(s) for s in str(args.scales).split(",") if s.strip())
        except ValueError:
            raise ValueError(f"--scales must be comma-separated integers, got {args.scales!r}") from None
    if args.return_iterate is not None:
        given["return_best"] = args.return_iterate == "best"
    for name in _PRESET_FIELDS:
        if name not in given and getattr(args, name, None) is not None:
            given[name] = getattr(args, name)
    return register_preset(
        args.preset,
        **given,
        border=args.border,
        mode=args.mode,
        # unset (no option, no simulation physics record): the paper's DRRs
        intensity=RegisterConfig.intensity if args.drr_intensity is None else args.drr_intensity,
        bone_multiplier=RegisterConfig.bone_multiplier if args.bone_multiplier is None else args.bone_multiplier,
        trajectory_every=args.trajectory_every,
    )


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m mvreg.register",
        description=(
            "Register one or more X-rays to a CT: initial poses from a trained regressor (--checkpoint) or given "
            "(--init-poses), then the paper's multi-view fine registration. Writes a JSON file with every view's "
            "T_world_from_cam (mm), similarity, iterations, time and trajectory. See docs/registration.md."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    src = p.add_argument_group("initialisation")
    src.add_argument(
        "--checkpoint", metavar="PT", help="mvreg.train model.pt / last.pt: the coarse poses (and CT)"
    )
    src.add_argument(
        "--init-from-dicom",
        action="store_true",
        help="initial poses from the DICOM X-rays' C-arm tags (positioner angles, source-patient distance); "
        "convention in mvreg.carm",
    )
    src.add_argument(
        "--isocenter", metavar="X,Y,Z", help="with --init-from-dicom: the C-arm isocentre, world mm (default: CT centre)"
    )
    src.add_argument(
        "--init-poses",
        metavar="JSON",
        help="initial T_world_from_cam per view (mvreg.simulate / register JSON)",
    )
    ct = p.add_argument_group("CT (default: the checkpoint's, else the built-in phantom)")
    ct.add_argument(
        "--volume", metavar="PATH", help="CT in HU: NIfTI, or with the formats extra a DICOM series folder, NRRD, MHA / MHD; or a DeepFluoro .h5 file (with --specimen)"
    )
    ct.add_argument("--specimen", metavar="ID", help="DeepFluoro specimen: paper number 1-6 or group name")
    ct.add_argument(
        "--landmarks", metavar="PATH", help="landmarks (CSV / JSON, world mm) for errors and figures"
    )
    ct.add_argument("--phantom-shape", type=int, default=64, help="phantom voxels per side (no checkpoint)")
    ct.add_argument("--phantom-seed", type=int, default=0, help="phantom seed (no checkpoint)")
    im = p.add_argument_group("X-rays")
    im.add_argument("--images", nargs="+", metavar="FILE", help=".npy, 16-bit .png / .tif, or .dcm (pydicom)")
    im.add_argument(
        "--projections",
        metavar="I,J",
        help="DeepFluoro projection numbers of --specimen (images, detector, truth)",
    )
    im.add_argument(
        "--detector",
        metavar="JSON",
        help="the images' detector {height, width, sdd, row_spacing, col_spacing, cx, cy} (mm, px); default: "
        "DICOM tags, else the checkpoint's detector",
    )
    im.add_argument(
        "--preprocess",
        choices=("auto", "deepfluoro", "none"),
        default="auto",
        help="deepfluoro: crop 1436, blur 5x5 s=1, log(65487) - log(I), min-max (DiffPose); none: min-max only; "
        "auto: deepfluoro for --projections, none otherwise",
    )
    im.add_argument("--crop", type=int, help="centre-crop to this many pixels (overrides the recipe)")
    im.add_argument("--blur", type=float, help="Gaussian blur sigma, px (overrides the recipe; 0: none)")
    im.add_argument("--log-i0", type=float, help="log transform with this I0 (overrides the recipe)")
    im.add_argument("--no-log", action="store_true", help="no log transform (images already line integrals)")
    im.add_argument(
        "--size", type=int, help="working resolution, px (default: the checkpoint's, else the images')"
    )
    tie = p.add_argument_group("views")
    tie.add_argument(
        "--fixed-views",
        action="store_true",
        help="the two views are a fixed PA + LAT rig (rotated by --theta)",
    )
    tie.add_argument("--theta", type=float, default=90.0, help="rig angle between the fixed views, degrees")
    tie.add_argument(
        "--twists",
        metavar="JSON",
        help="known per-view twists of temporal views ('twists' of mvreg.simulate's truth): oracle twists, "
        "which real pairs do not have",
    )
    _add_register_options(p)
    out = p.add_argument_group("output")
    out.add_argument(
        "--true-poses", metavar="JSON", help="true poses: report errors (3D mTRE, mean projection distance, DiffPose evaluator, rotation ...)"
    )
    out.add_argument(
        "--out", default="runs/register/result.json", metavar="JSON", help="result file (atomic)"
    )
    out.add_argument("--figures", metavar="DIR", help="PNG figures (needs matplotlib)")
    out.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:K")
    out.add_argument("--method", choices=("siddon", "trilinear"), help="renderer (default: the checkpoint's)")
    out.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: default)")
    out.add_argument(
        "--progress",
        choices=("auto", "on", "off"),
        default="auto",
        help="progress lines on stderr (auto: only on a terminal)",
    )
    p.add_argument(
        "--config",
        metavar="FILE",
        help="TOML, YAML or JSON file of options (option = value, top level or under [register]); "
        "options given on the command line win",
    )
    # Unset unless given: by default the DRR matches the physics a simulation's truth.json records.
    p.set_defaults(drr_intensity=None, bone_multiplier=None)
    return p


def _device(name: str) -> torch.device:
    from ._cli import parse_device

    return parse_device(name)


def _scene_config(args, ckpt):
    """The training config whose data / detector / sampling sections describe the CT (checkpoint or CLI)."""
    from . import config as C

    cfg = ckpt["config"] if ckpt is not None else C.preset("cpu")
    cfg = C.from_dict(C.to_dict(cfg))  # a copy
    if args.volume is not None:
        cfg.data.volume = args.volume
        cfg.data.specimen = args.specimen
    elif args.specimen is not None:
        raise ValueError("--specimen needs --volume FILE.h5 (the DeepFluoro file)")
    if args.landmarks is not None:
        cfg.data.landmarks = args.landmarks
    if ckpt is None:
        cfg.data.phantom_shape = (args.phantom_shape,) * 3
        cfg.data.phantom_seed = args.phantom_seed
        if args.fixed_views:
            cfg.sampling.mode = "fixed"
            cfg.sampling.fixed_theta = math.radians(args.theta)
    if args.method is not None:
        cfg.data.method = args.method
    return cfg.validate()


def _load_views(args, scene, ckpt):
    """Images ``(N, H, W)`` as read, their detector, names, truth poses or None, preprocessing recipe."""
    from . import preprocess as P

    truth = None
    if args.projections is not None:
        from .data.deepfluoro import DeepFluoroFile

        if args.images:
            raise ValueError("give either --images or --projections, not both")
        if args.volume is None or args.specimen is None:
            raise ValueError("--projections needs --volume FILE.h5 and --specimen")
        ids = [int(s) for s in args.projections.split(",") if s.strip()]
        with DeepFluoroFile(args.volume) as f:
            projs = [f.projection(args.specimen, i) for i in ids]
        dets = {(p.detector.cx, p.detector.cy) for p in projs}
        if len(dets) != 1:
            raise ValueError(
                "the projections' principal points differ after their rotations; register them apart"
            )
        images = [torch.from_numpy(p.image) for p in projs]
        detector = projs[0].detector
        names = [f"{projs[0].specimen}/{p.index:03d}" for p in projs]
        truth = torch.stack([p.T_world_from_cam for p in projs])
        recipe = P.DEEPFLUORO if args.preprocess in ("auto", "deepfluoro") else P.NONE
    else:
        if not args.images:
            raise ValueError("give the X-rays: --images FILE [FILE ...] (or DeepFluoro --projections)")
        loaded = [P.load_image(f) for f in args.images]
        images = [torch.from_numpy(a) for a, _ in loaded]
        names = [Path(f).name for f in args.images]
        shapes = {tuple(a.shape) for a in images}
        if len(shapes) != 1:
            raise ValueError(f"the images must share one size, got {sorted(shapes)}")
        if args.detector is not None:
            detector = detector_from_dict(read_json(args.detector, "detector file"))
        elif all("sdd" in m and "row_spacing" in m for _, m in loaded):
            import warp_drr

            m = loaded[0][1]
            detector = warp_drr.Detector(
                m["height"], m["width"], m["sdd"], m["row_spacing"], m["col_spacing"]
            )
        elif ckpt is not None:
            detector = scene.detector
        else:
            raise ValueError("the images' detector geometry is unknown: give --detector JSON")
        recipe = P.DEEPFLUORO if args.preprocess == "deepfluoro" else P.NONE
    recipe = dataclasses.replace(recipe)
    if args.crop is not None:
        recipe.crop = args.crop
    if args.blur is not None:
        recipe.blur_sigma = args.blur or None
    if args.log_i0 is not None:
        recipe.log_i0 = args.log_i0
    if args.no_log:
        recipe.log_i0 = None
    if args.size is not None:
        recipe.size = args.size
    elif ckpt is not None:
        recipe.size = ckpt["config"].detector.size
    stack = torch.stack(images)
    if tuple(stack.shape[-2:]) != (detector.height, detector.width):
        raise ValueError(
            f"the images are {stack.shape[-2]}x{stack.shape[-1]} pixels but the detector is "
            f"{detector.height}x{detector.width}"
        )
    if args.true_poses is not None:
        truth = read_poses(args.true_poses, len(images))
    return stack, detector, names, truth, recipe


def _errors_json(T_true, T_est, scene, detector) -> list[dict[str, float]]:
    from . import metrics as M

    e = M.pose_errors(T_true, T_est, scene.points, detector)
    return [{k: float(v[i]) for k, v in e.items()} for i in range(T_true.shape[0])]


def _poses_from_dicom(args, scene) -> torch.Tensor:
    """``--init-from-dicom``: each image's pose ``(N, 4, 4)`` from its C-arm tags (:mod:`mvreg.carm`), about
    ``--isocenter`` (world mm) or the CT centre."""
    from .carm import carm_from_dicom, pose_from_carm

    if args.projections is not None or not args.images:
        raise ValueError("--init-from-dicom needs the X-rays as DICOM files (--images a.dcm b.dcm)")
    if args.isocenter is not None:
        try:
            iso = torch.tensor([float(v) for v in args.isocenter.split(",")], dtype=torch.float64)
            assert iso.shape == (3,) and torch.isfinite(iso).all()
        except (ValueError, AssertionError):
            raise ValueError(f"--isocenter must be X,Y,Z (world mm), got {args.isocenter!r}") from None
    else:
        iso = _volume_box(tuple(scene.hu.shape), scene.affine)[0].double().cpu()
    poses = []
    for f in args.images:
        g = carm_from_dicom(f)
        poses.append(pose_from_carm(g["primary_deg"], g["secondary_deg"], g["sod_mm"], iso, world=scene.world))
    return torch.stack(poses)


def simulation_physics(path) -> dict[str, Any] | None:
    """The ``"physics"`` record of an ``mvreg.simulate`` ``truth.json`` (``{"intensity": "mu",
    "bone_multiplier": 1.0, ...}``: what its X-rays integrate), or ``None`` when the file has none."""
    data = read_json(path, "poses file")
    phys = data.get("physics") if isinstance(data, dict) else None
    if phys is None:
        return None
    if not isinstance(phys, dict) or phys.get("intensity") not in ("diffdrr", "mu"):
        raise ValueError(f"{path}: 'physics' must name an intensity 'diffdrr' or 'mu', got {phys!r}")
    try:
        phys["bone_multiplier"] = float(phys.get("bone_multiplier", 1.0))
    except (TypeError, ValueError):
        raise ValueError(f"{path}: physics.bone_multiplier must be a number, got {phys!r}") from None
    return phys


def _physics_defaults(args: argparse.Namespace) -> None:
    """Fill an unset ``--drr-intensity`` / ``--bone-multiplier``: from the simulation's physics recorded in the
    ``--init-poses`` or ``--true-poses`` file, else the paper's defaults (DiffDRR density, bone × 2.5)."""
    phys = None
    for path in (getattr(args, "init_poses", None), getattr(args, "true_poses", None)):
        if path is not None and phys is None:
            phys = simulation_physics(path)
    d = RegisterConfig()
    if getattr(args, "drr_intensity", None) is None:
        args.drr_intensity = phys["intensity"] if phys else d.intensity
    if getattr(args, "bone_multiplier", None) is None:
        args.bone_multiplier = phys["bone_multiplier"] if phys else d.bone_multiplier


def run(args: argparse.Namespace) -> dict[str, Any]:
    """The command: returns the result document (also written to ``args.out``)."""
    from .scene import build_scene_from_config

    if args.threads:
        torch.set_num_threads(args.threads)
    device = _device(args.device)
    _physics_defaults(args)
    reg_cfg = register_config_from_args(args)
    init_dicom = getattr(args, "init_from_dicom", False)
    if args.checkpoint is None and args.init_poses is None and not init_dicom:
        raise ValueError(
            "initial poses are needed: --checkpoint (a trained regressor), --init-poses JSON or --init-from-dicom"
        )
    if init_dicom and args.init_poses is not None:
        raise ValueError("give either --init-poses or --init-from-dicom, not both")
    ckpt = load_checkpoint(args.checkpoint) if args.checkpoint else None
    cfg = _scene_config(args, ckpt)
    t0 = time.perf_counter()
    scene = build_scene_from_config(cfg, device)
    if ckpt is not None:
        check_ct(ckpt["reference"], scene, ckpt["path"])
    raw, detector, names, truth, recipe = _load_views(args, scene, ckpt)
    images, det = recipe.apply(raw, detector)
    N = images.shape[0]
    fixed = cfg.sampling.mode == "fixed"
    if fixed and N != 2:
        raise ValueError(f"fixed PA + LAT views need exactly 2 images, got {N}")
    eps_hat = None
    if ckpt is not None:
        trained = detector_from_dict(ckpt["reference"]["detector"])
        check_geometry(trained, det, what="the preprocessed images")
        model = load_regressor(ckpt, device)
        eps_hat = predict_twists(model, images[:, None].to(device), trained.height).cpu()
        eps_in = eps_hat[None] if fixed else eps_hat
        T0 = scene.poses(eps_in.to(device)).reshape(N, 4, 4).cpu().double()
    if args.init_poses is not None:
        T0 = read_poses(args.init_poses, N)
        eps_hat = None
    if init_dicom:
        T0 = _poses_from_dicom(args, scene)
        eps_hat = None
    center = _volume_box(tuple(scene.hu.shape), scene.affine)[0]
    A = scene.T_world_from_iso.cpu()
    if reg_cfg.mode == "independent":
        pm = PoseModel.independent(T0[None], center)
    elif fixed:
        refs = scene.view_references(N).cpu()
        pm = (
            PoseModel.tied_from_twists(eps_hat[None], A, refs)
            if eps_hat is not None
            else PoseModel.tied_from_poses(T0[None], A, refs)
        )
    else:
        if args.twists is None:
            raise ValueError(
                "--mode joint for temporal views needs their known twists (--twists JSON), or --fixed-views"
            )
        tw = read_twists(args.twists, N)
        d = (tw - tw[:1])[None]
        refs = scene.view_references(N).cpu()
        pm = (
            PoseModel.tied_from_twists(eps_hat[None], A, refs, d)
            if eps_hat is not None
            else PoseModel.tied_from_poses(T0[None], A, refs, d)
        )
    volume = registration_volume(scene, reg_cfg)
    setup_s = time.perf_counter() - t0
    res = register(
        volume,
        scene.affine,
        det,
        images[:, None][None].to(device),
        pm,
        reg_cfg,
        method=cfg.data.method,
        progress=Progress("mvreg.register", getattr(args, "progress", "auto")),
    )
    doc = {
        "format": RESULT_FORMAT,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "command": "python -m mvreg.register " + " ".join(sys.argv[1:]) if sys.argv else "",
        "ct": scene.source,
        "world": scene.world,
        "images": names,
        "detector": detector_dict(det),
        "preprocess": recipe.describe(),
        "initialisation": "regressor " + ckpt["path"]
        if ckpt is not None and args.init_poses is None
        else "given poses",
        "views_relation": "fixed PA+LAT rig" if fixed else "temporal",
        "config": asdict(reg_cfg),
        "preset": args.preset,
        "returned": reg_cfg.returned_iterate,
        "device": str(device),
        "load_s": setup_s,
        **res.group_json(0, names),
    }
    if init_dicom:
        doc["initialisation"] = "DICOM C-arm tags (mvreg.carm)"
    if eps_hat is not None:
        for i, v in enumerate(doc["views"]):
            v["twist_regressor"] = eps_hat[i].tolist()
    if truth is not None:
        before = _errors_json(truth, res.T_initial[0], scene, det)
        after = _errors_json(truth, res.T_world_from_cam[0], scene, det)
        for v, b, a in zip(doc["views"], before, after):
            v["errors_initial"], v["errors"] = b, a
    write_json_atomic(args.out, doc)
    if args.figures:
        from . import viz

        try:
            viz.registration_figures(args.figures, scene, det, images, res, truth, names, volume)
        except ImportError as exc:
            print(f"mvreg.register: figures skipped: {exc}", file=sys.stderr)
    return doc


def _summary(doc: dict[str, Any]) -> str:
    lines = [
        (
            f"[mvreg.register] {doc['ct']} | {len(doc['views'])} view(s) | {doc['iterations']} iterations in "
            f"{doc['time_s']:.2f} s on {doc['device']} | status {doc['status']}"
        )
    ]
    for v in doc["views"]:
        line = f"  {v['name']}: similarity {v['similarity_initial']:.4f} -> {v['similarity']:.4f} | {v['status']}"
        if v["reason"]:
            line += f" ({v['reason']})"
        if "errors" in v:
            b, a = v["errors_initial"], v["errors"]
            line += (
                f" | 3D mTRE {b['mtre_3d_mm']:.2f} -> {a['mtre_3d_mm']:.2f} mm, mean projection distance "
                f"{b['mrpe_mm']:.2f} -> {a['mrpe_mm']:.2f} mm, DiffPose evaluator (x0.194) "
                f"{b['diffpose_error']:.3f} -> {a['diffpose_error']:.3f}"
            )
        lines.append(line)
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Exit status 0: registered; 1: a view's registration failed (reported in the result file); 2: bad input."""
    parser = build_parser()
    try:
        argv = argv_with_config(parser, argv, "register")
    except (FileNotFoundError, ValueError) as exc:
        print(f"mvreg.register: error: {exc}", file=sys.stderr)
        return 2
    args = parser.parse_args(argv)
    try:
        doc = run(args)
    except (FileNotFoundError, ValueError, ImportError) as exc:
        print(f"mvreg.register: error: {exc}", file=sys.stderr)
        return 2
    print(_summary(doc))
    print(f"[mvreg.register] wrote {args.out}")
    return 0 if doc["status"] == "ok" else 1


if __name__ == "__main__":
    sys.exit(main())
