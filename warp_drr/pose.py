"""Camera poses ``T_world_from_cam`` from the parameters a user has at hand, and back.

Every pose here is the renderer's ``T_world_from_cam`` (docs/conventions.md): a ``(..., 4, 4)`` proper rigid
transform whose rotation columns are the camera's ``x`` (increasing detector columns), ``y`` (increasing rows)
and ``z`` (source → detector) axes in world coordinates, and whose translation is the source position in world
mm. Angles are radians unless ``degrees=True``. Every function takes any number of leading batch dimensions,
works in float32 and float64 on any device, and is differentiable (a render's gradient reaches the angles):

- :func:`look_at` — a camera at ``source`` looking at ``target``, image rows running against ``up``.
- :func:`carm_pose` — a C-arm view from its primary / secondary angles and source–isocentre distance.
- :func:`pose_from_twist` / :func:`twist_from_pose` — the se(3) exponential and logarithm: a 6-vector twist
  ``(ω rad, v mm)``, the rotation first.
- :func:`pose_from_euler` / :func:`euler_from_pose` (and :func:`rotation_from_euler` /
  :func:`euler_from_rotation`) — Euler angles in a named convention (``"ZYX"`` intrinsic, ``"xyz"``
  extrinsic, …).

C-arm convention (the DICOM X-ray positioner's; the same as ``mvreg.carm``), stated in the patient's LPS+ axes
(``x`` toward the patient's left, ``y`` posterior, ``z`` superior):

- **Primary angle** ``α``: rotation about the patient's long (``z``) axis, LAO positive, RAO negative.
  **Secondary angle** ``β``: tilt toward the head, cranial positive, caudal negative.
- Beam direction (source → detector, camera ``z``): ``d = (sin α cos β, −cos α cos β, sin β)``. At
  ``α = β = 0`` the source is posterior and the detector anterior (the frontal view of a supine patient);
  LAO 90° puts the detector at the patient's left, CRA 90° above the head. The source sits at
  ``isocenter − sod · d``.
- Image axes: at ``α = β = 0`` rows run toward the feet (camera ``y`` along LPS ``−z``) and columns toward the
  patient's right (camera ``x`` along ``−x``, a camera at the source seeing the patient's back); the rotation
  ``R_z(α) · R_x(−β)`` turns this frame with it. For ``|β| < 90°`` that is ``look_at(source, isocenter,
  up=superior)``.
- In a RAS+ world (NIfTI) the same camera has the world coordinates ``diag(−1, −1, 1, 1) · T_LPS`` (the
  isocentre is given in the world's own coordinates either way).
"""

from __future__ import annotations

import torch

__all__ = [
    "EULER_CONVENTIONS",
    "carm_pose",
    "euler_from_pose",
    "euler_from_rotation",
    "look_at",
    "pose_from_euler",
    "pose_from_twist",
    "rotation_from_euler",
    "twist_from_pose",
]

_AXES = "XYZ"
#: Every supported Euler convention: the 12 intrinsic ones (upper case, rotations about the moving axes,
#: ``R = R_a(θ0) · R_b(θ1) · R_c(θ2)`` for ``"abc"``) and the 12 extrinsic ones (lower case, about the fixed
#: world axes in the order written, ``R = R_c(θ2) · R_b(θ1) · R_a(θ0)``).
EULER_CONVENTIONS = tuple(
    name
    for a in _AXES
    for b in _AXES
    for c in _AXES
    if a != b and b != c
    for name in (a + b + c, (a + b + c).lower())
)

# Below this rotation angle (rad) the exponential's coefficients come from their Taylor series (the closed
# forms cancel catastrophically there); truncated after the θ⁸ term they are exact to float64 rounding at 0.1.
_SERIES_BELOW = 0.1


# ----------------------------------------------------------------------------------------------------------
# inputs
# ----------------------------------------------------------------------------------------------------------


