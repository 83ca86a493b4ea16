"""warp_drr against DiffDRR 0.6.1, side by side: time, peak memory and the bandwidth floor per configuration.

For every (method, detector size, batch) it times, on one device:
  * warp_drr forward under ``torch.no_grad`` and forward + backward to the pose (loss = image mean, gradient
    w.r.t. a ``(B, 4, 4)`` pose tensor with ``requires_grad``);
  * the same for DiffDRR 0.6.1 when it is importable, with the same rays, the same volume values and the same
    poses, and the ratio DiffDRR / warp_drr per row;
  * on CUDA, ASTRA Toolbox's cone-beam forward projector (FP3D_CUDA, cone_vec geometry) on the same rays where
    astra-toolbox is installed with CUDA: a forward-only peer of warp_drr's Siddon (its own interpolating
    projector), with the ratio ASTRA / warp_drr.
Before timing it renders one configuration with both and prints their relative difference, so the two provably
render the same geometry (ASTRA: correlation and the fitted scale). See benchmarks/README.md for the methodology
and the JSON fields.

Examples:
    python benchmarks/drr_speed.py --device cpu                 # CPU defaults: 128², batch 1 (a few minutes)
    python benchmarks/drr_speed.py --device cuda --json runs/drr_speed_cuda.json
    python benchmarks/drr_speed.py --device cuda --methods siddon --sizes 256 --batches 8
    python benchmarks/drr_speed.py --device cuda --renderers warp_drr,astra --methods siddon
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import textwrap
import time
import traceback
from pathlib import Path

HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))
if str(HERE.parent) not in sys.path:  # a fresh clone runs without `pip install -e .`
    sys.path.append(str(HERE.parent))

import _measure as measure
import _record as run_record
import torch
from _renderers import (
    MU_WATER,
    AstraRenderer,
    DiffDRRRenderer,
    ProjectRenderer,
    WarpRenderer,
    astra_sanity_check,
    astra_status,
    diffdrr_poses,
    diffdrr_status,
    load_workload,
    render_calls,
    sanity_check,
    warp_status,
)

SCHEMA = "drr_speed/1"
METHODS = ("siddon", "trilinear")
MODES = ("forward", "forward+backward")
RENDERERS = ("warp_drr", "warp_drr.project", "warp_drr.project+check", "diffdrr", "astra")
# Without --renderers: these, and astra where `import astra` works, astra.use_cuda() is true and the device is CUDA.
DEFAULT_RENDERERS = ("warp_drr", "warp_drr.project", "warp_drr.project+check", "diffdrr")
ASTRA_METHOD = "siddon"  # ASTRA's row is its forward projector beside warp_drr's Siddon
ASTRA_ONLY_SIDDON = "ASTRA's forward projector is compared with warp_drr's Siddon only (--methods siddon)"
ASTRA_NO_BACKWARD = "ASTRA's FP3D_CUDA is a forward projector: no gradient to the pose"

# Defaults per device. The CPU row the issue targets is 128², batch 1; DiffDRR takes ~2-3 s per call there on two
# cores, so the CPU defaults stop at that one configuration (a few minutes with both methods and both renderers).
DEFAULTS = {
    "cuda": {"sizes": "128,256,512,1536", "batches": "1,8,32", "repeats": 10, "warmup": 3},
    "cpu": {"sizes": "128", "batches": "1", "repeats": 5, "warmup": 1},
}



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


def _settings(variant: dict):
    """warp_drr's launch settings for one row (``warp_drr.settings.override``), restored afterwards."""
    import warp_drr

    knobs = {"cuda_pixel_tile": variant.get("tile"), "pose_backward": variant.get("pose_backward")}
    return warp_drr.settings.override(**{k: v for k, v in knobs.items() if v is not None})


