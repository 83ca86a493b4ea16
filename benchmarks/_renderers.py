"""The workload and the renderers that benchmarks/drr_speed.py times side by side: the volume (DiffDRR's bundled
chest CT, a CT of the user's, or a synthetic one of its shape), distinct poses, warp_drr's adapters (``DRR`` and
``project()``), DiffDRR 0.6.1's, ASTRA Toolbox's forward projector (``AstraRenderer``, CUDA only), the sanity check
that warp_drr and DiffDRR render the same rays to float32 precision, and ASTRA's image agreement with warp_drr's
Siddon. Timing, tables and JSON are drr_speed.py's."""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from pathlib import Path

HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))
if str(HERE.parent) not in sys.path:  # a fresh clone runs without `pip install -e .`
    sys.path.append(str(HERE.parent))

import _astra_geometry as astra_geometry
import _measure as measure
import _record as run_record
import numpy as np
import torch

# DiffDRR's AP frame change (diffdrr.data.read, orientation="AP"): its camera is reoriented by this before the pose.
REORIENT_AP = np.array([[1, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 0], [0, 0, 0, 1]], dtype=np.float64)
# DiffDRR (reverse_x_axis=True) puts pixel (row, col) at camera ((W/2 - col - 1/2) dx, (H/2 - row - 1/2) dy, sdd);
# warp_drr at ((col - (W-1)/2) dx, (row - (H-1)/2) dy, sdd): the two camera frames differ by a half turn about z.
FLIP_XY = np.diag([-1.0, -1.0, 1.0, 1.0])
CAM_DIFFDRR_FROM_WARP = REORIENT_AP @ FLIP_XY

DIFFDRR_CT = "cxr.nii.gz"  # the chest CT the diffdrr wheel bundles (diffdrr/data/)
MU_WATER = 0.02  # mm^-1, the scale of the density both renderers integrate (see Workload)


# --------------------------------------------------------------------------------------------------------------
# Workload: the volume, its affine, the poses
# --------------------------------------------------------------------------------------------------------------


@dataclass
class Workload:
    density: torch.Tensor  # (X, Y, Z) float32 on CPU: the values both renderers integrate
    affine: np.ndarray  # (4, 4) voxel -> world (mm), re-centred so the volume centre is the world origin
    source: str
    path: str | None
    spacing: tuple[float, float, float]


def _centre(affine: np.ndarray, shape) -> np.ndarray:
    """Translate the affine so the volume's centre (voxel (shape-1)/2) sits at the world origin (as DiffDRR's
    ``canonicalize`` does); both renderers get this same affine."""
    a = np.array(affine, dtype=np.float64)
    centre = a[:3, :3] @ ((np.asarray(shape[:3], dtype=np.float64) - 1) / 2) + a[:3, 3]
    a[:3, 3] -= centre
    return a


def _hu_to_density(hu: torch.Tensor) -> torch.Tensor:
    """A linear attenuation-like density: max(HU + 1000, 0) / 1000 × 0.02 mm⁻¹ (water ≈ 0.02 mm⁻¹)."""
    return ((hu.float() + 1000.0).clamp_min(0.0) * (MU_WATER / 1000.0)).contiguous()


