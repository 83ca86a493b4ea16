"""The ``python -m mvreg.evaluate`` command line: the cases (CTs, checkpoints, X-rays) from the options, then
every case evaluated and the results, tables and figures written."""

from __future__ import annotations

import argparse
import inspect
import os
import platform
import shlex
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch

from .._cli import HelpFormatter, Progress, add_run_options, parse_and_run
from ..degrade import Degradation
from ..files.atomic import write_json_atomic, write_text_atomic
from ..files.checkpoints import load_checkpoint
from ..files.datafiles import resolve_data_files
from ..files.geometry import detector_from_dict
from ..register import (
    check_ct,
    check_geometry,
)
from ..register.options import (
    add_register_options,
    apply_structure_options,
    check_register_options,
    chosen_preset,
    register_config_from_args,
)
from ..simulate.xrays import sample_pairs, simulate_images
from .cases import (
    ABLATION_METHOD,
    DIFFPOSE_METHOD,
    Case,
    batch_pairs,
    evaluate_case,
    method_register_config,
    registration_defaults,
)
from .deepfluoro import deepfluoro_pairs
from .tables import METRICS, aggregate, markdown_tables

__all__ = ["build_parser", "main", "run"]

RESULTS_FORMAT = "mvreg-evaluation-v1"


# ----------------------------------------------------------------------------------------------------------
# running
# ----------------------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m mvreg.evaluate",
        description=(
            "Evaluate coarse (regressor) and fine registration on random same-CT pairs of simulated X-rays (or "
            "DeepFluoro's real ones) and write Markdown / JSON tables shaped like the paper's Tables I and II."
        ),
        formatter_class=HelpFormatter,
    )
    m = p.add_argument_group("methods")
    m.add_argument("--cross", nargs="+", metavar="PT", help="cross-view checkpoints (model.pt), one per CT")
    m.add_argument(
        "--diffpose",
        nargs="+",
        metavar="PT",
        help="DiffPose baseline checkpoints (mvreg.train --single-view), one per CT; refined with DiffPose's "
        "test-time recipe (--preset diffpose), independently per view",
    )
    m.add_argument(
        "--single",
        nargs="+",
        metavar="PT",
        help="single-view ablation checkpoints (mvreg.train --single-view ablation: ours without the cross "
        "term), one per CT; refined like the cross-view model",
    )
    m.add_argument(
        "--init-noise",
        metavar="DEG,MM",
        help="no regressor: start fine registration from the true poses perturbed by N(0, DEG²) per rotation "
        "component and N(0, MM²) per translation component",
    )
    d = p.add_argument_group("data")
    d.add_argument(
        "--pairs", type=int, default=10, help="random pairs per CT (simulated X-rays; both views counted)"
    )
    d.add_argument(
        "--pairs-per-image",
        type=int,
        default=1,
        help="real X-rays: pairs per X-ray, each with a random partner of the same specimen, the X-ray counted "
        "in its own pairs (1: the paper's count); 0: disjoint random pairs, every X-ray once",
    )
    d.add_argument("--seed", type=int, default=2024, help="seed of the pairs, the degradations and the noise")
    d.add_argument(
        "--deepfluoro",
        metavar="H5",
        help="evaluate on DeepFluoro's real X-rays (checkpoints trained on its specimens; or --specimens)",
    )
    d.add_argument(
        "--specimens", metavar="LIST", help="with --deepfluoro and --init-noise: specimens, e.g. 1,2,3"
    )
    d.add_argument(
        "--volume",
        nargs="+",
        metavar="PATH",
        help="the checkpoints' CTs found elsewhere, one per CT (default: the paths the checkpoints record, or "
        "the same paths relative to their folders)",
    )
    d.add_argument("--landmarks", nargs="+", metavar="PATH", help="the checkpoints' landmarks files, one per CT")
    d.add_argument("--phantom-seeds", default="0", help="without checkpoints: phantom CTs, e.g. 0,1,2")
    d.add_argument(
        "--phantom-shape", type=int, default=64, help="without checkpoints: phantom voxels per side"
    )
    d.add_argument("--size", type=int, default=64, help="without checkpoints: detector pixels per side")
    d.add_argument("--mask", metavar="SEG", help="a label volume (integer labels) on the CT's voxel grid: the DRRs render only the structures --labels names (default: the checkpoints')")
    d.add_argument("--labels", metavar="K,K,...", help="with --mask: the labels to render (default: every nonzero one)")
    d.add_argument(
        "--fixed-views", action="store_true", help="without checkpoints: pairs are a fixed PA + LAT rig"
    )
    s = p.add_argument_group("simulated X-rays")
    deg = Degradation()
    s.add_argument(
        "--photons", type=float, default=deg.photons, help="photons per unattenuated pixel (0: no noise)"
    )
    s.add_argument("--blur", type=float, default=deg.blur_sigma, help="detector blur sigma, px (0: none)")
    s.add_argument(
        "--gamma", default=",".join(str(g) for g in deg.gamma), help="gamma range LOW,HIGH ('none')"
    )
    s.add_argument(
        "--contrast", default=",".join(str(c) for c in deg.contrast), help="contrast range ('none')"
    )
    s.add_argument(
        "--collimation", type=float, default=deg.collimation, help="max shutter margin per side (0: none)"
    )
    s.add_argument("--clean", action="store_true", help="no degradations at all")
    s.add_argument(
        "--sim-intensity",
        choices=("mu", "diffdrr"),
        default="mu",
        help="mu: physical attenuation and Beer-Lambert; diffdrr: the training density",
    )
    s.add_argument("--sim-bone", type=float, default=1.0, help="bone multiplier of the simulated X-rays")
    s.add_argument("--sim-renderer", choices=("warp_drr", "diffdrr"), default="warp_drr",
                   help="the X-rays' projector: this project's, or DiffDRR 0.6's own (diffdrr, torchio importable)")
    s.add_argument("--oversample", type=int, default=1, help="render at k x the resolution and average down")
    add_register_options(p, simulated=True)
    o = p.add_argument_group("output")
    o.add_argument("--out", default="runs/evaluate", metavar="DIR", help="results.json and tables.md go here")
    o.add_argument("--batch-pairs", type=int, default=0, help="pairs registered together (0: 64 on a GPU, 16 on a CPU)")
    o.add_argument(
        "--work-size", type=int, metavar="N",
        help="the fine registration's working size: the X-rays and their detector resized to N x N pixels "
        "(the same field; the regressor and the metrics keep the images' size; default: the images' size)",
    )  # fmt: skip
    o.add_argument(
        "--figures",
        action="store_true",
        help="mtre_boxplot.png and, per method, overlays_<method>.png: the DRR edges at the estimated (orange) "
        "and true (cyan) poses over the X-ray for the worst and best fine registrations (needs matplotlib)",
    )
    add_run_options(o, p, "evaluate")
    return p