def run_config(renderer, E, mode, args, device, base: dict, read_ms: float | None) -> dict:
    """Time one (renderer, method, size, batch, mode). ``read_ms``: time to stream the volume once at the measured
    copy bandwidth (GPU) — the floor of one DRR; a batch of B DRRs has the floor B × read_ms."""
    row = new_row(base, mode)
    try:
        pose = renderer.pose(E)
        fn = render_calls(renderer, pose)[mode]
        first = measure.run_warmup(fn, device, args.warmup)
        stats = measure.time_repeats(fn, device, args.repeats)
        stats["warmup"] = args.warmup
        stats["first_call_ms"] = first
        row.update(stats)
        if device.type == "cuda" and renderer.name.startswith("warp_drr"):
            row["host_ms"] = measure.time_host(fn, device, args.repeats)["median_ms"]
        with measure.PeakMemory(device) as pm:
            out = fn()
            measure.sync(device)
            del out
        row.update(pm.as_dict())
        if renderer.name == "astra" and device.type == "cuda":
            row["peak_exact"] = False  # ASTRA's texture copy of the volume is allocated outside torch's allocator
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
            p = measure.time_pipelined(fn, device, calls=args.pipeline_calls, repeats=min(args.repeats, 5))
            row["pipelined_ms"] = p["median_ms"]
            row["pipelined_calls"] = args.pipeline_calls
        del fn, pose
    except Exception as exc:
        if measure.is_oom(exc):
            row.update(status="OOM", message=str(exc).splitlines()[0][:300])
        else:
            if args.fail_on_error:
                raise
            row.update(status="error", message=f"{type(exc).__name__}: {exc}"[:500])
            traceback.print_exc(limit=3)
    measure.free_memory(device)
    return row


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
    p.add_argument(
        "--methods",
        type=_csv(str),
        default=list(METHODS),
        help=f"comma list of {','.join(METHODS)} (default: both)",
    )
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
    p.add_argument(
        "--modes",
        type=_csv(str),
        default=list(MODES),
        help=f"comma list of {','.join(MODES)} (default: both)",
    )
    p.add_argument(
        "--renderers",
        type=_csv(str),
        default=None,
        help="comma list of warp_drr (the DRR module), warp_drr.project (project() on explicit rays, "
        "check=False), warp_drr.project+check (project() with check=True), diffdrr, astra (ASTRA Toolbox's "
        "FP3D_CUDA forward projector, --device cuda, Siddon rows, forward only) (default: the first four, and "
        "astra where astra-toolbox imports with CUDA on a CUDA device)",
    )
    p.add_argument(
        "--dtypes",
        type=_csv(str),
        default=["float32"],
        help="warp_drr volume storage dtypes (float32,float16,bfloat16; accumulation is float32; default: "
        "float32). DiffDRR: float32",
    )
    p.add_argument("--ct", default=None, help="NIfTI CT in HU (loaded with nibabel)")
    p.add_argument(
        "--synthetic", action="store_true", help="use the synthetic phantom even if DiffDRR's CT is there"
    )
    p.add_argument(
        "--volume-shape",
        type=_csv(int),
        default=[512, 512, 133],
        help="synthetic phantom shape X,Y,Z (default: 512,512,133)",
    )
    p.add_argument(
        "--volume-spacing",
        type=_csv(float),
        default=[0.703125, 0.703125, 2.5],
        help="synthetic phantom voxel spacing in mm (default: 0.703125,0.703125,2.5)",
    )
    p.add_argument(
        "--sdd", type=float, default=1020.0, help="source-to-detector distance, mm (default: 1020)"
    )
    p.add_argument(
        "--sdr",
        type=float,
        default=510.0,
        help="source to volume centre, mm (volume lies between; default: 510)",
    )
    p.add_argument(
        "--fov", type=float, default=512.0, help="detector side length, mm (same at every size; default: 512)"
    )
    p.add_argument(
        "--samples-per-voxel",
        type=float,
        default=2.0,
        help="warp_drr trilinear sampling density (default: 2)",
    )
    p.add_argument(
        "--diffdrr-n-points",
        type=int,
        default=500,
        help="DiffDRR trilinear samples per ray (default: 500, its own)",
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
        help="measure copy bandwidth and print the floor fraction (default auto: on for cuda only)",
    )
    p.add_argument(
        "--pipeline-calls",
        type=int,
        default=20,
        help="GPU: also time this many back-to-back warp_drr forward calls with one sync, for rows "
        "under 5 ms (0: off; default: 20)",
    )
    p.add_argument(
        "--threads", type=int, default=None, help="torch intra-op threads (default: torch's choice)"
    )
    p.add_argument(
        "--seed", type=int, default=0, help="seed of the synthetic phantom and the poses (default: 0)"
    )
    p.add_argument(
        "--jitter-deg", type=float, default=20.0,
        help="batch elements 1..: rotation about the volume centre, each rotation-vector component within "
        "±this, degrees (0: one pose repeated; default: 20)",
    )
    p.add_argument(
        "--jitter-mm",
        type=float,
        default=10.0,
        help="batch elements 1..: shift within ±this, mm (default: 10)",
    )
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
    p.add_argument(
        "--no-sanity", action="store_true", help="skip the warp_drr vs DiffDRR (and vs ASTRA) image comparisons"
    )
    p.add_argument("--json", default=None, help="output JSON (default: runs/drr_speed_<device>.json)")
    p.add_argument(
        "--fail-on-error", action="store_true", help="raise on a non-OOM failure instead of recording it"
    )
    return p