def _synthetic_hu(shape, spacing, seed: int) -> torch.Tensor:
    """A chest-like, deliberately asymmetric phantom in HU (Siddon's cost depends on geometry, not values).

    Air outside an elliptic body of soft tissue with noise, two lungs, a posterior spine, and a dense marker on
    the patient's left (+x in RAS) so that a mirrored or transposed rendering cannot pass the sanity check.
    """
    X, Y, Z = shape
    g = torch.Generator().manual_seed(seed)
    x = (torch.arange(X, dtype=torch.float32) - (X - 1) / 2) * spacing[0]
    y = (torch.arange(Y, dtype=torch.float32) - (Y - 1) / 2) * spacing[1]
    z = (torch.arange(Z, dtype=torch.float32) - (Z - 1) / 2) * spacing[2]
    ex, ey, ez = X * spacing[0] / 2, Y * spacing[1] / 2, Z * spacing[2] / 2
    xx, yy = x[:, None], y[None, :]
    body = (xx / (0.85 * ex)) ** 2 + (yy / (0.65 * ey)) ** 2 <= 1.0  # (X, Y)
    lung = lambda cx: ((xx - cx) / (0.3 * ex)) ** 2 + ((yy - 0.1 * ey) / (0.4 * ey)) ** 2 <= 1.0
    lungs = lung(-0.4 * ex) | lung(0.4 * ex)
    spine = (xx / (0.08 * ex)) ** 2 + ((yy + 0.45 * ey) / (0.1 * ey)) ** 2 <= 1.0
    hu = torch.full((X, Y, Z), -1000.0)
    hu[body] = 40.0
    hu += torch.where(body[:, :, None], torch.randn(X, Y, Z, generator=g) * 30.0, torch.zeros(()))
    zfrac = (z / ez).abs()[None, None, :]
    hu = torch.where(lungs[:, :, None] & (zfrac < 0.8), torch.full((), -800.0), hu)
    hu = torch.where(spine[:, :, None], torch.full((), 700.0), hu)
    marker = (
        (x[:, None, None] - 0.55 * ex) ** 2
        + (y[None, :, None] - 0.2 * ey) ** 2
        + (z - 0.3 * ez)[None, None] ** 2
    ) <= (0.08 * min(ex, ey, ez)) ** 2
    hu = torch.where(marker, torch.full((), 1500.0), hu)
    return hu


def _bundled_ct() -> Path | None:
    try:
        import diffdrr
    except Exception:  # noqa: BLE001
        return None
    p = Path(diffdrr.__file__).resolve().parent / "data" / DIFFDRR_CT
    return p if p.is_file() else None


def load_workload(args) -> Workload:
    path = None
    if args.ct:
        path = Path(args.ct)
        source = f"NIfTI {path.name}"
    elif not args.synthetic and (p := _bundled_ct()) is not None:
        path = p
        source = "DiffDRR's bundled chest CT (diffdrr/data/cxr.nii.gz)"
    if path is not None:
        import nibabel as nib

        img = nib.load(str(path))
        data = np.asarray(img.dataobj, dtype=np.float32)
        data = data.reshape(data.shape[:3]) if data.ndim > 3 and all(s == 1 for s in data.shape[3:]) else data
        if data.ndim != 3:
            raise SystemExit(f"{path}: expected a 3-D volume, got shape {data.shape}")
        hu = torch.from_numpy(data)
        affine = np.asarray(img.affine, dtype=np.float64)
        spacing = tuple(float(s) for s in np.linalg.norm(affine[:3, :3], axis=0))
    else:
        shape = tuple(args.volume_shape)
        spacing = tuple(args.volume_spacing)
        hu = _synthetic_hu(shape, spacing, args.seed)
        affine = np.diag([*spacing, 1.0])
        source = "synthetic chest-like phantom made in code"
    return Workload(
        _hu_to_density(hu), _centre(affine, hu.shape), source, None if path is None else str(path), spacing
    )


def _rotvec_to_matrix(v: np.ndarray) -> np.ndarray:
    theta = float(np.linalg.norm(v))
    if theta < 1e-12:
        return np.eye(3)
    k = v / theta
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(theta) * K + (1 - math.cos(theta)) * (K @ K)


def diffdrr_poses(batch: int, sdr: float, seed: int, jitter_deg: float, jitter_mm: float) -> np.ndarray:
    """DiffDRR poses ``(B, 4, 4)`` (its camera -> world, before its AP reorientation), float64.

    Pose 0 is the exact AP view: source ``sdr`` mm anterior (+y) of the volume centre, looking posterior. The
    others turn that view about the volume centre by a random rotation (uniform rotation vector, each component
    within ±jitter_deg) and shift it (±jitter_mm per axis), deterministically from ``seed``: a batch is B
    distinct views of the volume, not one image repeated (a repeated pose flatters the caches).
    """
    rng = np.random.default_rng(seed)
    out = np.zeros((batch, 4, 4))
    for b in range(batch):
        R = np.eye(3)
        t = np.array([0.0, sdr, 0.0])
        if b > 0:
            R = _rotvec_to_matrix(np.deg2rad(rng.uniform(-jitter_deg, jitter_deg, 3)))
            t = R @ t + rng.uniform(-jitter_mm, jitter_mm, 3)
        out[b, :3, :3] = R
        out[b, :3, 3] = t
        out[b, 3, 3] = 1.0
    return out