def _floats(**named) -> list[torch.Tensor]:
    """The arguments as tensors of one floating dtype on one device: the promoted dtype of the floating
    tensors among them (float64 when there are none), on the first tensor's device."""
    tensors = [v for v in named.values() if isinstance(v, torch.Tensor)]
    floating = [t.dtype for t in tensors if t.is_floating_point()]
    dtype = torch.float64
    if floating:
        dtype = floating[0]
        for d in floating[1:]:
            dtype = torch.promote_types(dtype, d)
    device = tensors[0].device if tensors else None
    out = []
    for name, value in named.items():
        try:
            t = torch.as_tensor(value, dtype=dtype, device=device)
        except (TypeError, ValueError, RuntimeError) as exc:
            kind = type(value).__name__
            raise TypeError(f"{name} must be a number, a tensor or array-like, got {kind}") from exc
        out.append(t)
    return out


def _vector(t: torch.Tensor, size: int, name: str, what: str) -> torch.Tensor:
    if t.ndim == 0 or t.shape[-1] != size:
        raise ValueError(f"{name} must have shape (..., {size}) ({what}), got {tuple(t.shape)}")
    return t


def _matrix(T, name: str, size: int) -> torch.Tensor:
    if not isinstance(T, torch.Tensor):
        kind = type(T).__name__
        raise TypeError(f"{name} must be a torch.Tensor of shape (..., {size}, {size}), got {kind}")
    if T.ndim < 2 or T.shape[-2:] != (size, size):
        raise ValueError(f"{name} must have shape (..., {size}, {size}), got {tuple(T.shape)}")
    if not T.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor, got {T.dtype}")
    return T