def _finish_args(args):
    device = measure.resolve_device(args.device)
    if args.renderers is None:
        args.renderers = list(DEFAULT_RENDERERS) + (["astra"] if astra_status(device)[0] else [])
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


def _print_context(device, gpu, machine, versions, git, wl, args, status, astra=(False, None)) -> None:
    """What the run measures on what: device, machine, versions, workload, and why rows will be missing."""
    (have_warp, warp_ver), (have_dd, dd_ver) = status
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
        f"  workload: {wl.source}, shape {tuple(wl.density.shape)}, spacing {tuple(round(s, 4) for s in wl.spacing)} "
        f"mm; AP view, sdd {args.sdd:g} mm, source {args.sdr:g} mm from the volume centre, detector {args.fov:g} mm wide"
    )
    if "warp_drr" in args.renderers and not have_warp:
        print(f"  warp_drr rows skipped: warp_drr is not importable ({warp_ver})")
    if "diffdrr" in args.renderers and not have_dd:
        # diffdrr_status imports torchio first: name diffdrr itself when it is the package missing
        installed = importlib.util.find_spec("diffdrr") is not None
        reason = "diffdrr is not installed"
        if installed:
            reason = f"diffdrr is installed but fails to import ({dd_ver})"
        print(f"  DiffDRR rows skipped: {reason}; pip install -e .[bench] brings DiffDRR 0.6.1 and its needs")
    elif "diffdrr" in args.renderers and not str(dd_ver).startswith("0.6.1"):
        print(f"  warning: DiffDRR {dd_ver} is not the 0.6.1 this benchmark was written against")
    have_astra, astra_detail = astra
    if "astra" in args.renderers and not have_astra:
        hint = "; pip install -e .[astra] brings astra-toolbox (its CUDA build)" if "not installed" in astra_detail else ""
        print(f"  ASTRA rows skipped: {astra_detail}{hint}")
    elif "astra" in args.renderers:
        print(
            f"  ASTRA {astra_detail}: FP3D_CUDA forward projector on warp_drr's Siddon rays (its own interpolating "
            "projector), forward rows only"
        )
        if ASTRA_METHOD not in args.methods:
            print(f"  note: {ASTRA_ONLY_SIDDON}: no ASTRA timings in this run")
    if args.repeats < 5:
        print(f"  note: {args.repeats} repeats (< 5): the spread is not meaningful")


def _print_sanity(sanity: list[dict]) -> None:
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


def _renderer_list(args, have_warp: bool, have_dd: bool) -> list[tuple[str, str]]:
    """(renderer, storage dtype) pairs to time, in table order; DiffDRR and ASTRA store float32 only. ASTRA is
    listed whenever asked for: where it cannot run its rows are recorded as skipped, with the reason."""
    out = []
    for name in ("warp_drr", "warp_drr.project", "warp_drr.project+check"):
        if name in args.renderers and have_warp:
            out += [(name, dt) for dt in args.dtypes]
    if "diffdrr" in args.renderers and have_dd:
        out.append(("diffdrr", "float32"))
    if "astra" in args.renderers:
        out.append(("astra", "float32"))
    return out


def _make_renderer(name, wl, device, size, spacing, method, dtype, args):
    if name == "astra":
        return AstraRenderer(wl, device, size, spacing, args.sdd, method)
    if name.startswith("warp_drr"):
        extra = {} if name == "warp_drr" else {"project_check": name.endswith("+check")}
        cls = WarpRenderer if name == "warp_drr" else ProjectRenderer
        return cls(wl, device, size, spacing, args.sdd, method, dtype, args.samples_per_voxel, check=False, **extra)
    return DiffDRRRenderer(wl, device, size, spacing, args.sdd, method, args.diffdrr_n_points)


