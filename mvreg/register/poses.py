"""The pose parametrisations of fine registration (:class:`PoseModel`; the package docstring gives the
formulas)."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .. import se3
from ..sampling import volume_center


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

    @classmethod
    def for_scene(cls, scene, T0, *, mode: str = "independent", fixed: bool = False, eps_hat=None,
                  twists=None) -> PoseModel:
        """The pose model that registers ``scene``'s views: the one choice the command line, evaluation, the
        benchmarks and the Python API share.

        Args:
            scene: a :class:`mvreg.scene.Scene` (its CT's shape and affine, ``T_world_from_iso``, the views'
                reference frames).
            T0: ``(G, N, 4, 4)`` initial ``T_world_from_cam`` (mm).
            mode: ``"independent"`` (one twist per view, rotating about the CT centre) or ``"joint"`` (one twist
                per group: the views tied by their known relation).
            fixed: the views are the fixed PA + LAT rig (a joint model then needs nothing more).
            eps_hat: ``(G, N, 6)`` the regressor's twists (ω rad, v mm) or None; a joint model starts from their
                mean over the views when given, else from ``T0``.
            twists: ``(G, N, 6)`` the known twists of temporal views (joint, not fixed): the offsets are
                ``d_i = twists_i − twists_0``.
        """
        T0 = torch.as_tensor(T0, dtype=torch.float64)
        if mode == "independent":
            return cls.independent(T0, volume_center(tuple(scene.hu.shape), scene.affine))
        if mode != "joint":
            raise ValueError(f"mode must be 'independent' or 'joint', got {mode!r}")
        N = T0.shape[1]
        A = scene.T_world_from_iso.cpu()
        refs = scene.view_references(N).cpu()
        d = None
        if not fixed:
            if twists is None:
                raise ValueError("a joint model of temporal views needs their known twists (fixed PA + LAT views "
                                 "need none)")
            twists = torch.as_tensor(twists, dtype=torch.float64)
            d = twists - twists[:, :1]
        if eps_hat is not None:
            return cls.tied_from_twists(eps_hat, A, refs, d)
        return cls.tied_from_poses(T0, A, refs, d)

    def select(self, groups) -> PoseModel:
        """The model of the given groups only (a list or 1-D tensor of indices, in that order)."""
        idx = torch.as_tensor(groups, dtype=torch.long)
        if idx.ndim != 1 or idx.numel() == 0:
            raise ValueError(f"select needs a non-empty 1-D list of group indices, got {tuple(idx.shape)}")
        G = self.shape[0]
        if int(idx.min()) < 0 or int(idx.max()) >= G:
            raise ValueError(f"group indices must be in [0, {G}), got {idx.tolist()}")
        pick = {k: getattr(self, k)[idx.to(getattr(self, k).device)] for k in ("A", "B", "offsets", "x0")}
        return PoseModel(**pick, center=self.center)

    @classmethod
    def batch(cls, models) -> PoseModel:
        """The groups of several models (same views per group, same parametrisation) as one model, in order: a
        batch that :func:`mvreg.register.register` registers in one call, each group as it would alone."""
        models = list(models)
        if not models:
            raise ValueError("PoseModel.batch needs at least one model")
        kinds = {(m.shape[1], m.x0.shape[1], m.center is None) for m in models}
        if len(kinds) != 1:
            raise ValueError(f"PoseModel.batch: the models differ in views, parameters or kind: {sorted(kinds)}")
        if models[0].center is not None and any(not torch.equal(m.center, models[0].center) for m in models):
            raise ValueError("PoseModel.batch: independent models must share their rotation centre")
        cat = {k: torch.cat([getattr(m, k).double() for m in models]) for k in ("A", "B", "offsets", "x0")}
        return cls(**cat, center=models[0].center)

