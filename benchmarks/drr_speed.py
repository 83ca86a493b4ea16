"""warp_drr against DiffDRR 0.6.1, side by side: time, peak memory and the bandwidth floor per configuration.

For every (method, detector size, batch) it times, on one device:
  * warp_drr forward under ``torch.no_grad`` and forward + backward to the pose (loss = image mean, gradient
    w.r.t. a ``(B, 4, 4)`` pose tensor with ``requires_grad``);
  * the same for DiffDRR 0.6.1 when it is importable, with the same rays, the same volume values and the same
    poses, and the ratio DiffDRR / warp_drr per row.
Before timing it renders one configuration with both and prints their relative difference, so the two provably
render the same geometry. See benchmarks/README.md for the methodology and the JSON fields.

Examples:
    python benchmarks/drr_speed.py --device cpu                 # CPU defaults: 128², batch 1 (a few minutes)
    python benchmarks/drr_speed.py --device cuda --json runs/drr_speed_cuda.json
    python benchmarks/drr_speed.py --device cuda --methods siddon --sizes 256 --batches 8
"""

from __future__ import annotations

import argparse
import math
import sys
import textwrap
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))
if str(HERE.parent) not in sys.path:  # a fresh clone runs without `pip install -e .`
    sys.path.append(str(HERE.parent))

import _common as C
import numpy as np
import torch

SCHEMA = "drr_speed/1"
METHODS = ("siddon", "trilinear")
MODES = ("forward", "forward+backward")
RENDERERS = ("warp_drr", "warp_drr.project", "warp_drr.project+check", "diffdrr")

# Defaults per device. The CPU row the issue targets is 128², batch 1; DiffDRR takes ~2-3 s per call there on two
# cores, so the CPU defaults stop at that one configuration (a few minutes with both methods and both renderers).
DEFAULTS = {
    "cuda": {"sizes": "128,256,512,1536", "batches": "1,8,32", "repeats": 10, "warmup": 3},
    "cpu": {"sizes": "128", "batches": "1", "repeats": 5, "warmup": 1},
}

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
    return True, C.module_version("diffdrr") or "unknown"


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


def _fns(renderer, pose: torch.Tensor):
    """The two timed callables: forward without grad, forward + backward to the (B, 4, 4) pose."""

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


def diffdrr_cpu_estimate(batch, size, shape, mode) -> int:
    """Rough upper estimate of DiffDRR Siddon's working memory (bytes): it materialises (X+Y+Z+3) float32 plane
    crossings per ray several times over (crossings, midpoints, xyz, samples, products; more with autograd)."""
    per = batch * size * size * (sum(shape) + 3) * 4
    return per * (14 if mode == "forward" else 20)  # measured on the chest CT at 128²: ~11x and ~14x


# --------------------------------------------------------------------------------------------------------------
# One configuration
# --------------------------------------------------------------------------------------------------------------


# Every row carries every field (null where it does not apply), so readers need no key checks.
ROW_FIELDS = (
    "n",
    "median_ms",
    "min_ms",
    "max_ms",
    "q1_ms",
    "q3_ms",
    "mean_ms",
    "times_ms",
    "warmup",
    "first_call_ms",
    "peak_bytes",
    "peak_base_bytes",
    "peak_kind",
    "peak_exact",
    "floor_ms",
    "floor_fraction",
    "floor_once_ms",
    "floor_once_fraction",
    "pipelined_ms",
    "pipelined_calls",
    "host_ms",
)


PIPELINE_MAX_MS = 5.0  # pipelined timing only where host overhead could matter (small renders)


def new_row(base: dict, mode: str, status: str = "ok", message: str | None = None) -> dict:
    base = dict({"tile": None, "pose_backward": None}, **base)
    return dict(base, mode=mode, status=status, message=message, **{f: None for f in ROW_FIELDS})


def _variants(name: str, mode: str, args, device) -> list[dict]:
    """The renderer settings a row is timed under: CUDA pixel tiles (warp_drr's module on CUDA) and, for
    forward + backward, the pose backward (Jacobian stored by the forward, or a second traversal)."""
    if not name.startswith("warp_drr"):
        return [{}]
    tiles = args.tiles if (device.type == "cuda" and name == "warp_drr") else [None]
    backwards = args.pose_backward if mode == "forward+backward" else [None]
    return [{"tile": t, "pose_backward": pb} for t in tiles for pb in backwards]