def _astra_skip(method: str, mode: str, unavailable: str | None) -> tuple[str, str] | None:
    """(status, reason) of an ASTRA row that is not timed, else None."""
    if unavailable:
        return "skipped", unavailable
    if method != ASTRA_METHOD:
        return "skipped", ASTRA_ONLY_SIDDON
    if mode != "forward":
        return "not supported", ASTRA_NO_BACKWARD
    return None


def _grid_rows(args, wl, device, renderers, bandwidth, astra_unavailable: str | None = None) -> list[dict]:
    """Every (method, size, renderer, batch, mode) row, a renderer built once per (method, size, dtype); build
    failures, OOM and DiffDRR rows that would not fit the CPU's memory recorded as rows, not raised. ASTRA rows it
    cannot time (``astra_unavailable``: why ASTRA cannot run; trilinear; forward + backward) are recorded with
    their reason."""
    rows: list[dict] = []
    shape = tuple(wl.density.shape)
    mem_avail = measure.mem_available_bytes()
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
                timed = name != "astra" or any(_astra_skip(method, m, astra_unavailable) is None for m in args.modes)
                try:
                    if timed:
                        renderer = _make_renderer(name, wl, device, size, spacing, method, dtype, args)
                except Exception as exc:
                    if args.fail_on_error and not measure.is_oom(exc):
                        raise
                    build_error = ("OOM" if measure.is_oom(exc) else "error", f"{type(exc).__name__}: {exc}"[:500])
                for batch in args.batches:
                    E = diffdrr_poses(batch, args.sdr, args.seed, args.jitter_deg, args.jitter_mm)
                    for mode in args.modes:
                        b = dict(base, batch=batch, rays=batch * size * size)
                        skip = _astra_skip(method, mode, astra_unavailable) if name == "astra" else None
                        if skip:
                            row = new_row(b, mode, *skip)
                        elif build_error:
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
                                f"estimated {run_record.fmt_bytes(est)} > 80% of available memory "
                                f"({run_record.fmt_bytes(mem_avail)})",
                            )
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
                measure.free_memory(device)
    return rows


def _workload_record(wl, args) -> dict:
    return {
        "source": wl.source,
        "path": wl.path,
        "shape": list(wl.density.shape),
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
            "astra": "cone_vec rows (source, detector centre, column and row steps) of warp_drr's rays "
            "(DRR.rays of the warp_drr pose) in ASTRA's volume frame in mm: the (X, Y, Z) volume linked as ASTRA's "
            "(slices, rows, cols) array, create_vol_geom(Y, Z, X, -Z*s2/2, Z*s2/2, -Y*s1/2, Y*s1/2, -X*s0/2, X*s0/2)",
        },
    }


