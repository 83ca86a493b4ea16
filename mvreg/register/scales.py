"""One registration's scales and trajectory: the renders and similarities of the full resolution and of every
coarser scale (:class:`Scales`), and the per-iteration log the result reports (:class:`TrajectoryLog`)."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from ..preprocess import border_mask, resize, resize_detector
from .similarity import bone_fit, similarity_target


class Scales:
    """The renders and similarities of one registration: full resolution and every coarser level of
    ``cfg.levels`` (a DRR on the resized detector, the resized targets, the patch window scaled with the image),
    and, with ``fit_bone``, the bone factors of the last similarity evaluated (``fitted["factor"]``)."""

    def __init__(self, problem, targets, cfg):
        """``problem``: the :class:`~.problem.RegistrationProblem`; ``targets`` its checked ``(G · N, 1, H, W)``
        targets; ``cfg`` the :class:`~.config.LocalConfig`."""
        device = problem.device
        detector = problem.detector
        H, W = detector.height, detector.width
        self.G, self.N = problem.shape
        sim = cfg.similarity
        self.sim_cfg, self.fitted = sim, {}
        labels = problem.bone_labels() if sim.fit_bone else None

        def make_drr(det, factor=1):
            return problem.drr(det, labels, factor)

        def mask(h, w):
            return border_mask(h, w, sim.border, device) if sim.border > 0 else None

        self.full_drr = make_drr(detector)
        self.sim_full = self._similarity_of(targets, sim.patch_size, mask(H, W))
        self.levels = []  # (drr, similarity, iterations, factor) per scale
        for factor, n_it in zip(cfg.factors, cfg.iterations_per_level()):
            if factor == 1:
                self.levels.append((self.full_drr, self.sim_full, n_it, factor))
                continue
            h, w = max(2, round(H / factor)), max(2, round(W / factor))
            # the patch window scales with the image (13 px at full size → 7 at half size), at least 3 px
            patch = max(3, min(round(sim.patch_size / factor), h, w))
            sim_s = self._similarity_of(resize(targets, (h, w)), patch, mask(h, w))
            self.levels.append((make_drr(resize_detector(detector, h, w), factor), sim_s, n_it, factor))

    def _similarity_of(self, tgt, patch, msk):
        cfg = self.sim_cfg
        base = similarity_target(tgt, cfg.measure, patch, cfg.patch_weight, msk)
        if not cfg.fit_bone:
            return base
        fit = bone_fit(tgt, msk, cfg.fit_bone_range)

        def sim(channels):
            img, self.fitted["factor"] = fit(channels)
            return base(img)

        return sim

    def __call__(self, drr, sim_fn, T):
        """Similarities ``(G, N)`` and DRRs of poses ``T (G, N, 4, 4)`` at one scale."""
        img = drr(T.reshape(self.G * self.N, 4, 4))
        return sim_fn(img).view(self.G, self.N), img


@dataclass
class TrajectoryLog:
    """The trajectory of one registration, appended to iteration by iteration."""

    sims: list = field(default_factory=list)
    lr: list = field(default_factory=list)
    its: list = field(default_factory=list)
    scale: list = field(default_factory=list)
    poses: list = field(default_factory=list)
    pose_its: list = field(default_factory=list)

    def lists(self) -> tuple:
        return self.sims, self.lr, self.its, self.scale, self.poses, self.pose_its

    def trajectory(self, G: int, N: int) -> dict[str, torch.Tensor]:
        return {
            "iteration": torch.tensor(self.its, dtype=torch.long),
            "scale": torch.tensor(self.scale, dtype=torch.long),
            "similarity": torch.stack(self.sims).cpu().double() if self.sims else torch.empty(0, G, N),
            "lr_factor": torch.stack(self.lr).cpu().double() if self.lr else torch.empty(0, G),
            "pose_iteration": torch.tensor(self.pose_its, dtype=torch.long),
            "T_world_from_cam": torch.stack(self.poses).cpu().double() if self.poses else torch.empty(0, G, N, 4, 4),
        }