class _settings:
    """warp_drr's launch settings for one row, restored afterwards."""

    def __init__(self, variant: dict):
        self.variant = variant

    def __enter__(self):
        from warp_drr import _autograd

        self.saved = (_autograd.CUDA_PIXEL_TILE, _autograd.POSE_BACKWARD)
        if self.variant.get("tile") is not None:
            _autograd.CUDA_PIXEL_TILE = self.variant["tile"]
        if self.variant.get("pose_backward") is not None:
            _autograd.POSE_BACKWARD = self.variant["pose_backward"]

    def __exit__(self, *exc):
        from warp_drr import _autograd

        _autograd.CUDA_PIXEL_TILE, _autograd.POSE_BACKWARD = self.saved


def run_config(renderer, E, mode, args, device, base: dict, read_ms: float | None) -> dict:
    """Time one (renderer, method, size, batch, mode). ``read_ms``: time to stream the volume once at the measured
    copy bandwidth (GPU) — the floor of one DRR; a batch of B DRRs has the floor B × read_ms."""
    row = new_row(base, mode)
    try:
        pose = renderer.pose(E)
        fn = _fns(renderer, pose)[mode]
        first = C.run_warmup(fn, device, args.warmup)
        stats = C.time_repeats(fn, device, args.repeats)
        stats["warmup"] = args.warmup
        stats["first_call_ms"] = first
        row.update(stats)
        if device.type == "cuda" and renderer.name.startswith("warp_drr"):
            row["host_ms"] = C.time_host(fn, device, args.repeats)["median_ms"]
        with C.PeakMemory(device) as pm:
            out = fn()
            C.sync(device)
            del out
        row.update(pm.as_dict())
        if read_ms is not None:
            batch = pose.shape[0]
            row["floor_ms"] = batch * read_ms
            row["floor_fraction"] = batch * read_ms / row["median_ms"]
            row["floor_once_ms"] = read_ms
            row["floor_once_fraction"] = read_ms / row["median_ms"]
        if (
            device.type == "cuda"
            and renderer.name.startswith("warp_drr")
            and mode == "forward"
            and args.pipeline_calls > 0
            and row["median_ms"] < PIPELINE_MAX_MS
        ):
            p = C.time_pipelined(fn, device, calls=args.pipeline_calls, repeats=min(args.repeats, 5))
            row["pipelined_ms"] = p["median_ms"]
            row["pipelined_calls"] = args.pipeline_calls
        del fn, pose
    except Exception as exc:
        if C.is_oom(exc):
            row.update(status="OOM", message=str(exc).splitlines()[0][:300])
        else:
            if args.fail_on_error:
                raise
            row.update(status="error", message=f"{type(exc).__name__}: {exc}"[:500])
            traceback.print_exc(limit=3)
    C.free_memory(device)
    return row


# --------------------------------------------------------------------------------------------------------------
# Sanity check: both renderers, one configuration, the same rays
# --------------------------------------------------------------------------------------------------------------

# Siddon is exact in both; float32 crossings leave ~1e-6..1e-5. DiffDRR's trilinear takes n_points samples over one
# alpha range shared by the whole batch, warp_drr samples each ray's own segment: a quadrature difference only.
SANITY_TOL = {"siddon": 1e-3, "trilinear": 3e-2}


def _rel_l2(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).norm() / b.norm().clamp_min(1e-30))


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
        flips = {
            "none": b,
            "cols reversed": b.flip(-1),
            "rows reversed": b.flip(-2),
            "both reversed": b.flip(-1, -2),
            "transposed": b.transpose(-1, -2),
        }
        diffs = {k: _rel_l2(a, v) for k, v in flips.items()}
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
        C.free_memory(device)
    return results


# --------------------------------------------------------------------------------------------------------------
# Main
# --------------------------------------------------------------------------------------------------------------


def _csv(kind):
    def parse(s):
        try:
            return [kind(x) for x in s.split(",") if x.strip()]
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from exc

    return parse