def main(argv=None) -> dict:
    args = build_parser().parse_args(argv)
    device = _finish_args(args)
    if args.threads:
        torch.set_num_threads(args.threads)
    out_path = Path(args.json) if args.json else run_record.REPO_ROOT / "runs" / f"drr_speed_{device.type}.json"
    t_start = time.perf_counter()

    (have_warp, warp_ver), (have_dd, dd_ver) = status = (warp_status(), diffdrr_status())
    have_astra, astra_detail = astra = astra_status(device)
    wl = load_workload(args)
    machine = run_record.machine_info()
    gpu = run_record.gpu_info(device)
    versions = run_record.package_versions(["torch", "warp-lang", "numpy", "nibabel", "torchio", "diffdrr"])
    versions["warp_drr"] = warp_ver if have_warp else None
    versions["diffdrr_module"] = dd_ver if have_dd else None
    versions["astra"] = astra_detail if have_astra else None
    git = run_record.git_info()
    _print_context(device, gpu, machine, versions, git, wl, args, status, astra)

    bandwidth = None
    if args.floor == "on" or (args.floor == "auto" and device.type == "cuda"):
        bandwidth = measure.measure_copy_bandwidth(device, nbytes=(1 << 30) if device.type == "cuda" else (1 << 28))
        print(
            f"  copy bandwidth: {bandwidth['gbps']:.0f} GB/s (read + write, {run_record.fmt_bytes(bandwidth['bytes_per_copy'])}"
            " buffers); floor of a batch of B DRRs = B x volume bytes / bandwidth"
        )
    sanity = []
    if "warp_drr" in args.renderers and have_warp and "diffdrr" in args.renderers and have_dd and not args.no_sanity:
        sanity = sanity_check(wl, args, device, args.methods)
        _print_sanity(sanity)
    astra_sanity = None
    if "astra" in args.renderers and have_astra and have_warp and ASTRA_METHOD in args.methods and not args.no_sanity:
        astra_sanity = astra_sanity_check(wl, args, device)
        print(_astra_sanity_line(astra_sanity))

    renderers = _renderer_list(args, have_warp, have_dd)
    rows = _grid_rows(args, wl, device, renderers, bandwidth, None if have_astra else astra_detail)
    comparisons = _pair(rows)
    table = _table(comparisons, device, floor=bandwidth is not None, astra="astra" in args.renderers,
                   astra_sanity=astra_sanity)
    print()
    print(table)
    result = {
        "schema": SCHEMA,
        "created": run_record.utc_now(),
        "command": "python benchmarks/drr_speed.py " + " ".join(sys.argv[1:] if argv is None else argv),
        "wall_s": time.perf_counter() - t_start,
        "device": device.type,
        "machine": machine,
        "gpu": gpu,
        "versions": versions,
        "git": git,
        "config": {k: v for k, v in vars(args).items()},
        "workload": _workload_record(wl, args),
        "bandwidth": bandwidth,
        "diffdrr": {"available": have_dd, "detail": dd_ver},
        "warp_drr": {"available": have_warp, "detail": warp_ver},
        "astra": {"available": have_astra, "detail": astra_detail, "requested": "astra" in args.renderers},
        "sanity": sanity,
        "astra_sanity": astra_sanity,
        "rows": rows,
        "comparisons": comparisons,
        "table": table,
    }
    path = run_record.write_json(out_path, result)
    print(f"\nwrote {path}  ({time.perf_counter() - t_start:.0f} s)")
    return result


def _print_progress(row):
    if row["status"] == "ok":
        extra = f", peak {run_record.fmt_bytes(row.get('peak_bytes'))}"
        if row.get("floor_fraction") is not None:
            extra += f", {100 * row['floor_fraction']:.1f}% of floor"
        print(
            f"  {row['renderer']:8s} {row['method']:9s} {row['size']:5d}² x{row['batch']:<3d} {row['mode']:16s} "
            f"{row['dtype']:7s} median {run_record.fmt_ms(row['median_ms'])} [{run_record.fmt_ms(row['min_ms'])} - "
            f"{run_record.fmt_ms(row['max_ms'])}]{extra}",
            flush=True,
        )
    else:
        print(
            f"  {row['renderer']:8s} {row['method']:9s} {row['size']:5d}² x{row['batch']:<3d} {row['mode']:16s} "
            f"{row['dtype']:7s} {row['status']}: {row.get('message')}",
            flush=True,
        )


def _pair(rows: list[dict]) -> list[dict]:
    """One entry per warp_drr row, module or project() (or per DiffDRR or ASTRA row when warp_drr did not run): the
    results and the ratios; a project() row also carries its time over the module's on the same rays."""
    key = lambda r: (r["method"], r["size"], r["batch"], r["mode"])
    dd = {key(r): r for r in rows if r["renderer"] == "diffdrr"}
    ast = {key(r): r for r in rows if r["renderer"] == "astra"}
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
        c = _compare(w, d, ast.get(key(w)))
        m = module.get(key(w) + (w["dtype"],)) if w["renderer"] != "warp_drr" else None
        ok = m is not None and m["status"] == "ok" and c["warp_median_ms"]
        c["vs_module"] = c["warp_median_ms"] / m["median_ms"] if ok else None
        out.append(c)
    for k, d in dd.items():
        if k not in seen:
            out.append(_compare(None, d, ast.get(k)))
            seen.add(k)
    for k, a in ast.items():
        if k not in seen:
            out.append(_compare(None, None, a))
    return out