def warp_poses(diffdrr_pose: np.ndarray) -> np.ndarray:
    """The warp_drr pose ``T_world_from_cam`` whose rays equal DiffDRR's for the DiffDRR pose ``E``:
    ``E @ REORIENT_AP @ diag(-1, -1, 1, 1)`` (a proper rotation: the half turn about the camera z axis maps
    warp_drr's pixel grid onto DiffDRR's ``reverse_x_axis=True`` grid)."""
    return diffdrr_pose @ CAM_DIFFDRR_FROM_WARP


# --------------------------------------------------------------------------------------------------------------
# Renderers
# --------------------------------------------------------------------------------------------------------------


def diffdrr_status() -> tuple[bool, str]:
    """(importable, version or the reason it is not)."""
    try:
        import torchio  # noqa: F401
        from diffdrr.drr import DRR  # noqa: F401
        from diffdrr.pose import RigidTransform  # noqa: F401
    except Exception as exc:  # noqa: BLE001 - any import failure means "no DiffDRR rows"
        return False, f"{type(exc).__name__}: {exc}"
    return True, run_record.module_version("diffdrr") or "unknown"


def warp_status() -> tuple[bool, str]:
    try:
        import warp_drr
    except Exception as exc:  # noqa: BLE001
        return False, f"{type(exc).__name__}: {exc}"
    return True, getattr(warp_drr, "__version__", "unknown")