def _wrap(text: str) -> str:
    return "\n\n".join(textwrap.fill(par, 100) for par in text.split("\n\n"))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=_wrap(
            "Defaults depend on --device. cuda: sizes 128,256,512,1536, batches 1,8,32, 10 repeats after 3 warm-ups. "
            "cpu: size 128, batch 1, 5 repeats after 1 warm-up — the issue's CPU row; with both methods and "
            "DiffDRR (~2-3 s per call on 2 cores) a CPU run takes a few minutes. Larger CPU runs are possible "
            "(--sizes 256 --batches 1,4) but DiffDRR rows grow to minutes and gigabytes each; DiffDRR rows whose "
            "estimated memory exceeds the machine's available memory are skipped on CPU.\n\n"
            "Workload: --ct PATH (NIfTI), else DiffDRR's bundled chest CT when diffdrr is importable and ships it, "
            "else a synthetic 512x512x133 phantom with 0.703x0.703x2.5 mm voxels. Geometry: AP view, source "
            "--sdr mm anterior of the volume centre, detector --sdd mm from the source, spanning --fov mm at every "
            "size (pixel = fov/size: 2.0 mm at 256²)."
        ),
    )
    p.add_argument("--device", default=None, help="cpu or cuda (default: cuda when available)")
    p.add_argument("--methods", type=_csv(str), default=list(METHODS), help="comma list of siddon,trilinear")
    p.add_argument(
        "--sizes",
        type=_csv(int),
        default=None,
        help="detector sizes in pixels (square), comma list (default: cuda 128,256,512,1536; cpu 128)",
    )
    p.add_argument(
        "--batches",
        type=_csv(int),
        default=None,
        help="batch sizes (poses per call), comma list (default: cuda 1,8,32; cpu 1)",
    )
    p.add_argument("--modes", type=_csv(str), default=list(MODES), help="forward,forward+backward")
    p.add_argument(
        "--renderers",
        type=_csv(str),
        default=list(RENDERERS),
        help="warp_drr (the DRR module), warp_drr.project (project() on explicit rays, check=False), "
        "warp_drr.project+check (project() with its defaults), diffdrr",
    )
    p.add_argument(
        "--dtypes",
        type=_csv(str),
        default=["float32"],
        help="warp_drr volume storage dtypes (float32,float16,bfloat16; accumulation is float32). DiffDRR: float32",
    )
    p.add_argument("--ct", default=None, help="NIfTI CT in HU (loaded with nibabel)")
    p.add_argument(
        "--synthetic", action="store_true", help="use the synthetic phantom even if DiffDRR's CT is there"
    )
    p.add_argument(
        "--volume-shape", type=_csv(int), default=[512, 512, 133], help="synthetic phantom shape X,Y,Z"
    )
    p.add_argument(
        "--volume-spacing",
        type=_csv(float),
        default=[0.703125, 0.703125, 2.5],
        help="synthetic phantom voxel spacing in mm",
    )
    p.add_argument("--sdd", type=float, default=1020.0, help="source-to-detector distance, mm")
    p.add_argument(
        "--sdr", type=float, default=510.0, help="source to volume centre, mm (volume lies between)"
    )
    p.add_argument("--fov", type=float, default=512.0, help="detector side length, mm (same at every size)")
    p.add_argument("--samples-per-voxel", type=float, default=2.0, help="warp_drr trilinear sampling density")
    p.add_argument(
        "--diffdrr-n-points", type=int, default=500, help="DiffDRR trilinear samples per ray (its default)"
    )
    p.add_argument(
        "--repeats",
        type=int,
        default=None,
        help="timed repeats per configuration (default: cuda 10, cpu 5; >= 5 for a meaningful spread)",
    )
    p.add_argument(
        "--warmup",
        type=int,
        default=None,
        help="untimed calls before timing (default: cuda 3, cpu 1; >= 1 keeps Warp's compile out)",
    )
    p.add_argument(
        "--floor",
        choices=("auto", "on", "off"),
        default="auto",
        help="measure copy bandwidth and print the floor fraction (auto: on for cuda only)",
    )
    p.add_argument(
        "--pipeline-calls",
        type=int,
        default=20,
        help="GPU: also time this many back-to-back warp_drr forward calls with one sync, for rows "
        "under 5 ms (0: off)",
    )
    p.add_argument(
        "--threads", type=int, default=None, help="torch intra-op threads (default: torch's choice)"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--jitter-deg", type=float, default=20.0,
        help="batch elements 1..: rotation about the volume centre, each rotation-vector component within "
        "±this, degrees (0: one pose repeated)",
    )
    p.add_argument("--jitter-mm", type=float, default=10.0, help="batch elements 1..: shift within ±this, mm")
    p.add_argument(
        "--tiles", type=_csv(int), default=[None],
        help="CUDA pixel tiles to time the DRR module under, comma list (0: rows; 8, 16: square tiles; default: "
        "warp_drr's setting)",
    )
    p.add_argument(
        "--pose-backward", type=_csv(str), default=[None],
        help="pose backwards to time forward + backward under, comma list of auto (the Jacobian stored by the "
        "forward where it applies), traverse (a second traversal); default: warp_drr's setting",
    )
    p.add_argument(
        "--sanity-size",
        type=int,
        default=None,
        help="detector size of the sanity check (default: smallest size, at most 256)",
    )
    p.add_argument("--no-sanity", action="store_true", help="skip the warp_drr vs DiffDRR image comparison")
    p.add_argument("--json", default=None, help="output JSON (default: runs/drr_speed_<device>.json)")
    p.add_argument(
        "--fail-on-error", action="store_true", help="raise on a non-OOM failure instead of recording it"
    )
    return p