def _compare(w, d, a=None) -> dict:
    ref = w or d or a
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
    # ASTRA beside the warp_drr row: its forward projector on the same rays (Siddon rows; fwd+bwd "not supported")
    c["astra_status"] = a["status"] if a else "not run"
    c["astra_message"] = a.get("message") if a else None
    ok = a is not None and a["status"] == "ok"
    for f in ("median_ms", "min_ms", "max_ms", "peak_bytes"):
        c[f"astra_{f}"] = a.get(f) if ok else None
    c["astra_ratio"] = c["astra_median_ms"] / c["warp_median_ms"] if (c["astra_median_ms"] and c["warp_median_ms"]) else None
    return c


def _astra_sanity_line(s: dict) -> str:
    if s["status"] != "ok":
        return f"  sanity astra: {s['status']}: {s.get('message')}"
    verdict = "OK" if s["passed"] else "MISMATCH"
    line = (
        f"  sanity astra {s['size']}² x{s['batch']} poses: ASTRA FP3D_CUDA vs warp_drr Siddon correlation "
        f"{s['correlation']:.6f} (worst view {s['min_view_correlation']:.6f}), fitted scale {s['scale']:.4f}, relative "
        f"L2 {s['rel_l2']:.2e} ({s['rel_l2_scaled']:.2e} after the scale) (needs correlation >= "
        f"{s['min_correlation']:g}, |scale - 1| <= {s['max_scale_error']:g}) {verdict}"
    )
    if s["best_alignment"] != "none":
        line += f"; best match with ASTRA's image {s['best_alignment']} ({s['alignment_correlation'][s['best_alignment']]:.6f})"
    return line


def _table(comparisons: list[dict], device, floor: bool, astra: bool = False, astra_sanity: dict | None = None) -> str:
    """The printed table; ``astra``: with ASTRA's columns (and, given ``astra_sanity``, its image agreement
    under the table)."""
    gpu = device.type == "cuda"
    headers = ["method", "entry", "size", "batch", "mode", "dtype", "warp_drr median [min-max]", "peak", "/DRR"]
    if floor:
        headers += ["floor", "floor(1 read)"]
    if gpu:
        headers += ["pipelined", "host"]
    headers += ["DiffDRR median [min-max]", "peak", "DiffDRR/warp time", "mem"]
    if astra:
        headers += ["ASTRA FP3D median [min-max]", "ASTRA/warp time"]

    def cell(c, tag):
        st = c[f"{tag}_status"]
        if st != "ok":
            return st
        return f"{run_record.fmt_ms(c[f'{tag}_median_ms'])} [{run_record.fmt_ms(c[f'{tag}_min_ms'])}-{run_record.fmt_ms(c[f'{tag}_max_ms'])}]"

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
            run_record.fmt_bytes(c["warp_peak_bytes"]),
            f"{c['vs_module']:.2f}x" if c["vs_module"] else "-",
        ]
        if floor:
            pct = lambda f: f"{100 * f:.1f}%" if f is not None else "-"
            r += [pct(c["warp_floor_fraction"]), pct(c["warp_floor_once_fraction"])]
        if gpu:
            r += [run_record.fmt_ms(c["warp_pipelined_ms"]), run_record.fmt_ms(c["warp_host_ms"])]
        r += [
            cell(c, "diffdrr"),
            run_record.fmt_bytes(c["diffdrr_peak_bytes"]),
            f"{c['speedup']:.1f}x" if c["speedup"] else "-",
            f"{c['memory_ratio']:.1f}x" if c["memory_ratio"] else "-",
        ]
        if astra:
            r += [cell(c, "astra"), f"{c['astra_ratio']:.2f}x" if c["astra_ratio"] else "-"]
        body.append(r)
    table = run_record.format_table(headers, body, align="llrrll" + "r" * (len(headers) - 6))
    if astra:
        notes = [
            "ASTRA: its own FP3D_CUDA cone-beam forward projector (one bilinear sample per slice, interpolating) "
            "on warp_drr's Siddon rays; timed on Siddon rows, forward only (forward + backward: not supported, "
            "no pose gradient); ASTRA/warp time > 1 means ASTRA is slower."
        ]
        skipped = {c["astra_message"] for c in comparisons if c["astra_status"] == "skipped" and c["astra_message"]}
        notes += [f"ASTRA skipped: {m}" for m in sorted(skipped)]
        if astra_sanity is not None:
            notes.append(_astra_sanity_line(astra_sanity).strip())
        table += "\n" + "\n".join(notes)
    return table


if __name__ == "__main__":
    main()
