"""Where a registration starts: the one place the command line (:mod:`.cli`) and evaluation
(:mod:`mvreg.evaluate.cases`) decide the starting :class:`~.poses.PoseModel` of a group of views.

The start poses ``T0`` come from one source — given poses, DICOM C-arm angles, or a regressor's twists
``eps_hat`` (run only when its estimate is used) — and :func:`start_model` turns them into the model the
registration optimises: with ``hypotheses = "cross"`` and a regressor's estimates each view (joint: each
group) first starts from the best-scoring of every view's estimate carried through the views' known relation
(:mod:`.hypotheses`), then :meth:`~.poses.PoseModel.for_scene` parametrises the starts in the config's mode."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .config import RegisterConfig
from .poses import PoseModel


@dataclass
class Start:
    """The starting point of a registration of ``G`` groups of ``N`` views.

    Attributes:
        model: the :class:`~.poses.PoseModel` the registration optimises.
        T0: ``(G, N, 4, 4)`` float64 its start poses (mm).
        eps_start: ``(G, N, 6)`` the twists those poses come from (the regressor's, or the chosen
            hypotheses), or ``None`` for given poses.
        choice: with cross-view hypotheses, the :class:`~.hypotheses.HypothesisChoice` (which hypothesis each
            view starts from, every hypothesis' score); else ``None``.
        disagreement_mm: with cross-view hypotheses, ``(G, N, N)`` the 3D distance between each view's own
            estimate and each partner's (:func:`~.hypotheses.disagreement_mm`); else ``None``.
    """

    model: PoseModel
    T0: torch.Tensor
    eps_start: torch.Tensor | None = None
    choice: object | None = None
    disagreement_mm: torch.Tensor | None = None


def start_model(scene, cfg: RegisterConfig, T0: torch.Tensor, *, eps_hat: torch.Tensor | None = None,
                fixed: bool = False, twists: torch.Tensor | None = None, targets: torch.Tensor | None = None,
                detector=None, volume: torch.Tensor | None = None, method: str = "siddon",
                bone: torch.Tensor | None = None) -> Start:
    """The start of registering ``scene``'s views by ``cfg``.

    Args:
        scene: the :class:`mvreg.scene.Scene` (its CT, iso-centre frame, the views' references).
        cfg: the :class:`~.config.RegisterConfig` (its ``mode``, ``hypotheses`` and the similarity the
            hypotheses are scored by).
        T0: ``(G, N, 4, 4)`` the start poses (mm): given, from DICOM, or ``scene.poses(eps_hat)``.
        eps_hat: ``(G, N, 6)`` the regressor's twists when ``T0`` comes from them, else ``None``.
        fixed: the views are a fixed PA + LAT rig.
        twists: ``(G, N, 6)`` the temporal views' known twists (their relation), or ``None``; the joint mode
            and the cross-view hypotheses of temporal views need them.
        targets, detector, volume, method, bone: the ``(G, N, 1, H, W)`` X-rays, their detector, what the DRRs
            integrate, the renderer and the bone voxels: what the cross-view hypotheses are scored on.

    Raises:
        ValueError: the joint mode of temporal views without their twists; cross-view hypotheses of temporal
            views without their relation.
    """
    T0 = torch.as_tensor(T0, dtype=torch.float64)
    if cfg.mode == "joint" and not fixed and twists is None:
        raise ValueError(
            "joint registration (--mode joint, or --preset rig) of temporal views needs their known twists "
            "(--twists JSON), or --fixed-views"
        )
    start = Start(model=None, T0=T0, eps_start=eps_hat)
    if cfg.hypotheses == "cross" and eps_hat is not None:  # where a regressor gave the estimates
        start = _cross_view_start(scene, cfg, eps_hat, fixed, twists, targets, detector, volume, method, bone)
    start.model = PoseModel.for_scene(scene, start.T0, mode=cfg.mode, fixed=fixed, twists=twists,
                                      eps_hat=start.eps_start)  # fmt: skip
    return start


def _cross_view_start(scene, cfg, eps_hat, fixed, twists, targets, detector, volume, method, bone) -> Start:
    """The starts chosen among every view's estimate carried through the views' relation."""
    from .hypotheses import choose_for_scene

    offsets = None
    if not fixed:
        if twists is None:
            raise ValueError(
                "--hypotheses cross needs the views' relation: --fixed-views, or the temporal views' --twists JSON"
            )
        tw = torch.as_tensor(twists, dtype=torch.float64)
        offsets = tw - tw[:, :1]
    choice, gap = choose_for_scene(scene, volume, detector, targets.to(volume.device), eps_hat, cfg,
                                   offsets=offsets, method=method, bone=bone)  # fmt: skip
    T0 = scene.poses(choice.eps_start.to(scene.device)).cpu().double()
    return Start(model=None, T0=T0, eps_start=choice.eps_start, choice=choice, disagreement_mm=gap)