def _finish_args(args):
    device = C.resolve_device(args.device)
    d = DEFAULTS[device.type]
    args.sizes = args.sizes or _csv(int)(d["sizes"])
    args.batches = args.batches or _csv(int)(d["batches"])
    args.repeats = d["repeats"] if args.repeats is None else args.repeats
    args.warmup = d["warmup"] if args.warmup is None else args.warmup
    for name, allowed in (
        ("methods", METHODS),
        ("modes", MODES),
        ("renderers", RENDERERS),
        ("dtypes", ("float32", "float16", "bfloat16")),
        ("pose_backward", (None, "auto", "traverse")),
        ("tiles", (None, 0, 8, 16)),
    ):
        bad = [v for v in getattr(args, name) if v not in allowed]
        if bad:
            raise SystemExit(f"--{name.replace('_', '-')}: unknown {bad}; choose from {[a for a in allowed if a is not None]}")
    if args.repeats < 1 or args.warmup < 0:
        raise SystemExit("--repeats must be >= 1 and --warmup >= 0")
    if len(args.volume_shape) != 3 or len(args.volume_spacing) != 3:
        raise SystemExit("--volume-shape and --volume-spacing take three values")
    return device


def main(argv=None) -> dict:
    args = build_parser().parse_args(argv)
    device = _finish_args(args)
    if args.threads:
        torch.set_num_threads(args.threads)
    out_path = Path(args.json) if args.json else C.REPO_ROOT / "runs" / f"drr_speed_{device.type}.json"
    t_start = time.perf_counter()

    have_warp, warp_ver = warp_status()
    have_dd, dd_ver = diffdrr_status()
    use_warp = "warp_drr" in args.renderers and have_warp
    use_project = "warp_drr.project" in args.renderers and have_warp
    use_project_check = "warp_drr.project+check" in args.renderers and have_warp
    use_dd = "diffdrr" in args.renderers and have_dd
    wl = load_workload(args)
    shape = tuple(wl.density.shape)

    machine = C.machine_info()
    gpu = C.gpu_info(device)
    versions = C.package_versions(["torch", "warp-lang", "numpy", "nibabel", "torchio", "diffdrr"])
    versions["warp_drr"] = warp_ver if have_warp else None
    versions["diffdrr_module"] = dd_ver if have_dd else None
    git = C.git_info()
    print(f"drr_speed: device {device}" + (f" ({gpu['name']})" if gpu else ""))
    print(
        f"  machine: {machine['cpu_model']}, {machine['usable_cores']} usable cores, torch threads "
        f"{torch.get_num_threads()}"
    )
    print(
        f"  versions: torch {versions['torch']}, warp {versions['warp-lang']}, warp_drr {versions['warp_drr']}, "
        f"diffdrr {versions['diffdrr_module']}; commit {git['commit'] or '(none)'}"
        + (" (dirty)" if git["dirty"] else "")
    )
    print(
        f"  workload: {wl.source}, shape {shape}, spacing {tuple(round(s, 4) for s in wl.spacing)} mm; AP view, "
        f"sdd {args.sdd:g} mm, source {args.sdr:g} mm from the volume centre, detector {args.fov:g} mm wide"
    )
    if "warp_drr" in args.renderers and not have_warp:
        print(f"  warp_drr rows skipped: warp_drr is not importable ({warp_ver})")
    if "diffdrr" in args.renderers and not have_dd:
        print(
            f"  DiffDRR rows skipped: diffdrr is not importable ({dd_ver}); install it with pip install -e .[bench]"
        )
    elif use_dd and not str(dd_ver).startswith("0.6.1"):
        print(f"  warning: DiffDRR {dd_ver} is not the 0.6.1 this benchmark was written against")
    if args.repeats < 5:
        print(f"  note: {args.repeats} repeats (< 5): the spread is not meaningful")

    bandwidth = None
    if args.floor == "on" or (args.floor == "auto" and device.type == "cuda"):
        bandwidth = C.measure_copy_bandwidth(device, nbytes=(1 << 30) if device.type == "cuda" else (1 << 28))
        print(
            f"  copy bandwidth: {bandwidth['gbps']:.0f} GB/s (read + write, {C.fmt_bytes(bandwidth['bytes_per_copy'])}"
            " buffers); floor of a batch of B DRRs = B x volume bytes / bandwidth"
        )

    sanity = []
    if use_warp and use_dd and not args.no_sanity:
        sanity = sanity_check(wl, args, device, args.methods)
        for s in sanity:
            if s["status"] != "ok":
                print(f"  sanity {s['method']}: {s['status']}: {s.get('message')}")
                continue
            verdict = "OK" if s["passed"] else "MISMATCH"
            line = (
                f"  sanity {s['method']} {s['size']}² x{s['batch']} poses: warp_drr vs DiffDRR relative L2 "
                f"difference {s['rel_l2']:.2e}, max |diff|/max {s['max_abs_rel']:.2e} "
                f"(tolerance {s['tolerance']:g}) {verdict}"
            )
            if s["best_alignment"] != "none":
                line += f"; best match with DiffDRR's image {s['best_alignment']} ({s['alignment_rel_l2'][s['best_alignment']]:.2e})"
            print(line)

    rows: list[dict] = []
    renderers = []
    if use_warp:
        renderers += [("warp_drr", dt) for dt in args.dtypes]
    if use_project:
        renderers += [("warp_drr.project", dt) for dt in args.dtypes]
    if use_project_check:
        renderers += [("warp_drr.project+check", dt) for dt in args.dtypes]
    if use_dd:
        renderers.append(("diffdrr", "float32"))
    mem_avail = C.mem_available_bytes()
    for method in args.methods:
        for size in args.sizes:
            spacing = args.fov / size
            for name, dtype_name in renderers:
                dtype = getattr(torch, dtype_name)
                vol_bytes = wl.density.numel() * torch.empty((), dtype=dtype).element_size()
                read_ms = None
                if bandwidth and bandwidth.get("gbps"):
                    read_ms = vol_bytes / (bandwidth["gbps"] * 1e9) * 1e3
                base = {
                    "renderer": name,
                    "method": method,
                    "size": size,
                    "dtype": dtype_name,
                    "pixel_spacing_mm": spacing,
                    "volume_bytes": vol_bytes,
                    "samples_per_voxel": args.samples_per_voxel
                    if name.startswith("warp_drr") and method == "trilinear"
                    else None,
                    "n_points": args.diffdrr_n_points
                    if name == "diffdrr" and method == "trilinear"
                    else None,
                }
                renderer = None
                build_error = None
                try:
                    if name.startswith("warp_drr"):
                        extra = {} if name == "warp_drr" else {"project_check": name.endswith("+check")}
                        renderer = (WarpRenderer if name == "warp_drr" else ProjectRenderer)(
                            wl,
                            device,
                            size,
                            spacing,
                            args.sdd,
                            method,
                            dtype,
                            args.samples_per_voxel,
                            check=False,
                            **extra,
                        )
                    else:
                        renderer = DiffDRRRenderer(
                            wl, device, size, spacing, args.sdd, method, args.diffdrr_n_points
                        )
                except Exception as exc:
                    if args.fail_on_error and not C.is_oom(exc):
                        raise
                    build_error = ("OOM" if C.is_oom(exc) else "error", f"{type(exc).__name__}: {exc}"[:500])
                for batch in args.batches:
                    E = diffdrr_poses(batch, args.sdr, args.seed, args.jitter_deg, args.jitter_mm)
                    for mode in args.modes:
                        b = dict(base, batch=batch, rays=batch * size * size)
                        if build_error:
                            row = new_row(b, mode, build_error[0], build_error[1])
                        elif (
                            name == "diffdrr"
                            and device.type == "cpu"
                            and mem_avail
                            and (est := diffdrr_cpu_estimate(batch, size, shape, mode)) > 0.8 * mem_avail
                        ):
                            row = new_row(
                                b,
                                mode,
                                "skipped",
                                f"estimated {C.fmt_bytes(est)} > 80% of available memory "
                                f"({C.fmt_bytes(mem_avail)})",
                            )
                            rows.append(row)
                            _print_progress(row)
                        else:
                            for variant in _variants(name, mode, args, device):
                                with _settings(variant):
                                    row = run_config(renderer, E, mode, args, device, dict(b, **variant), read_ms)
                                rows.append(row)
                                _print_progress(row)
                            continue
                        rows.append(row)
                        _print_progress(row)
                del renderer
                C.free_memory(device)

    comparisons = _pair(rows)
    table = _table(comparisons, device, floor=bandwidth is not None)
    print()
    print(table)
    result = {
        "schema": SCHEMA,
        "created": C.utc_now(),
        "command": "python benchmarks/drr_speed.py " + " ".join(sys.argv[1:] if argv is None else argv),
        "wall_s": time.perf_counter() - t_start,
        "device": device.type,
        "machine": machine,
        "gpu": gpu,
        "versions": versions,
        "git": git,
        "config": {k: v for k, v in vars(args).items()},
        "workload": {
            "source": wl.source,
            "path": wl.path,
            "shape": list(shape),
            "spacing_mm": list(wl.spacing),
            "affine_centred": wl.affine.tolist(),
            "density": f"max(HU + 1000, 0) / 1000 * {MU_WATER} (mm^-1), float32, the same values for both renderers",
            "geometry": {
                "view": "AP",
                "sdd_mm": args.sdd,
                "source_to_centre_mm": args.sdr,
                "fov_mm": args.fov,
                "diffdrr": "DRR(subject, sdd, height=size, delx=fov/size, x0=y0=0, reverse_x_axis=True), AP reorient, "
                "pose E = [R | t], pose 0: R = I, t = (0, sdr, 0)",
                "warp_drr": "Detector(size, size, sdd, fov/size, fov/size), pose T_world_from_cam = E @ REORIENT_AP @ "
                "diag(-1, -1, 1, 1)",
                "jitter": {"deg": args.jitter_deg, "mm": args.jitter_mm, "seed": args.seed},
            },
        },
        "bandwidth": bandwidth,
        "diffdrr": {"available": have_dd, "detail": dd_ver},
        "warp_drr": {"available": have_warp, "detail": warp_ver},
        "sanity": sanity,
        "rows": rows,
        "comparisons": comparisons,
        "table": table,
    }
    path = C.write_json(out_path, result)
    print(f"\nwrote {path}  ({time.perf_counter() - t_start:.0f} s)")
    return result


