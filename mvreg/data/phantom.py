"""The built-in CT phantom: a procedural pelvis-like volume in Hounsfield units, with the 14 DeepFluoro landmarks.

No files are read. The anatomy is built from signed-distance primitives (capsules, spheres, ellipsoids) in a
RAS+ patient frame (``+x`` patient right, ``+y`` anterior, ``+z`` superior, mm) centred on the volume:

- soft tissue: an elliptic body (muscle ≈ 45 HU) under a fat layer (≈ −90 HU), air (−1000 HU) outside, two
  bowel-gas pockets and a calcified nodule placed off the midline;
- bone with a cortical shell (≈ 1300 HU) around marrow (≈ 300 HU with texture): two hip bones (iliac wing,
  acetabulum, pubic and ischial rami around the obturator foramen), the sacrum, the fifth lumbar vertebra,
  and both proximal femurs (head, neck, trochanter, shaft) separated from the acetabula by a joint space.

The left and right sides differ on purpose (wing size and flare, femur abduction, gas, nodule, a slightly
lateral spine) so that no rotation or mirror maps the phantom onto itself: every pose is identifiable.
The landmarks are placed on this anatomy (inside the bone they name). A seed changes the size (±3 %), the
landmark geometry (≈ ±2 mm) and the marrow texture deterministically; the same seed gives the same volume.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .landmarks import DEEPFLUORO_LANDMARKS

__all__ = ["DEFAULT_FOV_MM", "Phantom", "make_phantom"]

#: Default field of view of the phantom volume, mm along (x, y, z) = (left-right, posterior-anterior,
#: inferior-superior): the whole body cross-section and the pelvis from the femoral shafts to L5.
DEFAULT_FOV_MM = (360.0, 280.0, 320.0)

_AIR, _FAT, _MUSCLE, _GAS = -1000.0, -90.0, 45.0, -950.0
_CORTEX, _MARROW, _NODULE = 1300.0, 300.0, 700.0


@dataclass
class Phantom:
    """A CT volume with landmarks.

    Attributes:
        hu: ``(X, Y, Z)`` float32 tensor, Hounsfield units.
        affine: ``(4, 4)`` float64 voxel → world (mm, RAS+).
        landmarks: landmark name → ``(3,)`` float64 world position (mm), in DeepFluoro's alphabetical order.
        world: the world convention, ``"RAS"``.
    """

    hu: torch.Tensor
    affine: torch.Tensor
    landmarks: dict[str, torch.Tensor]
    world: str = "RAS"

    def landmark_array(self) -> torch.Tensor:
        """``(14, 3)`` float64 landmark positions (mm) in the order of ``landmarks``."""
        return torch.stack(list(self.landmarks.values()))


def _rot(axis: str, angle: float) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    if axis == "x":
        m = [[1, 0, 0], [0, c, -s], [0, s, c]]
    elif axis == "y":
        m = [[c, 0, s], [0, 1, 0], [-s, 0, c]]
    else:
        m = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    return torch.tensor(m, dtype=torch.float64)


class _Grid:
    """Voxel-centre coordinates (mm, patient frame relative to the volume centre) and SDF primitives."""

    def __init__(self, shape, spacing, device=None):
        axes = [
            (torch.arange(n, dtype=torch.float32, device=device) - (n - 1) / 2) * float(h)
            for n, h in zip(shape, spacing)
        ]
        self.x, self.y, self.z = torch.meshgrid(*axes, indexing="ij")

    def _local(self, c, R=None):
        c = [float(v) for v in c]
        dx, dy, dz = self.x - c[0], self.y - c[1], self.z - c[2]
        if R is None:
            return dx, dy, dz
        # p_local = Rᵀ (p − c)
        R = R.tolist()
        return (
            R[0][0] * dx + R[1][0] * dy + R[2][0] * dz,
            R[0][1] * dx + R[1][1] * dy + R[2][1] * dz,
            R[0][2] * dx + R[1][2] * dy + R[2][2] * dz,
        )

    def sphere(self, c, r):
        dx, dy, dz = self._local(c)
        return torch.sqrt(dx * dx + dy * dy + dz * dz) - r

    def ellipsoid(self, c, radii, R=None):
        """Approximate signed distance (exact on the surface, a bound elsewhere) to an ellipsoid."""
        dx, dy, dz = self._local(c, R)
        a, b, cc = (float(v) for v in radii)
        k0 = torch.sqrt((dx / a) ** 2 + (dy / b) ** 2 + (dz / cc) ** 2)
        k1 = torch.sqrt((dx / a**2) ** 2 + (dy / b**2) ** 2 + (dz / cc**2) ** 2).clamp_min(1e-6)
        return k0 * (k0 - 1) / k1

    def capsule(self, a, b, r):
        a = torch.as_tensor(a, dtype=torch.float64)
        b = torch.as_tensor(b, dtype=torch.float64)
        ab = b - a
        denom = float(ab @ ab)
        dx, dy, dz = self._local(a)
        h = ((dx * float(ab[0]) + dy * float(ab[1]) + dz * float(ab[2])) / denom).clamp(0, 1)
        ex, ey, ez = dx - h * float(ab[0]), dy - h * float(ab[1]), dz - h * float(ab[2])
        return torch.sqrt(ex * ex + ey * ey + ez * ez) - r


class _Union:
    """Signed distance of a union of shapes, accumulated as a running minimum."""

    def __init__(self):
        self.value = None

    def append(self, sdf: torch.Tensor) -> None:
        self.value = sdf if self.value is None else torch.minimum(self.value, sdf)


def _smooth_noise(shape, generator, cells: int = 8, device=None) -> torch.Tensor:
    """Band-limited noise in [−1, 1]-ish: a coarse random grid, trilinearly upsampled (deterministic).

    The coarse grid is drawn on the CPU generator, so the draws do not depend on ``device``."""
    coarse = torch.rand((1, 1, cells, cells, cells), generator=generator, dtype=torch.float32) * 2 - 1
    coarse = coarse.to(device) if device is not None else coarse
    return torch.nn.functional.interpolate(coarse, size=tuple(shape), mode="trilinear", align_corners=True)[
        0, 0
    ]


def _occupancy(sdf: torch.Tensor, h: float) -> torch.Tensor:
    """Anti-aliased inside fraction of a voxel of size ``h`` mm (linear ramp over one voxel at the surface)."""
    return (0.5 - sdf / h).clamp(0.0, 1.0)


def _side(sign: float, jit, scale: float):
    """Key points (mm) of one hip bone and femur; ``sign`` = +1 right, −1 left (RAS: right is +x)."""
    s = sign
    left = s < 0
    # Asymmetry: the left wing is larger and flares more; the right femur is more abducted.
    wing = 1.06 if left else 1.0
    flare = math.radians(24 if left else 18)
    P = {}
    P["FH"] = jit((s * 88, 8, -45))
    P["acetabulum"] = P["FH"] + torch.tensor([-s * 10, -4, 6], dtype=torch.float64) * scale
    R_wing = _rot("z", -s * math.radians(30)) @ _rot("y", -s * flare)
    P["wing_R"] = R_wing
    P["wing_c"] = jit((s * 92, -15, 45))
    P["wing_axes"] = torch.tensor([8.0, 62.0 * wing, 48.0 * wing], dtype=torch.float64) * scale
    a = P["wing_axes"]

    def local(u, w):  # a point of the wing's mid-plane, (u, w) along its long and vertical axes
        return P["wing_c"] + R_wing @ torch.tensor([0.0, u, w], dtype=torch.float64)

    P["ASIS"] = local(0.85 * a[1], 0.45 * a[2])
    P["wing_low"] = local(0.0, -0.7 * a[2])
    P["wing_post_low"] = local(-0.55 * a[1], -0.55 * a[2])
    P["wing_post"] = local(-0.8 * a[1], 0.0)
    P["sacrum_side"] = jit((s * 38, -55, 35))
    P["ischial_spine"] = jit((s * 62, -35, -40))
    P["A1"] = P["FH"] + torch.tensor([-s * 20, 18, -8], dtype=torch.float64) * scale
    P["SP"] = jit((s * 14, 62, -58))
    P["IP"] = jit((s * 14, 58, -85))
    P["IR"] = jit((s * 48, 30, -103))
    P["IT"] = jit((s * 66, -12, -98))
    P["A2"] = P["FH"] + torch.tensor([-s * 8, -16, -22], dtype=torch.float64) * scale
    P["GT"] = jit((s * 128, -2, -72 if not left else -78))
    P["shaft_end"] = jit((s * (124 if not left else 116), 2, -270))
    return P


def make_phantom(
    shape: tuple[int, int, int] = (96, 96, 96),
    *,
    fov_mm: tuple[float, float, float] = DEFAULT_FOV_MM,
    seed: int = 0,
    center_mm: tuple[float, float, float] = (0.0, 0.0, 0.0),
    device: torch.device | str | None = None,
) -> Phantom:
    """Build the pelvis phantom.

    Args:
        shape: ``(X, Y, Z)`` voxels (each ≥ 8).
        fov_mm: extent of the volume along x, y, z (mm); the voxel spacing is ``fov_mm / shape``.
        seed: deterministic anatomy jitter and texture.
        center_mm: world position (mm) of the volume centre (the affine is axis-aligned RAS+).
        device: where to build (and return) the volume; a GPU builds a 256³ phantom in well under a second.
            The random draws come from a CPU generator, so a seed gives the same anatomy on every device (the
            voxel values agree to float32 round-off).

    Returns:
        A :class:`Phantom` (HU volume, affine, 14 landmarks in world mm).
    """
    shape = tuple(int(n) for n in shape)
    if len(shape) != 3 or any(n < 8 for n in shape):
        raise ValueError(f"phantom shape must be 3 sizes >= 8 voxels, got {shape}")
    fov = tuple(float(f) for f in fov_mm)
    if len(fov) != 3 or not all(math.isfinite(f) and f > 0 for f in fov):
        raise ValueError(f"fov_mm must be 3 positive sizes in mm, got {fov_mm}")
    center = torch.tensor([float(c) for c in center_mm], dtype=torch.float64)
    if center.shape != (3,) or not torch.isfinite(center).all():
        raise ValueError(f"center_mm must be 3 finite numbers, got {center_mm}")

    gen = torch.Generator().manual_seed(int(seed))
    scale = 1.0 + 0.03 * (2 * torch.rand((), generator=gen, dtype=torch.float64).item() - 1)

    def jit(p):
        noise = (torch.rand(3, generator=gen, dtype=torch.float64) * 2 - 1) * 2.0
        return torch.tensor(p, dtype=torch.float64) * scale + noise

    spacing = [f / n for f, n in zip(fov, shape)]
    h = max(spacing)  # anti-aliasing width and minimum cortical thickness
    g = _Grid(shape, spacing, device)

    # --- soft tissue --------------------------------------------------------------------------------
    bx, by = 165.0 * scale, 125.0 * scale
    body = torch.sqrt((g.x / bx) ** 2 + ((g.y - 10) / by) ** 2) - 1  # ~ relative depth below the skin
    body_sdf = body * min(bx, by)
    inside_body = _occupancy(body_sdf, h)
    fat_depth = 18.0 * scale
    muscle = _occupancy(body_sdf + fat_depth, h)
    hu = _AIR + inside_body * (_FAT - _AIR) + muscle * (_MUSCLE - _FAT)
    hu = hu + muscle * 12.0 * _smooth_noise(shape, gen, cells=12, device=device)
    for c, r in (((-45, 40, 60), (25, 18, 15)), ((30, 55, 85), (15, 12, 10))):
        gas = _occupancy(g.ellipsoid(jit(c), torch.tensor(r) * scale), h)
        hu = hu + gas * (_GAS - hu)

    # --- bones ------------------------------------------------------------------------------------------
    sides = {"r": _side(+1.0, jit, scale), "l": _side(-1.0, jit, scale)}
    # Unions are running minima (not a stack of full volumes) to keep memory at a few volumes.
    parts = _Union()
    joints = _Union()
    heads = _Union()
    for P in sides.values():
        parts.append(g.ellipsoid(P["wing_c"], P["wing_axes"], P["wing_R"]))
        parts.append(g.capsule(P["wing_low"], P["acetabulum"], 16 * scale))
        parts.append(g.capsule(P["wing_post_low"], P["ischial_spine"], 11 * scale))
        parts.append(g.capsule(P["wing_post"], P["sacrum_side"], 12 * scale))
        parts.append(g.sphere(P["acetabulum"], 33 * scale))
        ring = [P["A1"], P["SP"], P["IP"], P["IR"], P["IT"], P["A2"]]
        radii = [9, 10, 8, 12, 13]
        for a, b, r in zip(ring[:-1], ring[1:], radii):
            parts.append(g.capsule(a, b, r * scale))
        parts.append(g.capsule(P["ischial_spine"], P["IT"], 9 * scale))
        joints.append(g.sphere(P["FH"], 27 * scale))
        heads.append(g.sphere(P["FH"], 23 * scale))
        heads.append(g.capsule(P["FH"], P["GT"], 14 * scale))
        heads.append(g.sphere(P["GT"], 17 * scale))
        heads.append(g.capsule(P["GT"], P["shaft_end"], 13 * scale))
    R_sac = _rot("x", math.radians(-25))
    parts.append(g.ellipsoid(jit((0, -58, 30)), torch.tensor([42.0, 22.0, 55.0]) * scale, R_sac))
    parts.append(g.capsule(jit((0, -70, -20)), jit((0, -78, -45)), 8 * scale))  # coccyx
    spine_x = 3.0  # the spine sits slightly right of the midline (asymmetry)
    for z0 in (108.0, 142.0):  # L5 and the lower half of L4
        parts.append(g.ellipsoid(jit((spine_x, -32, z0)), torch.tensor([25.0, 19.0, 13.0]) * scale))
        parts.append(g.capsule(jit((spine_x, -52, z0 - 3)), jit((spine_x, -80, z0 - 8)), 5 * scale))
        parts.append(g.capsule(jit((spine_x - 40, -45, z0)), jit((spine_x + 40, -45, z0)), 5 * scale))
    pelvis = torch.maximum(parts.value, -joints.value)  # carve the joint spaces
    femurs = heads.value
    bone_sdf = torch.minimum(pelvis, femurs)

    cortex_t = max(3.0 * scale, h)
    bone = _occupancy(bone_sdf, h)
    marrow = _occupancy(bone_sdf + cortex_t, h)
    texture = _smooth_noise(shape, gen, cells=max(8, min(shape) // 3), device=device)
    marrow_hu = _MARROW + 80.0 * texture
    hu = hu + bone * (_CORTEX - hu) + marrow * (marrow_hu - _CORTEX)
    nodule = _occupancy(g.sphere(jit((48, 20, 10)), 7 * scale), h)  # right-sided calcification
    hu = hu + nodule * (_NODULE - hu)

    # --- landmarks (patient frame relative to the centre) ----------------------------------------------
    marks = {}
    for tag, P in sides.items():
        ring_c = torch.stack([P["A1"], P["SP"], P["IP"], P["IR"], P["IT"], P["A2"]]).mean(0)  # foramen centre

        def toward(p, target, dist):
            d = target - p
            return p + d / d.norm() * dist

        sgn = 1.0 if tag == "r" else -1.0
        marks[f"ASIS-{tag}"] = P["ASIS"]
        marks[f"FH-{tag}"] = P["FH"]
        gsn_axis = 0.5 * (P["wing_post_low"] + P["ischial_spine"])
        marks[f"GSN-{tag}"] = (
            gsn_axis + torch.tensor([0.0, -1.0, 0.0], dtype=torch.float64) * 0.6 * 11 * scale
        )
        marks[f"IOF-{tag}"] = toward(0.5 * (P["IP"] + P["IR"]), ring_c, 0.6 * 8 * scale)
        marks[f"MOF-{tag}"] = toward(0.5 * (P["SP"] + P["IP"]), ring_c, 0.6 * 10 * scale)
        medial = torch.tensor([-sgn, 0.0, 0.0], dtype=torch.float64)
        up = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
        marks[f"SPS-{tag}"] = P["SP"] + (medial + up) * 4.0 * scale
        marks[f"IPS-{tag}"] = P["IP"] + (medial - up) * 4.0 * scale
    landmarks = {name: marks[name] + center for name in DEEPFLUORO_LANDMARKS}

    affine = torch.eye(4, dtype=torch.float64)
    affine[:3, :3] = torch.diag(torch.tensor(spacing, dtype=torch.float64))
    affine[:3, 3] = center - torch.tensor(
        [(n - 1) / 2 * s for n, s in zip(shape, spacing)], dtype=torch.float64
    )
    return Phantom(hu=hu.to(torch.float32).contiguous(), affine=affine, landmarks=landmarks)
