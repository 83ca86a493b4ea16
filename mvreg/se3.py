"""Batched SE(3) exponential / logarithm maps, composition, inverse and the geodesic distances of the loss.

Conventions
-----------
- A rigid transform is a ``(..., 4, 4)`` homogeneous matrix ``[[R, t], [0, 0, 0, 1]]`` acting on column
  vectors; ``R`` is a proper rotation, ``t`` is in **mm**.
- A twist (an element of se(3) in log coordinates) is a ``(..., 6)`` vector in the order
  **(ω, v) = (rotation, translation)**: ``ω`` (rad) is the rotation vector (axis × angle), ``v`` (mm) the
  translational part *in log coordinates*, so that ``Exp(ω, v) = [[R(ω), V(ω) v], [0, 1]]`` with
  ``V(ω) = I + (1 − cos θ)/θ² [ω]× + (θ − sin θ)/θ³ [ω]×²``. (``v`` equals ``t`` only when ``ω = 0``.)
- ``Log`` returns the rotation angle ``θ = ‖ω‖`` in ``[0, π]`` and is the inverse of ``Exp`` for ``θ < π``
  (the injectivity radius); at exactly ``θ = π`` either sign of the axis is returned.

Every function works on any number of leading batch dimensions, in float32 and float64, on any device, and
is differentiable (the small-angle branches use Taylor series so gradients stay finite at ``θ = 0``; the
logarithm goes through a unit quaternion so it stays accurate near ``θ = π``).
"""

from __future__ import annotations

import torch

__all__ = [
    "check_transform",
    "compose",
    "double_geodesic",
    "geodesic_rotation",
    "hat",
    "inverse",
    "log_geodesic",
    "make_transform",
    "rotation_angle",
    "se3_exp",
    "se3_log",
    "so3_exp",
    "so3_log",
    "transform_points",
    "vee",
]

# Below this angle (rad) the trigonometric coefficients are replaced by their Taylor series: the exact forms
# cancel catastrophically there (θ − sin θ ~ θ³/6), while the series below, truncated after the θ⁸ term,
# are accurate to ~1e-18 at θ = 0.1 — below float64 round-off.
_SMALL_ANGLE = 0.1


def _check_twist(xi: torch.Tensor, name: str = "xi") -> None:
    if not isinstance(xi, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(xi).__name__}")
    if xi.shape[-1:] != (6,):
        raise ValueError(
            f"{name} must have shape (..., 6) (rotation ω rad, translation v mm), got {tuple(xi.shape)}"
        )
    if not xi.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor, got {xi.dtype}")


def _check_matrix(T: torch.Tensor, name: str = "T") -> None:
    if not isinstance(T, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(T).__name__}")
    if T.shape[-2:] != (4, 4):
        raise ValueError(f"{name} must have shape (..., 4, 4), got {tuple(T.shape)}")
    if not T.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor, got {T.dtype}")


def hat(omega: torch.Tensor) -> torch.Tensor:
    """Skew-symmetric matrix ``[ω]×`` with ``[ω]× x = ω × x``.

    Args:
        omega: ``(..., 3)`` vectors.

    Returns:
        ``(..., 3, 3)`` skew-symmetric matrices.
    """
    if omega.shape[-1:] != (3,):
        raise ValueError(f"omega must have shape (..., 3), got {tuple(omega.shape)}")
    x, y, z = omega.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(*omega.shape[:-1], 3, 3)