def _print_progress(row):
    if row["status"] == "ok":
        extra = f", peak {C.fmt_bytes(row.get('peak_bytes'))}"
        if row.get("floor_fraction") is not None:
            extra += f", {100 * row['floor_fraction']:.1f}% of floor"
        print(
            f"  {row['renderer']:8s} {row['method']:9s} {row['size']:5d}² x{row['batch']:<3d} {row['mode']:16s} "
            f"{row['dtype']:7s} median {C.fmt_ms(row['median_ms'])} [{C.fmt_ms(row['min_ms'])} - "
            f"{C.fmt_ms(row['max_ms'])}]{extra}",
            flush=True,
        )
    else:
        print(
            f"  {row['renderer']:8s} {row['method']:9s} {row['size']:5d}² x{row['batch']:<3d} {row['mode']:16s} "
            f"{row['dtype']:7s} {row['status']}: {row.get('message')}",
            flush=True,
        )


def _pair(rows: list[dict]) -> list[dict]:
    """One entry per warp_drr row, module or project() (or per DiffDRR row when warp_drr did not run): both results
    and the ratios; a project() row also carries its time over the module's on the same rays."""
    key = lambda r: (r["method"], r["size"], r["batch"], r["mode"])
    dd = {key(r): r for r in rows if r["renderer"] == "diffdrr"}
    module = {}
    for r in rows:  # the first module row of each key (its default variant) is what project() rows compare to
        if r["renderer"] == "warp_drr":
            module.setdefault(key(r) + (r["dtype"],), r)
    warp = [r for r in rows if r["renderer"].startswith("warp_drr")]
    out = []
    seen = set()
    for w in warp:
        d = dd.get(key(w))
        seen.add(key(w))
        c = _compare(w, d)
        m = module.get(key(w) + (w["dtype"],)) if w["renderer"] != "warp_drr" else None
        ok = m is not None and m["status"] == "ok" and c["warp_median_ms"]
        c["vs_module"] = c["warp_median_ms"] / m["median_ms"] if ok else None
        out.append(c)
    for k, d in dd.items():
        if k not in seen:
            out.append(_compare(None, d))
    return out