def _range(text: str, what: str):
    if text is None or str(text).lower() == "none":
        return None
    try:
        lo, hi = (float(x) for x in str(text).split(","))
    except ValueError:
        raise ValueError(f"--{what} must be LOW,HIGH or 'none', got {text!r}") from None
    return (lo, hi)


def _degradation(args) -> Degradation:
    if args.clean:
        return Degradation.none()
    return Degradation(
        photons=args.photons or None,
        blur_sigma=args.blur or None,
        gamma=_range(args.gamma, "gamma"),
        contrast=_range(args.contrast, "contrast"),
        collimation=args.collimation or None,
    )


def _cases(args, device) -> list[Case]:
    """Build one case per CT from the checkpoints (or the phantom / DeepFluoro specimens for --init-noise)."""
    from .. import training_config as C
    from ..scene import build_scene_from_config

    if args.init_noise is not None and (args.cross or args.single or args.diffpose):
        raise ValueError("--init-noise replaces the regressors: give it without --cross / --single / --diffpose")
    cross, single, diffpose = list(args.cross or []), list(args.single or []), list(args.diffpose or [])
    if args.init_noise is None and not cross and not single and not diffpose:
        default = Path("runs/mvreg/model.pt")
        if not default.is_file():
            raise ValueError(
                "no regressor given: pass --cross / --single checkpoints (python -m mvreg.train writes "
                "runs/mvreg/model.pt), or --init-noise DEG,MM to evaluate fine registration alone"
            )
        cross = [str(default)]
    counts = {k: len(v) for k, v in (("--cross", cross), ("--single", single), ("--diffpose", diffpose)) if v}
    if len(set(counts.values())) > 1:
        raise ValueError(f"give one checkpoint per CT for every method: {counts}")
    degradation = _degradation(args)
    entries = []  # (cfg, {method: ckpt or None})
    if args.init_noise is not None:
        if args.deepfluoro:
            if not args.specimens:
                raise ValueError("--deepfluoro with --init-noise needs --specimens, e.g. 1,2,3,4,5,6")
            for sp in args.specimens.split(","):
                cfg = C.preset("cpu")
                cfg.data.volume, cfg.data.specimen = args.deepfluoro, sp.strip()
                cfg.detector.size = args.size
                entries.append((cfg.validate(), {"perturbed truth": None}))
        else:
            for seed in args.phantom_seeds.split(","):
                cfg = C.preset("cpu")
                cfg.data.phantom_seed = int(seed)
                cfg.data.phantom_shape = (args.phantom_shape,) * 3
                cfg.detector.size = args.size
                if args.fixed_views:
                    cfg.sampling.mode = "fixed"
                entries.append((cfg.validate(), {"perturbed truth": None}))
    else:
        n = max(len(cross), len(single), len(diffpose))
        for opt, values in (("--volume", args.volume), ("--landmarks", args.landmarks)):
            if values is not None and len(values) != n:
                raise ValueError(f"{opt} takes one path per CT: {n} checkpoint(s) per method, {len(values)} paths")
        for k in range(n):
            methods = {}
            for method, paths in ((DIFFPOSE_METHOD, diffpose), (ABLATION_METHOD, single), ("cross-view", cross)):
                if not paths:
                    continue
                ck = load_checkpoint(paths[k], resolve=False)
                volume = args.volume[k] if args.volume else None
                if volume is None and args.deepfluoro and str(ck["config"].data.volume or "").lower().endswith(
                    (".h5", ".hdf5")
                ):
                    volume = args.deepfluoro
                resolve_data_files(
                    ck["config"],
                    ck["reference"],
                    ck["path"],
                    {
                        "volume": volume,
                        "landmarks": args.landmarks[k] if args.landmarks else None,
                        "mask": args.mask,
                    },
                )
                methods[method] = ck
            ref = next(iter(methods.values()))
            cfg = C.from_dict(C.to_dict(ref["config"]))
            if args.deepfluoro and str(cfg.data.volume or "").lower().endswith((".h5", ".hdf5")):
                cfg.data.volume = args.deepfluoro
            entries.append((cfg.validate(), methods))
    cases = []
    for idx, (cfg, methods) in enumerate(entries, start=1):
        apply_structure_options(cfg, args)
        cfg.validate()
        scene = build_scene_from_config(cfg, device)
        for ck in methods.values():
            if ck is None:
                continue
            check_ct(ck["reference"], scene, ck["path"])
            check_geometry(
                detector_from_dict(ck["reference"]["detector"]),
                scene.detector,
                what=f"{cfg.data.volume or 'the phantom'}",
            )
            if ck["config"].sampling.mode != cfg.sampling.mode:
                raise ValueError(
                    f"{ck['path']}: trained for {ck['config'].sampling.mode} views, unlike the others"
                )
        label = f"CT{idx}"
        fixed = cfg.sampling.mode == "fixed"
        if args.deepfluoro and str(cfg.data.volume or "").lower().endswith((".h5", ".hdf5")):
            images, T, det, names, counted = deepfluoro_pairs(
                cfg.data.volume, cfg.data.specimen, cfg.detector.size, args.seed + idx, args.pairs_per_image
            )
            if fixed:
                raise ValueError(
                    "DeepFluoro's X-rays are temporal views: use a checkpoint trained with mode temporal"
                )
            for ck in methods.values():
                if ck is not None:
                    check_geometry(
                        detector_from_dict(ck["reference"]["detector"]), det, what="the preprocessed X-rays"
                    )
            cases.append(Case(label, scene, det, images, T, None, counted, names, methods, False))
            continue
        gen = torch.Generator().manual_seed(args.seed + 1000 * idx)
        eps, T = sample_pairs(scene, cfg.sampling, args.pairs, gen)
        images = simulate_images(
            scene,
            T,
            degradation,
            generator=gen,
            intensity=args.sim_intensity,
            bone_multiplier=args.sim_bone,
            oversample=args.oversample,
            renderer=args.sim_renderer,
        )
        names = [[f"{label}/pair{p:03d}/view{i}" for i in range(2)] for p in range(args.pairs)]
        counted = torch.ones(args.pairs, 2, dtype=torch.bool)
        cases.append(Case(label, scene, scene.detector, images, T, eps, counted, names, methods, fixed))
    return cases