def _pose(R: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """``[[R, t], [0, 0, 0, 1]]`` ``(..., 4, 4)`` from ``R (..., 3, 3)`` and ``t (..., 3)`` (batch dimensions
    broadcast)."""
    batch = torch.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    top = torch.cat([R.expand(*batch, 3, 3), t.expand(*batch, 3)[..., None]], dim=-1)
    # The bottom row from an on-device eye: a Python scalar written into a CUDA tensor is a host-device copy.
    bottom = torch.eye(4, dtype=R.dtype, device=R.device)[3:].expand(*batch, 1, 4)
    return torch.cat([top, bottom], dim=-2)


def _norm(x: torch.Tensor) -> torch.Tensor:
    """‖x‖ over the last axis, with a finite (zero) gradient at x = 0."""
    sq = (x * x).sum(-1)
    return torch.sqrt(sq.clamp_min(torch.finfo(x.dtype).tiny)) * (sq > 0).to(x.dtype)


def _hat(w: torch.Tensor) -> torch.Tensor:
    """``[w]×`` ``(..., 3, 3)``, the matrix of ``x ↦ w × x``."""
    x, y, z = w.unbind(-1)
    o = torch.zeros_like(x)
    return torch.stack([o, -z, y, z, o, -x, -y, x, o], dim=-1).reshape(*w.shape[:-1], 3, 3)


# ----------------------------------------------------------------------------------------------------------
# look-at and C-arm angles
# ----------------------------------------------------------------------------------------------------------


def look_at(source, target, up=(0.0, 0.0, 1.0)) -> torch.Tensor:
    """The camera at ``source`` whose ``z`` axis points at ``target``, image rows running against ``up``.

    Camera ``z = (target − source)/‖target − source‖``, ``y`` = minus the unit part of ``up`` perpendicular to
    ``z`` (so ``up`` points toward the top of the image), ``x = y × z``. The default ``up`` is world ``+z``,
    superior in both RAS+ and LPS+ CTs: rows then run toward the feet.

    Args:
        source: ``(..., 3)`` source positions, world mm.
        target: ``(..., 3)`` points on the central ray (the principal point's ray when the principal point is
            the detector centre), world mm.
        up: ``(..., 3)`` a world direction not parallel to the beam.

    Returns:
        ``T_world_from_cam`` ``(..., 4, 4)``, batch dimensions broadcast; float64 unless a tensor argument
        brings another floating dtype.

    Raises:
        ValueError: wrong shapes, ``source`` equal to ``target``, or ``up`` parallel to the beam (reads the
            values: one host synchronisation on CUDA).
    """
    source, target, up = _floats(source=source, target=target, up=up)
    for name, v in (("source", source), ("target", target), ("up", up)):
        _vector(v, 3, name, "x, y, z")
    beam = target - source
    length = beam.norm(dim=-1, keepdim=True)
    if bool((length == 0).any()):
        raise ValueError("look_at: source and target coincide; the beam has no direction")
    z = beam / length
    up = up.expand(torch.broadcast_shapes(up.shape, z.shape))
    across = up - (up * z).sum(-1, keepdim=True) * z
    size = across.norm(dim=-1, keepdim=True)
    if bool((size <= 1e-9 * up.norm(dim=-1, keepdim=True)).any()):
        raise ValueError("look_at: up is parallel to the beam (or zero); choose an up direction across it")
    y = -across / size
    x = torch.linalg.cross(y, z, dim=-1)
    return _pose(torch.stack([x, y, z], dim=-1), source)


def carm_pose(
    primary, secondary, sod, isocenter, *, world: str = "RAS", degrees: bool = False
) -> torch.Tensor:
    """The camera of a C-arm view (convention: module docstring; the same as ``mvreg.carm.pose_from_carm``).

    Args:
        primary: ``(...)`` primary angle ``α`` about the patient's long axis (LAO positive, RAO negative).
        secondary: ``(...)`` secondary angle ``β`` (cranial positive, caudal negative).
        sod: ``(...)`` source-to-isocentre distance, mm (> 0); the detector's ``sdd`` is the ``Detector``'s.
        isocenter: ``(..., 3)`` the point the beam turns about, world mm (e.g. the CT's centre).
        world: ``"RAS"`` or ``"LPS"``, the CT world's patient axes.
        degrees: the angles are in degrees instead of radians.

    Returns:
        ``T_world_from_cam`` ``(..., 4, 4)``, batch dimensions broadcast (a single view: ``(4, 4)``); float64
        unless a tensor argument brings another floating dtype. Differentiable in every argument.
    """
    if world not in ("RAS", "LPS"):
        raise ValueError(f"world must be 'RAS' or 'LPS', got {world!r}")
    alpha, beta, sod, iso = _floats(primary=primary, secondary=secondary, sod=sod, isocenter=isocenter)
    _vector(iso, 3, "isocenter", "x, y, z in mm")
    if bool((~torch.isfinite(sod) | (sod <= 0)).any()):
        raise ValueError(
            f"carm_pose: the source-isocentre distance sod must be positive and finite (mm), "
            f"got {sod.tolist()}"
        )
    if degrees:
        alpha, beta = torch.deg2rad(alpha), torch.deg2rad(beta)
    alpha, beta = torch.broadcast_tensors(alpha, beta)
    ca, sa, cb, sb = torch.cos(alpha), torch.sin(alpha), torch.cos(beta), torch.sin(beta)
    zero = torch.zeros_like(ca)
    # The columns of R_z(α) · R_x(−β) · R_cam0 in LPS, R_cam0 = (x → right, y → feet, z → anterior)
    x = torch.stack(torch.broadcast_tensors(-ca, -sa, zero), dim=-1)
    y = torch.stack(torch.broadcast_tensors(sa * sb, -ca * sb, -cb), dim=-1)
    d = torch.stack(torch.broadcast_tensors(sa * cb, -ca * cb, sb), dim=-1)
    if world == "RAS":  # diag(−1, −1, 1) · (the LPS axes): the same directions in RAS+ components
        flip = torch.tensor([-1.0, -1.0, 1.0], dtype=d.dtype, device=d.device)
        x, y, d = x * flip, y * flip, d * flip
    source = iso - sod[..., None] * d
    return _pose(torch.stack([x, y, d], dim=-1), source)


# ----------------------------------------------------------------------------------------------------------
# se(3) twists
# ----------------------------------------------------------------------------------------------------------


def _exp_coefficients(theta: torch.Tensor):
    """``sin θ/θ``, ``(1 − cos θ)/θ²``, ``(θ − sin θ)/θ³``; Taylor series below ``_SERIES_BELOW``."""
    small = theta < _SERIES_BELOW
    # The closed forms at a harmless θ where the series is used, so their discarded gradients stay finite.
    ts = torch.where(small, torch.ones_like(theta), theta)
    t2 = theta * theta
    a = torch.where(small, 1 - t2 / 6 * (1 - t2 / 20 * (1 - t2 / 42 * (1 - t2 / 72))), torch.sin(ts) / ts)
    b = torch.where(
        small, 0.5 - t2 / 24 * (1 - t2 / 30 * (1 - t2 / 56 * (1 - t2 / 90))), (1 - torch.cos(ts)) / (ts * ts)
    )
    c = torch.where(
        small,
        1.0 / 6 - t2 / 120 * (1 - t2 / 42 * (1 - t2 / 72 * (1 - t2 / 110))),
        (ts - torch.sin(ts)) / ts**3,
    )
    return a, b, c


def pose_from_twist(twist) -> torch.Tensor:
    """The se(3) exponential: a twist ``(ω, v)`` → the rigid transform ``[[R(ω), V(ω) v], [0, 1]]``.

    ``ω`` (rad) is the rotation vector (axis × angle, ``R(ω)`` by Rodrigues' formula) and ``v`` (mm) the
    translational part in log coordinates: ``V(ω) = I + (1 − cos θ)/θ² [ω]× + (θ − sin θ)/θ³ [ω]×²`` with
    ``θ = ‖ω‖``, so the translation equals ``v`` only when ``ω = 0``. The order and formulas are those of
    ``mvreg.se3.se3_exp``.

    Use it for an absolute pose (``pose_from_twist(xi)`` is ``T_world_from_cam``) or a perturbation of a pose
    ``T0``: ``T0 @ pose_from_twist(xi)`` moves the camera in its own frame, ``pose_from_twist(xi) @ T0`` in
    the world's.

    Args:
        twist: ``(..., 6)`` ``(ωx, ωy, ωz, vx, vy, vz)``, rad and mm.

    Returns:
        ``(..., 4, 4)`` rigid transforms in the twist's dtype (float64 for non-tensors), differentiable.
    """
    (xi,) = _floats(twist=twist)
    _vector(xi, 6, "twist", "ω rad, v mm")
    omega, v = xi[..., :3], xi[..., 3:]
    theta = _norm(omega)[..., None, None]
    a, b, c = _exp_coefficients(theta)
    W = _hat(omega)
    W2 = W @ W
    eye = torch.eye(3, dtype=xi.dtype, device=xi.device)
    R = eye + a * W + b * W2
    t = ((eye + b * W + c * W2) @ v[..., None])[..., 0]
    return _pose(R, t)


def _quaternion(R: torch.Tensor) -> torch.Tensor:
    """Unit quaternions ``(..., 4)`` ``(w, x, y, z)``, ``w ≥ 0``, of rotation matrices ``(..., 3, 3)``.

    The symmetric matrix ``4 q qᵀ`` is linear in ``R``; its row with the largest diagonal entry (≥ 1, so never
    a division by a small number, near a half turn included) is ``4 q_k q``, normalised here.
    """
    m = R
    tr = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    d0, d1 = 1 + tr, 1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2]
    d2, d3 = 1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2], 1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2]
    wx, wy, wz = m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]
    xy, xz, yz = m[..., 0, 1] + m[..., 1, 0], m[..., 0, 2] + m[..., 2, 0], m[..., 1, 2] + m[..., 2, 1]
    rows = torch.stack(
        [
            torch.stack([d0, wx, wy, wz], -1),
            torch.stack([wx, d1, xy, xz], -1),
            torch.stack([wy, xy, d2, yz], -1),
            torch.stack([wz, xz, yz, d3], -1),
        ],
        dim=-2,
    )
    best = torch.stack([d0, d1, d2, d3], -1).argmax(-1)
    row = torch.gather(rows, -2, best[..., None, None].expand(*best.shape, 1, 4))[..., 0, :]
    q = row / row.norm(dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


def _rotation_vector(R: torch.Tensor) -> torch.Tensor:
    """``(..., 3, 3)`` rotations → rotation vectors ``(..., 3)`` (rad), angle in ``[0, π]``."""
    q = _quaternion(R)
    w, u = q[..., 0], q[..., 1:]
    n = _norm(u)  # sin(θ/2)
    small = n < 1e-4
    # θ / sin(θ/2) = 2·atan2(n, w)/n, and 2/w · (1 − n²/(3w²)) for small n (where w ≈ 1)
    ns = torch.where(small, torch.ones_like(n), n)
    ws = torch.where(small, w, torch.ones_like(w))
    scale = torch.where(small, 2 / ws * (1 - n * n / (3 * ws * ws)), 2 * torch.atan2(n, w) / ns)
    return u * scale[..., None]


def twist_from_pose(T) -> torch.Tensor:
    """The se(3) logarithm, the inverse of :func:`pose_from_twist` for rotation angles below π.

    Args:
        T: ``(..., 4, 4)`` rigid transforms (e.g. ``T_world_from_cam``), translation in mm.

    Returns:
        ``(..., 6)`` twists ``(ω rad, v mm)`` with ``‖ω‖ ∈ [0, π]`` (at exactly π either axis sign),
        differentiable.
    """
    T = _matrix(T, "T", 4)
    omega = _rotation_vector(T[..., :3, :3])
    theta = _norm(omega)[..., None, None]
    small = theta < _SERIES_BELOW
    ts = torch.where(small, torch.ones_like(theta), theta)
    t2 = theta * theta
    # V(ω)⁻¹ = I − ½[ω]× + D [ω]×², D = 1/θ² − cot(θ/2)/(2θ) (finite at π; series near 0)
    exact = 1 / (ts * ts) - torch.cos(ts / 2) / (2 * ts * torch.sin(ts / 2))
    series = 1.0 / 12 + t2 * (1.0 / 720 + t2 * (1.0 / 30240 + t2 * (1.0 / 1209600 + t2 / 47900160)))
    D = torch.where(small, series, exact)
    W = _hat(omega)
    eye = torch.eye(3, dtype=T.dtype, device=T.device)
    v = ((eye - 0.5 * W + D * (W @ W)) @ T[..., :3, 3:])[..., 0]
    return torch.cat([omega, v], dim=-1)


# ----------------------------------------------------------------------------------------------------------
# Euler angles
# ----------------------------------------------------------------------------------------------------------


def _convention(convention) -> tuple[tuple[int, int, int], bool]:
    """The axes ``(i, j, k)`` of the intrinsic sequence equal to ``convention``; whether it was extrinsic."""
    if not isinstance(convention, str) or convention not in EULER_CONVENTIONS:
        raise ValueError(
            "Euler convention must be three axes, upper case for intrinsic (rotations about the moving "
            "axes, e.g. 'ZYX', 'ZXY', 'ZXZ') or lower case for extrinsic (about the fixed axes, e.g. 'xyz'), "
            f"with no axis twice in a row; got {convention!r}"
        )
    extrinsic = convention.islower()
    axes = tuple(_AXES.index(ch) for ch in convention.upper())
    return (axes[::-1] if extrinsic else axes), extrinsic


def _axis_rotation(axis: int, angle: torch.Tensor) -> torch.Tensor:
    """``(..., 3, 3)`` rotations by ``angle`` (rad) about the coordinate axis ``axis`` (0, 1, 2 = x, y, z)."""
    c, s = torch.cos(angle), torch.sin(angle)
    o, z = torch.ones_like(angle), torch.zeros_like(angle)
    rows = {
        0: ((o, z, z), (z, c, -s), (z, s, c)),
        1: ((c, z, s), (z, o, z), (-s, z, c)),
        2: ((c, -s, z), (s, c, z), (z, z, o)),
    }[axis]
    return torch.stack([torch.stack(r, -1) for r in rows], -2)


def rotation_from_euler(angles, convention: str, *, degrees: bool = False) -> torch.Tensor:
    """Rotation matrices from Euler angles in a named convention.

    Args:
        angles: ``(..., 3)`` the three angles in the order the convention names their axes (rad, or degrees).
        convention: one of :data:`EULER_CONVENTIONS`. Upper case is intrinsic: ``"ZYX"`` is
            ``R = R_z(θ0) · R_y(θ1) · R_x(θ2)``, turning about z, then the new y, then the newer x. Lower case
            is extrinsic, about the fixed axes in the order written: ``"xyz"`` is
            ``R = R_z(θ2) · R_y(θ1) · R_x(θ0)`` (the same matrix as ``"ZYX"`` with the angles reversed).
            ``R_a(θ)`` turns vectors counter-clockwise by ``θ`` about ``+a`` (right-handed), acting on column
            vectors. The names follow scipy's ``Rotation.from_euler``; DiffDRR's (pytorch3d's) conventions are
            the upper-case ones.
        degrees: the angles are in degrees.

    Returns:
        ``(..., 3, 3)`` rotation matrices, in the angles' dtype (float64 for non-tensors).
    """
    axes, extrinsic = _convention(convention)
    (a,) = _floats(angles=angles)
    _vector(a, 3, "angles", f"the {convention} angles")
    if degrees:
        a = torch.deg2rad(a)
    if extrinsic:
        a = a.flip(-1)
    R = _axis_rotation(axes[0], a[..., 0])
    for axis, angle in zip(axes[1:], a.unbind(-1)[1:]):
        R = R @ _axis_rotation(axis, angle)
    return R


def _tait_bryan_angles(M: torch.Tensor, tol: float, zero_first: bool):
    """Angles ``(a, b, c)`` with ``M = R_x(a) R_y(b) R_z(c)``, ``b ∈ [−π/2, π/2]``; in gimbal lock ``c = 0``
    (``a = 0`` with ``zero_first``)."""
    cos_b = torch.hypot(M[..., 0, 0], M[..., 0, 1])
    b = torch.atan2(M[..., 0, 2], cos_b)
    locked = cos_b <= tol
    one, zero = torch.ones_like(cos_b), torch.zeros_like(cos_b)
    # The free angle from its own entries (double where: atan2(0, 0) has NaN gradients, even discarded), the
    # other from a row or column that is (cos, sin) whatever b: well conditioned, and it absorbs any error in
    # the first, so the angles rebuild M to rounding next to gimbal lock too.
    if zero_first:
        a = torch.where(locked, zero, torch.atan2(-M[..., 1, 2], torch.where(locked, one, M[..., 2, 2])))
        ca, sa = torch.cos(a), torch.sin(a)  # row 1 of R_x(−a) M = R_y(b) R_z(c) is (sin c, cos c, 0)
        c = torch.atan2(ca * M[..., 1, 0] + sa * M[..., 2, 0], ca * M[..., 1, 1] + sa * M[..., 2, 1])
    else:
        c = torch.where(locked, zero, torch.atan2(-M[..., 0, 1], torch.where(locked, one, M[..., 0, 0])))
        cc, sc = torch.cos(c), torch.sin(c)  # column 1 of M R_z(−c) = R_x(a) R_y(b) is (0, cos a, sin a)
        a = torch.atan2(M[..., 2, 0] * sc + M[..., 2, 1] * cc, M[..., 1, 0] * sc + M[..., 1, 1] * cc)
    return a, b, c


def _proper_euler_angles(M: torch.Tensor, tol: float, zero_first: bool):
    """Angles ``(a, b, c)`` with ``M = R_x(a) R_y(b) R_x(c)``, ``b ∈ [0, π]``; in gimbal lock ``c = 0``
    (``a = 0`` with ``zero_first``)."""
    sin_b = torch.hypot(M[..., 0, 1], M[..., 0, 2])
    b = torch.atan2(sin_b, M[..., 0, 0])
    locked = sin_b <= tol
    one, zero = torch.ones_like(sin_b), torch.zeros_like(sin_b)
    if zero_first:
        a = torch.where(locked, zero, torch.atan2(M[..., 1, 0], torch.where(locked, one, -M[..., 2, 0])))
        ca, sa = torch.cos(a), torch.sin(a)  # row 1 of R_x(−a) M = R_y(b) R_x(c) is (0, cos c, −sin c)
        c = torch.atan2(-(ca * M[..., 1, 2] + sa * M[..., 2, 2]), ca * M[..., 1, 1] + sa * M[..., 2, 1])
    else:
        c = torch.where(locked, zero, torch.atan2(M[..., 0, 1], torch.where(locked, one, M[..., 0, 2])))
        cc, sc = torch.cos(c), torch.sin(c)  # column 1 of M R_x(−c) = R_x(a) R_y(b) is (0, cos a, sin a)
        a = torch.atan2(M[..., 2, 1] * cc - M[..., 2, 2] * sc, M[..., 1, 1] * cc - M[..., 1, 2] * sc)
    return a, b, c


def euler_from_rotation(R, convention: str, *, degrees: bool = False) -> torch.Tensor:
    """Euler angles of rotation matrices, the inverse of :func:`rotation_from_euler`.

    Args:
        R: ``(..., 3, 3)`` proper rotation matrices.
        convention: one of :data:`EULER_CONVENTIONS` (see :func:`rotation_from_euler`).
        degrees: return degrees instead of radians.

    Returns:
        ``(..., 3)`` angles in the convention's order: the first and third in ``(−π, π]``, the middle one in
        ``[−π/2, π/2]`` for the six Tait–Bryan conventions (three distinct axes) and in ``[0, π]`` for the six
        proper Euler ones (``"ZXZ"``, ``"ZYZ"``, …) — scipy's ranges. In gimbal lock (middle angle ``±π/2``,
        resp. ``0`` or ``π``, to a few hundred units of rounding) only the sum or difference of the other two
        is defined, and the third angle is set to 0 (as scipy does). The angles rebuild ``R`` to rounding
        everywhere.
    """
    (i, j, k), extrinsic = _convention(convention)
    R = _matrix(R, "R", 3)
    proper = i == k
    if proper:
        k = 3 - i - j
    # Relabel the axes (i, j, k) as (x, y, z) by a rotation M = (e_i, e_j, s·e_k), s = ±1 the permutation's
    # parity: M = Mᵀ R M is then R_x(a) R_y(b) R_z(s·c) (Tait–Bryan) or R_x(a) R_y(b) R_x(c) (proper).
    s = 1.0 if (i, j, k) in ((0, 1, 2), (1, 2, 0), (2, 0, 1)) else -1.0
    idx = torch.tensor([i, j, k], device=R.device)
    sign = torch.tensor([1.0, 1.0, s], dtype=R.dtype, device=R.device)
    M = R.index_select(-2, idx).index_select(-1, idx) * sign[:, None] * sign[None, :]
    tol = 128 * torch.finfo(R.dtype).eps
    # Extrinsic angles are the intrinsic ones reversed: their third angle is the intrinsic first.
    if proper:
        a, b, c = _proper_euler_angles(M, tol, zero_first=extrinsic)
    else:
        a, b, c = _tait_bryan_angles(M, tol, zero_first=extrinsic)
        c = s * c
    angles = torch.stack([a, b, c], dim=-1)
    if extrinsic:
        angles = angles.flip(-1)
    return torch.rad2deg(angles) if degrees else angles


def pose_from_euler(angles, translation, convention: str, *, degrees: bool = False) -> torch.Tensor:
    """``T_world_from_cam = [[rotation_from_euler(angles, convention), translation], [0, 1]]``.

    The angles parameterise this matrix's rotation (the camera axes in world coordinates) and ``translation``
    is the source position, world mm. (DiffDRR's ``rotation, translation`` parameterise its own pose matrix,
    which differs from this one by its ``reorient`` and camera frames: convert those with
    ``warp_drr.interop``.)

    Args:
        angles: ``(..., 3)`` Euler angles (rad, or degrees), see :func:`rotation_from_euler`.
        translation: ``(..., 3)`` the source position, world mm.
        convention: one of :data:`EULER_CONVENTIONS`.
        degrees: the angles are in degrees.

    Returns:
        ``(..., 4, 4)`` poses, batch dimensions broadcast.
    """
    angles, translation = _floats(angles=angles, translation=translation)
    _vector(translation, 3, "translation", "the source position in mm")
    return _pose(rotation_from_euler(angles, convention, degrees=degrees), translation)


def euler_from_pose(T, convention: str, *, degrees: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """The inverse of :func:`pose_from_euler`: ``(angles (..., 3), translation (..., 3))`` of ``(..., 4, 4)``
    poses (angles' ranges and gimbal lock: :func:`euler_from_rotation`; translation in mm)."""
    T = _matrix(T, "T", 4)
    return euler_from_rotation(T[..., :3, :3], convention, degrees=degrees), T[..., :3, 3]