def vee(S: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`hat`: the axial vector of the skew part of ``S`` (``(..., 3, 3)`` → ``(..., 3)``)."""
    if S.shape[-2:] != (3, 3):
        raise ValueError(f"S must have shape (..., 3, 3), got {tuple(S.shape)}")
    return 0.5 * torch.stack(
        [S[..., 2, 1] - S[..., 1, 2], S[..., 0, 2] - S[..., 2, 0], S[..., 1, 0] - S[..., 0, 1]], dim=-1
    )


def _safe_norm(x: torch.Tensor, eps: float | None = None) -> torch.Tensor:
    """‖x‖ over the last axis with a finite (zero) gradient at x = 0."""
    sq = (x * x).sum(-1)
    tiny = torch.finfo(x.dtype).tiny if eps is None else eps
    # clamp_min passes no gradient where sq < tiny, so sqrt's infinite slope at 0 never reaches the input.
    return torch.sqrt(sq.clamp_min(tiny)) * (sq > 0).to(x.dtype)


def _exp_coefficients(theta: torch.Tensor):
    """A = sin θ/θ, B = (1 − cos θ)/θ², C = (θ − sin θ)/θ³, stable (series) near θ = 0."""
    small = theta < _SMALL_ANGLE
    # Double-where trick: evaluate the exact formulas at a safe θ where the series is used, so their
    # (discarded) gradients cannot be NaN.
    ts = torch.where(small, torch.ones_like(theta), theta)
    t2 = theta * theta
    A_series = 1 - t2 / 6 * (1 - t2 / 20 * (1 - t2 / 42 * (1 - t2 / 72)))
    B_series = 0.5 - t2 / 24 * (1 - t2 / 30 * (1 - t2 / 56 * (1 - t2 / 90)))
    C_series = 1.0 / 6 - t2 / 120 * (1 - t2 / 42 * (1 - t2 / 72 * (1 - t2 / 110)))
    A = torch.where(small, A_series, torch.sin(ts) / ts)
    B = torch.where(small, B_series, (1 - torch.cos(ts)) / (ts * ts))
    C = torch.where(small, C_series, (ts - torch.sin(ts)) / ts**3)
    return A, B, C


def so3_exp(omega: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula: rotation vector (rad) ``(..., 3)`` → rotation matrix ``(..., 3, 3)``."""
    theta = _safe_norm(omega)[..., None, None]
    A, B, _ = _exp_coefficients(theta)
    W = hat(omega)
    eye = torch.eye(3, dtype=omega.dtype, device=omega.device)
    return eye + A * W + B * (W @ W)


def _rotmat_to_quat(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``(..., 3, 3)`` → unit quaternions ``(..., 4)`` as (w, x, y, z) with w ≥ 0.

    Shepperd's method: of the four algebraically equal candidates, each row keeps the one whose square root
    argument is largest (≥ 1/4 of the max), so no branch divides by a small number — accurate near θ = π.
    """
    m00, m01, m02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    m10, m11, m12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    m20, m21, m22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    # 4·w², 4·x², 4·y², 4·z² (up to the max with a tiny value to keep sqrt's argument positive)
    cand = torch.stack([1 + tr, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], dim=-1)
    best = cand.argmax(dim=-1, keepdim=True)
    s = 2 * torch.sqrt(cand.clamp_min(1e-12))  # s_k = 4 |q_k|
    # Each candidate's full quaternion, from the off-diagonal sums / differences.
    q_w = torch.stack(
        [s[..., 0] / 4, (m21 - m12) / s[..., 0], (m02 - m20) / s[..., 0], (m10 - m01) / s[..., 0]], -1
    )
    q_x = torch.stack(
        [(m21 - m12) / s[..., 1], s[..., 1] / 4, (m01 + m10) / s[..., 1], (m02 + m20) / s[..., 1]], -1
    )
    q_y = torch.stack(
        [(m02 - m20) / s[..., 2], (m01 + m10) / s[..., 2], s[..., 2] / 4, (m12 + m21) / s[..., 2]], -1
    )
    q_z = torch.stack(
        [(m10 - m01) / s[..., 3], (m02 + m20) / s[..., 3], (m12 + m21) / s[..., 3], s[..., 3] / 4], -1
    )
    allq = torch.stack([q_w, q_x, q_y, q_z], dim=-2)  # (..., 4 candidates, 4 components)
    q = torch.gather(allq, -2, best[..., None].expand(*best.shape[:-1], 1, 4)).squeeze(-2)
    # q and −q are the same rotation; pick w ≥ 0 so that the angle 2·atan2(|v|, w) lies in [0, π].
    q = torch.where(q[..., :1] < 0, -q, q)
    return q / _safe_norm(q)[..., None]


def so3_log(R: torch.Tensor) -> torch.Tensor:
    """Rotation matrices ``(..., 3, 3)`` → rotation vectors ``(..., 3)`` (rad) with angle in ``[0, π]``."""
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"R must have shape (..., 3, 3), got {tuple(R.shape)}")
    q = _rotmat_to_quat(R)
    w, v = q[..., 0], q[..., 1:]
    n = _safe_norm(v)
    theta = 2 * torch.atan2(n, w)
    small = n < 1e-4
    ns = torch.where(small, torch.ones_like(n), n)
    # θ/n = 2·atan2(n, w)/n → 2/w · (1 − n²/(3 w²)) as n → 0 (then w → 1, so no division by a small w).
    ws = torch.where(small, w, torch.ones_like(w))
    scale = torch.where(small, 2 / ws * (1 - n * n / (3 * ws * ws)), theta / ns)
    return v * scale[..., None]


def _v_inverse_coefficient(theta: torch.Tensor) -> torch.Tensor:
    """D(θ) = 1/θ² − cot(θ/2)/(2θ), the [ω]×² coefficient of V(ω)⁻¹; series near 0, finite at π."""
    small = theta < _SMALL_ANGLE
    ts = torch.where(small, torch.ones_like(theta), theta)
    t2 = theta * theta
    exact = 1 / (ts * ts) - torch.cos(ts / 2) / (2 * ts * torch.sin(ts / 2))
    series = 1.0 / 12 + t2 * (1.0 / 720 + t2 * (1.0 / 30240 + t2 * (1.0 / 1209600 + t2 / 47900160)))
    return torch.where(small, series, exact)


def se3_exp(xi: torch.Tensor) -> torch.Tensor:
    """Exponential map se(3) → SE(3).

    Args:
        xi: ``(..., 6)`` twists ``(ω rad, v mm)``.

    Returns:
        ``(..., 4, 4)`` rigid transforms ``[[R(ω), V(ω) v], [0, 1]]`` (translation in mm).
    """
    _check_twist(xi)
    omega, v = xi[..., :3], xi[..., 3:]
    theta = _safe_norm(omega)[..., None, None]
    A, B, C = _exp_coefficients(theta)
    W = hat(omega)
    W2 = W @ W
    eye = torch.eye(3, dtype=xi.dtype, device=xi.device)
    R = eye + A * W + B * W2
    V = eye + B * W + C * W2
    t = (V @ v[..., None])[..., 0]
    return make_transform(R, t)


def se3_log(T: torch.Tensor) -> torch.Tensor:
    """Logarithm map SE(3) → se(3), the inverse of :func:`se3_exp` for rotation angles below π.

    Args:
        T: ``(..., 4, 4)`` rigid transforms (translation in mm).

    Returns:
        ``(..., 6)`` twists ``(ω rad, v mm)`` with ``‖ω‖ ∈ [0, π]``.
    """
    _check_matrix(T)
    R, t = T[..., :3, :3], T[..., :3, 3]
    omega = so3_log(R)
    theta = _safe_norm(omega)[..., None, None]
    W = hat(omega)
    eye = torch.eye(3, dtype=T.dtype, device=T.device)
    Vinv = eye - 0.5 * W + _v_inverse_coefficient(theta) * (W @ W)
    v = (Vinv @ t[..., None])[..., 0]
    return torch.cat([omega, v], dim=-1)


def make_transform(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Stack ``R (..., 3, 3)`` and ``t (..., 3)`` (mm) into homogeneous ``(..., 4, 4)`` transforms."""
    if R.shape[-2:] != (3, 3) or t.shape[-1:] != (3,):
        raise ValueError(f"expected R (..., 3, 3) and t (..., 3), got {tuple(R.shape)} and {tuple(t.shape)}")
    batch = torch.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    top = torch.cat([R.expand(*batch, 3, 3), t.expand(*batch, 3)[..., None]], dim=-1)
    # The bottom row from an on-device eye: a Python scalar written into a CUDA tensor is a host-to-device copy
    # (a synchronisation, and illegal while a CUDA graph is being captured).
    bottom = torch.eye(4, dtype=R.dtype, device=R.device)[3:].expand(*batch, 1, 4)
    return torch.cat([top, bottom], dim=-2)


def compose(*Ts: torch.Tensor) -> torch.Tensor:
    """Matrix product ``T1 @ T2 @ ...`` of ``(..., 4, 4)`` transforms (batch dimensions broadcast)."""
    if not Ts:
        raise ValueError("compose() needs at least one transform")
    out = Ts[0]
    _check_matrix(out, "T0")
    for i, T in enumerate(Ts[1:], start=1):
        _check_matrix(T, f"T{i}")
        out = out @ T
    return out


def inverse(T: torch.Tensor) -> torch.Tensor:
    """Closed-form inverse ``[[Rᵀ, −Rᵀ t], [0, 1]]`` of ``(..., 4, 4)`` rigid transforms."""
    _check_matrix(T)
    Rt = T[..., :3, :3].transpose(-1, -2)
    t = T[..., :3, 3]
    return make_transform(Rt, -(Rt @ t[..., None])[..., 0])


def transform_points(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply ``(..., 4, 4)`` transforms to ``(..., N, 3)`` points (mm); batch dimensions broadcast."""
    _check_matrix(T)
    if points.shape[-1:] != (3,):
        raise ValueError(f"points must have shape (..., N, 3), got {tuple(points.shape)}")
    R, t = T[..., :3, :3], T[..., :3, 3]
    return points @ R.transpose(-1, -2) + t[..., None, :]


def rotation_angle(R: torch.Tensor) -> torch.Tensor:
    """Rotation angle θ ∈ [0, π] (rad) of ``(..., 3, 3)`` rotation matrices.

    Computed as ``atan2(‖vee(R)‖, (tr R − 1)/2)`` — equal to ``arccos((tr R − 1)/2)`` but accurate near 0 and
    π, and with a finite gradient at θ = 0 (``arccos`` has an infinite slope there).
    """
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"R must have shape (..., 3, 3), got {tuple(R.shape)}")
    cos = 0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1)
    sin = _safe_norm(vee(R))
    return torch.atan2(sin, cos)


def geodesic_rotation(T1: torch.Tensor, T2: torch.Tensor) -> torch.Tensor:
    """SO(3) geodesic distance θ (rad) between the rotations of ``(..., 4, 4)`` transforms: the angle of R1ᵀR2.

    (The paper writes ``Tr(R R̂)``; the distance needs ``Tr(Rᵀ R̂)``.)
    """
    _check_matrix(T1, "T1")
    _check_matrix(T2, "T2")
    return rotation_angle(T1[..., :3, :3].transpose(-1, -2) @ T2[..., :3, :3])


def double_geodesic(T1: torch.Tensor, T2: torch.Tensor, focal_length: float | torch.Tensor) -> torch.Tensor:
    """Double geodesic distance ``sqrt((f²/4)·θ² + ‖t1 − t2‖²)`` (mm) between ``(..., 4, 4)`` poses.

    ``θ`` is :func:`geodesic_rotation`, ``f`` the focal length (source-to-detector distance, mm), ``t`` the
    translation columns (mm). **Deviation from the paper:** the paper puts ``‖t − t̂‖`` unsquared under the
    root, which mixes mm² and mm; like DiffPose we square it so the result is a true distance in mm.
    """
    theta = geodesic_rotation(T1, T2)
    dt = T1[..., :3, 3] - T2[..., :3, 3]
    if isinstance(focal_length, torch.Tensor):
        half_f = focal_length.to(dtype=theta.dtype, device=theta.device) / 2
    else:  # a Python number stays one: as_tensor(number, device=cuda) would be a host-to-device copy
        half_f = float(focal_length) / 2
    sq = (half_f * theta) ** 2 + (dt * dt).sum(-1)
    tiny = torch.finfo(sq.dtype).tiny
    return torch.sqrt(sq.clamp_min(tiny)) * (sq > 0).to(sq.dtype)


def log_geodesic(T1: torch.Tensor, T2: torch.Tensor) -> torch.Tensor:
    """``‖Log(T1⁻¹ T2)‖`` of ``(..., 4, 4)`` transforms: the Euclidean norm of the relative twist (rad and mm
    mixed, as in the paper and DiffPose)."""
    return _safe_norm(se3_log(inverse(T1) @ T2))


def check_transform(T: torch.Tensor, name: str = "T", atol: float = 1e-4) -> None:
    """Raise ``ValueError`` unless ``T (..., 4, 4)`` is a finite proper rigid transform (RᵀR = I, det R = +1,
    last row 0 0 0 1) within ``atol``. A reflection (det = −1) is always an error."""
    _check_matrix(T, name)
    if not torch.isfinite(T).all():
        raise ValueError(f"{name} contains NaN or infinite values")
    R = T[..., :3, :3].double()
    eye = torch.eye(3, dtype=R.dtype, device=R.device)
    orth_err = (R.transpose(-1, -2) @ R - eye).abs().amax().item() if R.numel() else 0.0
    if orth_err > atol:
        raise ValueError(f"{name}: rotation part is not orthonormal (max |RᵀR − I| = {orth_err:.3g})")
    det = torch.linalg.det(R)
    if (det < 0).any():
        raise ValueError(
            f"{name}: rotation part has determinant −1 (a reflection, not a proper rigid transform)"
        )
    last = T[..., 3, :].double()
    ref = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=last.dtype, device=last.device)
    if last.numel() and (last - ref).abs().amax().item() > atol:
        raise ValueError(f"{name}: last row must be [0, 0, 0, 1]")