def _figures(out: Path, summary, records) -> None:
    from ..viz import require_matplotlib

    plt = require_matplotlib()
    methods, stages = summary["methods"], summary["stages"]
    fig, ax = plt.subplots(figsize=(1.6 + 1.4 * len(methods) * len(stages), 4))
    data, labels = [], []
    for m in methods:
        for s in stages:
            data.append(
                [r["mtre_3d_mm"] for r in records if r["method"] == m and r["stage"] == s and r["counted"]]
            )
            labels.append(f"{m}\n{s}")
    # matplotlib 3.9 renamed boxplot's labels= to tick_labels= (and later removed labels=)
    kw = "tick_labels" if "tick_labels" in inspect.signature(ax.boxplot).parameters else "labels"
    ax.boxplot(data, showfliers=True, **{kw: labels})
    ax.set_yscale("log")
    ax.axhline(1.0, color="gray", lw=0.8, ls="--")
    ax.set_ylabel("3D mTRE (mm)")
    fig.tight_layout()
    tmp = out / f".mtre_boxplot.tmp{os.getpid()}.png"
    fig.savefig(tmp, dpi=120)
    os.replace(tmp, out / "mtre_boxplot.png")
    plt.close(fig)


def _overlays(out: Path, records, cases, k: int = 3) -> list[Path]:
    """Per method, ``overlays_<method>.png``: the ``k`` worst (top row) and ``k`` best (bottom row) counted fine
    registrations by 3D mTRE, each its X-ray with the DRR edges at the estimated and true poses."""
    import warp_drr

    from ..viz import overlay_sheet

    by_label = {c.label: c for c in cases}
    paths = []
    for method in dict.fromkeys(r["method"] for r in records):
        rows = [r for r in records if r["method"] == method and r["stage"] == "fine" and r["counted"]]
        rows.sort(key=lambda r: r["mtre_3d_mm"])
        picked = list(reversed(rows[-k:])) + [r for r in rows[:k] if r not in rows[-k:]]
        panels = []
        for r in picked:
            case = by_label[r["ct"]]
            volume = case.scene.contrast(2.5)
            drr = warp_drr.DRR(volume, case.scene.affine, case.detector, check=False)
            T = torch.stack([torch.tensor(r["T_world_from_cam"]), case.T_true[r["pair"], r["view"]].cpu()])
            with torch.no_grad():
                est, true = drr(T.to(volume.device).float())[:, 0].cpu()
            xray = case.images[r["pair"], r["view"], 0].cpu()
            panels.append((f"{r['image']}: {r['mtre_3d_mm']:.1f} mm ({r['status']})", xray, est, true))
        if panels:
            name = "".join(ch if ch.isalnum() else "_" for ch in method)
            paths.append(overlay_sheet(out / f"overlays_{name}.png", panels, columns=min(k, len(panels))))
    return paths