def _compare(w, d) -> dict:
    ref = w or d
    c = {k: ref[k] for k in ("method", "size", "batch", "mode")}
    c["renderer"] = w["renderer"] if w else None
    c["vs_module"] = None
    c["dtype"] = w["dtype"] if w else None
    for tag, r in (("warp", w), ("diffdrr", d)):
        c[f"{tag}_status"] = r["status"] if r else "not run"
        ok = r is not None and r["status"] == "ok"
        for f in ("median_ms", "min_ms", "max_ms", "peak_bytes"):
            c[f"{tag}_{f}"] = r.get(f) if ok else None
    c["warp_floor_fraction"] = w.get("floor_fraction") if w and w["status"] == "ok" else None
    c["warp_floor_once_fraction"] = w.get("floor_once_fraction") if w and w["status"] == "ok" else None
    c["warp_pipelined_ms"] = w.get("pipelined_ms") if w and w["status"] == "ok" else None
    c["warp_host_ms"] = w.get("host_ms") if w and w["status"] == "ok" else None
    c["tile"] = w.get("tile") if w else None
    c["pose_backward"] = w.get("pose_backward") if w else None
    both = c["warp_median_ms"] and c["diffdrr_median_ms"]
    c["speedup"] = c["diffdrr_median_ms"] / c["warp_median_ms"] if both else None
    pw, pd = c["warp_peak_bytes"], c["diffdrr_peak_bytes"]
    c["memory_ratio"] = pd / pw if (pw and pd) else None
    return c


