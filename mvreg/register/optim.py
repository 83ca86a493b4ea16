"""The tangent-space optimiser: a batched Adam with per-parameter learning rates and ``Exp`` steps in se(3),
per view or tied across a group."""

from __future__ import annotations

import torch

from .poses import PoseModel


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
    ``1e-100`` keeps ``θ = 0`` finite (a group that no longer moves takes zero steps: ``Exp(0) = I`` exactly;
    ``θ³`` of a smaller floor would underflow to 0 and give 0 / 0) and leaves any ``θ² > 1e-84`` unchanged.
    Use float64."""
    w, v = xi[..., :3], xi[..., 3:]
    t2 = (w * w).sum(-1)[..., None, None] + 1e-100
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


class LocalSteps:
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


class TiedSteps:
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