class WarpRenderer:
    name = "warp_drr"

    def __init__(
        self, wl: Workload, device, size, spacing, sdd, method, dtype, samples_per_voxel, check=False
    ):
        import warp_drr

        self.detector = warp_drr.Detector(size, size, sdd, spacing, spacing)
        volume = wl.density.to(device=device, dtype=dtype)
        affine = torch.as_tensor(wl.affine, dtype=torch.float64)
        self.drr = warp_drr.DRR(
            volume, affine, self.detector, method=method, samples_per_voxel=samples_per_voxel, check=check
        )
        self.device = device

    def pose(self, E: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(warp_poses(E), dtype=torch.float32, device=self.device)

    def render(self, pose: torch.Tensor) -> torch.Tensor:
        return self.drr(pose)


class ProjectRenderer(WarpRenderer):
    """``warp_drr.project(volume, affine, sources, targets)`` on explicit rays laid out as DiffDRR's detector makes
    them — sources ``(B, 1, 3)``, targets ``(B, H*W, 3)`` — the path a DiffDRR user switching over takes first.
    The rays are those the module traces (``DRR.rays``). Forward: the rays are given (made outside the timing);
    forward + backward: rays made from the pose leaf by torch ops, then ``project``, then the pose gradient."""

    name = "warp_drr.project"

    def __init__(self, *a, project_check: bool = False, **kw):
        super().__init__(*a, **kw)
        self.affine = self.drr.affine.cpu()
        self.project_check = project_check  # True: project()'s defaults, as a new user calls it
        if project_check:
            self.name = "warp_drr.project+check"

    def rays(self, pose: torch.Tensor):
        sources, targets = self.drr.rays(pose)
        return sources.reshape(pose.shape[0], 1, 3), targets.reshape(pose.shape[0], -1, 3)

    def project(self, sources, targets) -> torch.Tensor:
        import warp_drr

        img = warp_drr.project(
            self.drr.volume,
            self.affine,
            sources,
            targets,
            method=self.drr.method,
            samples_per_voxel=self.drr.samples_per_voxel,
            check=self.project_check,
        )
        return img.view(targets.shape[0], 1, self.detector.height, self.detector.width)

    def render(self, pose: torch.Tensor) -> torch.Tensor:
        return self.project(*self.rays(pose))


class DiffDRRRenderer:
    name = "diffdrr"

    def __init__(self, wl: Workload, device, size, spacing, sdd, method, n_points):
        import torchio
        from diffdrr.drr import DRR
        from diffdrr.pose import RigidTransform

        self._rigid = RigidTransform
        # The subject as diffdrr.data.read builds it, through torchio's public names; the density is passed
        # as-is (no HU transform, no re-centring: the affine is already centred) so both renderers integrate the
        # same values in the same frame.
        image = torchio.ScalarImage(tensor=wl.density[None].clone(), affine=wl.affine.copy())
        subject = torchio.Subject(
            volume=image,
            density=image,
            mask=None,
            orientation="AP",
            reorient=torch.tensor(REORIENT_AP, dtype=torch.float32),
            fiducials=None,
        )
        self.drr = DRR(
            subject,
            sdd=sdd,
            height=size,
            delx=spacing,
            width=size,
            dely=spacing,
            x0=0.0,
            y0=0.0,
            reverse_x_axis=True,
            renderer=method,
        ).to(device)
        self.kwargs = {"n_points": n_points} if method == "trilinear" else {}
        self.device = device

    def pose(self, E: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(E, dtype=torch.float32, device=self.device)

    def render(self, pose: torch.Tensor) -> torch.Tensor:
        return self.drr(self._rigid(pose), **self.kwargs)


def astra_status(device=None) -> tuple[bool, str]:
    """(usable, version or the reason it is not): ``import astra`` works, ``astra.use_cuda()`` is true and, when
    ``device`` is given, it is a CUDA device (ASTRA's FP3D_CUDA runs on the GPU only)."""
    ok, detail = _astra_import()
    if device is not None and device.type != "cuda":
        return False, f"ASTRA's FP3D_CUDA needs a CUDA device (--device {device.type})" + ("" if ok else f"; {detail}")
    return ok, detail


def _astra_import() -> tuple[bool, str]:
    try:
        import astra
    except Exception as exc:  # noqa: BLE001 - any import failure means "no ASTRA rows"
        if isinstance(exc, ModuleNotFoundError) and exc.name == "astra":
            return False, "astra-toolbox is not installed"
        return False, f"astra-toolbox fails to import ({type(exc).__name__}: {exc})"
    version = getattr(astra, "__version__", None) or run_record.package_versions(["astra-toolbox"])["astra-toolbox"]
    version = version or "unknown"
    try:
        cuda = bool(astra.use_cuda())
    except Exception as exc:  # noqa: BLE001
        return False, f"astra {version}: astra.use_cuda() failed ({type(exc).__name__}: {exc})"
    if not cuda:
        return False, f"astra {version} is installed but astra.use_cuda() is false (no CUDA build or no GPU)"
    return True, str(version)


class AstraViews:
    """One batch of views made for ASTRA: its projector (``cone_vec`` geometry of the batch's poses), the output
    projection buffer ``(rows, views, cols)`` on the GPU and its ``GPULink``. Deleting it frees the projector."""

    def __init__(self, astra, projector_id: int, proj: torch.Tensor, link, vectors: np.ndarray):
        self._astra = astra
        self.projector_id = projector_id
        self.proj = proj
        self.link = link
        self.vectors = vectors
        self.shape = (vectors.shape[0], 4, 4)  # as a (B, 4, 4) pose batch reads

    def __del__(self):
        try:
            self._astra.projector3d.delete(self.projector_id)
        except Exception:  # noqa: BLE001 - interpreter shutdown, or already gone
            pass


class AstraRenderer:
    """ASTRA Toolbox's cone-beam GPU forward projector (``FP3D_CUDA`` through ``astra.experimental.direct_FP3D``,
    projector ``cuda3d``, geometry ``cone_vec``) on the rays warp_drr traces: a peer row beside warp_drr's Siddon,
    forward only (ASTRA has no gradient to a pose).

    ASTRA's projector is its own: ray-driven, one sample per volume slice along the ray's dominant axis, bilinear
    within the slice (its texture unit's interpolation), times the ray length per slice — an interpolating
    line integral, not Siddon's exact one; images agree by correlation, not to float32 round-off (the sanity check
    prints both).

    Geometry (benchmarks/_astra_geometry.py, tested on the CPU): the volume stays on the GPU, the very ``(X, Y, Z)``
    float32 tensor warp_drr renders, linked as ASTRA's ``(slices, rows, cols)`` array —
    ``GPULink(ptr, Z, Y, X, Z * 4)`` — so ASTRA ``x`` = our axis 2, ``y`` = axis 1, ``z`` = axis 0, no transpose
    copy. The volume geometry is given in **millimetres**: ``create_vol_geom(Y, Z, X, -Z sz/2, Z sz/2, -Y sy/2,
    Y sy/2, -X sx/2, X sx/2)`` (rows, cols, slices, then min/max x, y, z; ``sx, sy, sz`` the voxel spacing along our
    axes 0, 1, 2), centred on the volume centre; the ``cone_vec`` rows (source, detector centre, column step, row
    step) are ``DRR.rays(T)``'s source and pixel grid mapped into that frame through the inverse affine. ASTRA's
    projection is then the line integral in volume units x mm, as warp_drr's. This needs an affine without shear
    (orthogonal columns; flips and anisotropic spacing are fine), which every workload here has.

    The output is ASTRA's ``(rows, views, cols)`` buffer; ``render`` returns it as ``(B, 1, H, W)`` (a permuted view,
    no copy). Building a batch (rays on the CPU in float64, the ``cone_vec`` rows, ASTRA's projector) happens in
    ``pose``, outside the timed call. Memory: ASTRA copies the volume into a CUDA texture array on every call and
    allocates it outside torch's allocator, so torch's peak counter misses about one volume's bytes.
    """

    name = "astra"
    require_cuda = True  # tests drive the adapter on the CPU with a stand-in astra module

    def __init__(self, wl: Workload, device, size, spacing, sdd, method: str = "siddon"):
        if method != "siddon":
            raise ValueError("the ASTRA row is ASTRA's forward projector compared with warp_drr's Siddon only")
        if device.type != "cuda" and self.require_cuda:
            raise RuntimeError(f"ASTRA's FP3D_CUDA needs a CUDA device, not {device}")
        import astra
        import astra.experimental  # noqa: F401 - direct_FP3D lives there
        import warp_drr

        self._astra = astra
        self.device = device
        if device.type == "cuda":
            astra.set_gpu_index(device.index if device.index is not None else torch.cuda.current_device())
        self.volume = wl.density.to(device=device, dtype=torch.float32).contiguous()
        self.frame = astra_geometry.astra_frame(wl.affine, tuple(self.volume.shape), "mm")
        self.vol_geom = astra.create_vol_geom(*self.frame.vol_geom_args)
        x, y, z = self.frame.link_dims
        self.vol_link = astra.data3d.GPULink(self.volume.data_ptr(), x, y, z, x * 4)
        self.detector = warp_drr.Detector(size, size, sdd, spacing, spacing)
        # warp_drr's own rays, made on the CPU in float64 by a DRR that only serves DRR.rays (a 1-voxel volume)
        self._rays = warp_drr.DRR(
            torch.zeros(1, 1, 1), torch.as_tensor(wl.affine, dtype=torch.float64), self.detector, check=False
        )

    def vectors(self, E: np.ndarray) -> np.ndarray:
        """The ``cone_vec`` rows ``(B, 12)`` of DiffDRR poses ``E`` (the rays warp_drr traces for them)."""
        T = torch.as_tensor(warp_poses(E), dtype=torch.float64)
        rows = []
        for b in range(T.shape[0]):  # one pose at a time: the (H, W, 3) float64 targets of 1536² are 57 MB
            sources, targets = self._rays.rays(T[b : b + 1])
            rows.append(astra_geometry.cone_vec_rows(sources.reshape(1, 3).numpy(), targets.numpy(), self.frame))
        return np.concatenate(rows)

    def pose(self, E: np.ndarray) -> AstraViews:
        astra = self._astra
        vectors = self.vectors(E)
        H, W = self.detector.height, self.detector.width
        proj_geom = astra.create_proj_geom("cone_vec", H, W, vectors)
        projector_id = astra.create_projector("cuda3d", proj_geom, self.vol_geom)
        # zeros, not empty: were ASTRA to fail without raising, the image would be 0, which the sanity check flags
        proj = torch.zeros((H, len(vectors), W), dtype=torch.float32, device=self.device)
        link = astra.data3d.GPULink(proj.data_ptr(), W, len(vectors), H, W * 4)
        return AstraViews(astra, projector_id, proj, link, vectors)

    def render(self, views: AstraViews) -> torch.Tensor:
        self._astra.experimental.direct_FP3D(views.projector_id, self.vol_link, views.link)
        return astra_geometry.image_from_projection(views.proj)


def render_calls(renderer, pose: torch.Tensor):
    """The two timed callables: forward without grad, forward + backward to the (B, 4, 4) pose (ASTRA: forward
    only, ``pose`` being its ``AstraViews``)."""

    if isinstance(renderer, AstraRenderer):
        return {"forward": lambda: renderer.render(pose)}

    def forward():
        with torch.no_grad():
            return renderer.render(pose)

    if isinstance(renderer, ProjectRenderer):  # explicit rays: made once, outside the timed call
        with torch.no_grad():
            rays = renderer.rays(pose)

        def forward():
            with torch.no_grad():
                return renderer.project(*rays)

    leaf = pose.detach().clone().requires_grad_(True)

    def forward_backward():
        image = renderer.render(leaf)
        (grad,) = torch.autograd.grad(image.mean(), leaf)
        return grad

    return {"forward": forward, "forward+backward": forward_backward}


# --------------------------------------------------------------------------------------------------------------
# Sanity check: both renderers, one configuration, the same rays
# --------------------------------------------------------------------------------------------------------------

# Siddon is exact in both; float32 crossings leave ~1e-6..1e-5. DiffDRR's trilinear takes n_points samples over one
# alpha range shared by the whole batch, warp_drr samples each ray's own segment: a quadrature difference only.
SANITY_TOL = {"siddon": 1e-3, "trilinear": 3e-2}


def _rel_l2(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).norm() / b.norm().clamp_min(1e-30))


def _orientations(b: torch.Tensor) -> dict:
    """``b`` (..., H, W) as it is and mirrored or transposed: a peer's image matching one of the others better
    names the convention the adapters got wrong."""
    return {
        "none": b,
        "cols reversed": b.flip(-1),
        "rows reversed": b.flip(-2),
        "both reversed": b.flip(-1, -2),
        "transposed": b.transpose(-1, -2),
    }


def sanity_check(wl: Workload, args, device, methods) -> list[dict]:
    size = args.sanity_size or min(min(args.sizes), 256)
    spacing = args.fov / size
    E = diffdrr_poses(2, args.sdr, args.seed, args.jitter_deg, args.jitter_mm)
    results = []
    for method in methods:
        res = {"method": method, "size": size, "batch": 2}
        try:
            w = WarpRenderer(
                wl, device, size, spacing, args.sdd, method, torch.float32, args.samples_per_voxel, check=True
            )
            with torch.no_grad():
                a = w.render(w.pose(E)).double().cpu()
            del w
            d = DiffDRRRenderer(wl, device, size, spacing, args.sdd, method, args.diffdrr_n_points)
            with torch.no_grad():
                b = d.render(d.pose(E)).double().cpu()
            del d
        except Exception as exc:
            if args.fail_on_error:
                raise
            res.update(status="error", message=f"{type(exc).__name__}: {exc}"[:500])
            results.append(res)
            continue
        diffs = {k: _rel_l2(a, v) for k, v in _orientations(b).items()}
        best = min(diffs, key=diffs.get)
        res.update(
            status="ok",
            shape=list(a.shape),
            rel_l2=diffs["none"],
            max_abs_rel=float((a - b).abs().max() / b.abs().max().clamp_min(1e-30)),
            warp_mean=float(a.mean()),
            diffdrr_mean=float(b.mean()),
            best_alignment=best,
            alignment_rel_l2=diffs,
            tolerance=SANITY_TOL[method],
            passed=diffs["none"] <= SANITY_TOL[method],
        )
        results.append(res)
        measure.free_memory(device)
    return results


# --------------------------------------------------------------------------------------------------------------
# ASTRA's image against warp_drr's Siddon: agreement by correlation and after a fitted scale
# --------------------------------------------------------------------------------------------------------------

# ASTRA interpolates (a sample per slice, bilinear in it) where Siddon is exact: the images agree by correlation
# (seen: >= 0.9999 on the chest CT), and, both being line integrals in mm, to a fitted scale near 1.
ASTRA_MIN_CORRELATION = 0.999
ASTRA_MAX_SCALE_ERROR = 0.02


def image_agreement(ref: torch.Tensor, img: torch.Tensor) -> dict:
    """How far ``img`` is from ``ref`` (same shape ``(B, 1, H, W)``): Pearson correlation over all pixels (and the
    worst view's), the least-squares scale ``s`` with ``s * img ~ ref``, relative L2 ``||ref - img|| / ||ref||`` as is
    and after the scale, and ``max |ref - img| / max |ref|``."""
    a, b = ref.double().reshape(ref.shape[0], -1), img.double().reshape(img.shape[0], -1)

    def corr(x, y):
        x, y = x - x.mean(), y - y.mean()
        return float((x * y).sum() / (x.norm() * y.norm()).clamp_min(1e-30))

    scale = float((a * b).sum() / (b * b).sum().clamp_min(1e-30))
    norm = a.norm().clamp_min(1e-30)
    return {
        "correlation": corr(a.ravel(), b.ravel()),
        "min_view_correlation": min(corr(a[i], b[i]) for i in range(a.shape[0])),
        "scale": scale,
        "rel_l2": float((a - b).norm() / norm),
        "rel_l2_scaled": float((a - scale * b).norm() / norm),
        "max_abs_rel": float((a - b).abs().max() / a.abs().max().clamp_min(1e-30)),
    }


def astra_sanity_check(wl: Workload, args, device) -> dict:
    """ASTRA's image of 2 poses at the sanity size beside warp_drr's Siddon (``check=True``): their agreement, the
    means, and which flip or transpose of ASTRA's image matches best (a convention error would show there)."""
    size = args.sanity_size or min(min(args.sizes), 256)
    spacing = args.fov / size
    E = diffdrr_poses(2, args.sdr, args.seed, args.jitter_deg, args.jitter_mm)
    res = {"renderer": "astra", "method": "siddon", "size": size, "batch": 2}
    try:
        w = WarpRenderer(wl, device, size, spacing, args.sdd, "siddon", torch.float32, args.samples_per_voxel, check=True)
        with torch.no_grad():
            a = w.render(w.pose(E)).double().cpu()
        del w
        r = AstraRenderer(wl, device, size, spacing, args.sdd)
        views = r.pose(E)
        b = r.render(views).double().cpu()
        del views, r
    except Exception as exc:
        if args.fail_on_error:
            raise
        res.update(status="error", message=f"{type(exc).__name__}: {exc}"[:500])
        return res
    corrs = {k: image_agreement(a, v)["correlation"] for k, v in _orientations(b).items()}
    agree = image_agreement(a, b)
    res.update(
        status="ok",
        shape=list(b.shape),
        **agree,
        warp_mean=float(a.mean()),
        astra_mean=float(b.mean()),
        best_alignment=max(corrs, key=corrs.get),
        alignment_correlation=corrs,
        min_correlation=ASTRA_MIN_CORRELATION,
        max_scale_error=ASTRA_MAX_SCALE_ERROR,
        passed=agree["correlation"] >= ASTRA_MIN_CORRELATION and abs(agree["scale"] - 1) <= ASTRA_MAX_SCALE_ERROR,
    )
    measure.free_memory(device)
    return res