def _table(comparisons: list[dict], device, floor: bool) -> str:
    gpu = device.type == "cuda"
    headers = ["method", "entry", "size", "batch", "mode", "dtype", "warp_drr median [min-max]", "peak", "/DRR"]
    if floor:
        headers += ["floor", "floor(1 read)"]
    if gpu:
        headers += ["pipelined", "host"]
    headers += ["DiffDRR median [min-max]", "peak", "DiffDRR/warp time", "mem"]

    def cell(c, tag):
        st = c[f"{tag}_status"]
        if st != "ok":
            return st
        return f"{C.fmt_ms(c[f'{tag}_median_ms'])} [{C.fmt_ms(c[f'{tag}_min_ms'])}-{C.fmt_ms(c[f'{tag}_max_ms'])}]"

    body = []
    for c in comparisons:
        entry = {"warp_drr": "DRR", "warp_drr.project": "project()", "warp_drr.project+check": "project(check)",
                 None: "-"}[c["renderer"]]
        if c.get("tile") is not None:
            entry += f" tile{c['tile']}" if c["tile"] else " rows"
        if c.get("pose_backward") is not None:
            entry += " jac" if c["pose_backward"] == "auto" else " retrace"
        r = [
            c["method"],
            entry,
            f"{c['size']}²",
            str(c["batch"]),
            "fwd" if c["mode"] == "forward" else "fwd+bwd",
            c["dtype"] or "-",
            cell(c, "warp"),
            C.fmt_bytes(c["warp_peak_bytes"]),
            f"{c['vs_module']:.2f}x" if c["vs_module"] else "-",
        ]
        if floor:
            pct = lambda f: f"{100 * f:.1f}%" if f is not None else "-"
            r += [pct(c["warp_floor_fraction"]), pct(c["warp_floor_once_fraction"])]
        if gpu:
            r += [C.fmt_ms(c["warp_pipelined_ms"]), C.fmt_ms(c["warp_host_ms"])]
        r += [
            cell(c, "diffdrr"),
            C.fmt_bytes(c["diffdrr_peak_bytes"]),
            f"{c['speedup']:.1f}x" if c["speedup"] else "-",
            f"{c['memory_ratio']:.1f}x" if c["memory_ratio"] else "-",
        ]
        body.append(r)
    return C.format_table(headers, body, align="llrrll" + "r" * (len(headers) - 6))


if __name__ == "__main__":
    main()