def run(args) -> dict[str, Any]:
    from .._cli import parse_device as _device

    if args.threads:
        torch.set_num_threads(args.threads)
    if args.init_noise is not None:
        try:
            args.init_noise = tuple(float(x) for x in str(args.init_noise).split(","))
            assert len(args.init_noise) == 2
        except (ValueError, AssertionError):
            raise ValueError(f"--init-noise must be DEG,MM, got {args.init_noise!r}") from None
    if args.work_size is not None and args.work_size < 8:
        raise ValueError(f"--work-size must be at least 8 pixels, got {args.work_size}")
    if args.pairs < 1 or args.batch_pairs < 0:
        raise ValueError("--pairs must be >= 1 and --batch-pairs >= 0 (0: the device's default)")
    device = _device(args.device)
    registration_defaults(args)
    if check_register_options(args).hypotheses == "cross" and args.init_noise is not None:
        raise ValueError(
            "--hypotheses cross chooses among a regressor's estimates; --init-noise starts have none"
        )
    t0 = time.perf_counter()
    cases = _cases(args, device)
    fixed = any(c.fixed for c in cases)
    if args.preset == "auto" and fixed and not all(c.fixed for c in cases):
        raise ValueError(
            "--preset auto means rig for fixed PA + LAT checkpoints and temporal for temporal ones, and these "
            "checkpoints mix both: name a --preset"
        )
    reg_cfg = register_config_from_args(args, fixed=fixed)
    args.preset = chosen_preset(args, fixed)  # recorded by name in results.json and tables.md
    records = []
    progress = Progress("mvreg.evaluate", getattr(args, "progress", "auto"))
    for case in cases:
        records += evaluate_case(case, reg_cfg, args, device, case.scene.drr.method, progress)
    summary = aggregate(records)
    labels = {c.label: f"{c.label} ({c.scene.source})" for c in cases}
    setting = {m: method_register_config(m, reg_cfg).describe(fixed) for m in summary["methods"]}
    tables = (
        "Fine registration (preset " + args.preset + "):\n\n"
        + "".join(f"- {m}: {lab}\n" for m, lab in setting.items())
        + "\n"
        + markdown_tables(summary, labels)
    )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    doc = {
        "format": RESULTS_FORMAT,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        # the arguments it ran with: a caller in the same process (benchmarks/pipeline.py) passes its own
        "command": "python -m mvreg.evaluate " + shlex.join(getattr(args, "argv", None) or sys.argv[1:]),
        "wall_s": time.perf_counter() - t0,
        "machine": _machine(device),
        "cts": {c.label: c.scene.source for c in cases},
        "metrics": {k: {"label": lab, "unit": u} for k, (lab, u) in METRICS.items()},
        "register": asdict(reg_cfg),
        "work_size": args.work_size, "register_preset": args.preset,
        "registration_by_method": setting,
        "pairs_per_image": None if not args.deepfluoro else args.pairs_per_image,
        "simulation": None
        if args.deepfluoro
        else {
            **asdict(_degradation(args)),
            "intensity": args.sim_intensity,
            "bone_multiplier": args.sim_bone,
            "oversample": args.oversample,
            "renderer": args.sim_renderer,
        },
        "init_noise": args.init_noise,
        "pairs": args.pairs, "batch_pairs": batch_pairs(args, device),
        "seed": args.seed,
        "summary": summary,
        "views": records,
        "tables_markdown": tables,
    }
    write_json_atomic(out / "results.json", doc)
    header = (
        f"<!-- python -m mvreg.evaluate {' '.join(sys.argv[1:])} | {doc['machine']['device_name']} | "
        f"{doc['created']} -->\n\n"
    )
    write_text_atomic(out / "tables.md", header + tables)
    if args.figures:
        try:
            _figures(out, summary, records)
            _overlays(out, records, cases)
        except ImportError as exc:
            print(f"mvreg.evaluate: figures skipped: {exc}", file=sys.stderr)
    return doc


def _machine(device: torch.device) -> dict[str, Any]:
    import warp

    info = {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "warp": warp.__version__,
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "device": str(device),
        "device_name": platform.processor() or platform.machine(),
    }
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    info["device_name"] = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    if device.type == "cuda":
        info["device_name"] = torch.cuda.get_device_name(device)
    return info


def main(argv: list[str] | None = None) -> int:
    """Exit status 0 on success (failed registrations are counted in the tables), 2 on bad input."""
    args, doc = parse_and_run(build_parser(), argv, "evaluate", run)
    if doc is None:
        return 2
    if hasattr(sys.stdout, "reconfigure"):  # a C locale's stdout is ASCII; the tables hold ± and —
        sys.stdout.reconfigure(errors="replace")
    print(doc["tables_markdown"])
    print(f"[mvreg.evaluate] wrote {Path(args.out) / 'results.json'} and tables.md ({doc['wall_s']:.0f} s)")
    return 0

