"""Training throughput of ``mvreg.train``: training views per second, all renders included.

One training step (``mvreg.train.TrainStep``, the step the trainer runs) samples ``B × N`` poses, renders
their target DRRs, runs the network, renders the ``B × N`` predicted and ``B × N × (N − 1)`` cross-view poses
(``B × N`` only for the single-view baseline), back-propagates through the renderer and the network and
steps Adam. A training view is one input image: views/s = ``B × N`` / step time.

Variants (``--variants``, one row each per size and loss): ``eager`` (op by op) or ``graph`` (the step captured
once as a CUDA graph and replayed), each optionally ``+bf16`` (bfloat16 autocast for the network) and ``+cl``
(channels-last network). A graph row whose capture failed says so (``ran`` = eager, ``fallback`` = the reason).

Methodology (benchmarks/README.md): ``--warmup`` untimed steps first (Warp's kernel compile or cache load,
cuDNN autotuning, allocator growth; a graph row adds its eager warm-up steps and the capture); then
``--steps`` steps each bracketed by a device synchronisation (median and spread, ``median_ms``), and
``--repeats`` runs of ``--steps`` back-to-back steps with one synchronisation at the end (``pipelined_ms``,
what the trainer sees: it never waits on the device between log lines). views/s and the last two columns use the
pipelined time.

Models (one row each per size and variant; ``model`` in the JSON): ``cross`` (the paper's cross-view loss, always),
``single`` with ``--single-view`` (the ablation: the same pairs, the cross-view term off; ``loss`` =
"single-view") and ``diffpose`` with ``--diffpose`` (DiffPose's recipe as ``mvreg.train --single-view diffpose``
sets it: one view per sample, its linear heads). A training DRR is one target image, i.e. one view: a step
renders ``B × N`` of them (16 for 8 pairs, 8 for DiffPose's 8 single views) plus the predicted and cross-view
renders of the loss. Column "400k DRRs" is the time for the paper's 400,000 training DRRs at the row's rate, the
same count for every row (to compare models per DRR); column "its budget" is the time for that row's model's
own budget (400,000 DRRs for cross and single, DiffPose's 800,000 for diffpose), i.e. one full training run.

Volume: the built-in phantom (``--volume-size``) or, with ``--ct PATH``, a CT in HU (NIfTI etc.) loaded and
turned into a scene exactly as ``mvreg.train --volume PATH`` does (``mvreg.scene.build_scene_from_config``);
``--landmarks`` as ``mvreg.train --landmarks`` (checked against the CT; the timing does not use them). The
JSON rows and the table's first line record the volume (source, shape, spacing).

    python benchmarks/train_speed.py                          # CPU: 64² DRRs of a 64³ phantom, eager
    python benchmarks/train_speed.py --device cuda            # GPU: 128² and 256², eager, graph, +bf16, +cl
    python benchmarks/train_speed.py --device cuda --sizes 256 --batch-size 8 --single-view --json out.json
    python benchmarks/train_speed.py --device cuda --sizes 256 --single-view --diffpose --ct cxr.nii.gz
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))
if str(HERE.parent) not in sys.path:  # a fresh clone runs without `pip install -e .`
    sys.path.append(str(HERE.parent))

import _measure as measure
import _record as run_record
import torch

from mvreg import training_config as C
from mvreg.losses import LossWeights
from mvreg.scene import build_scene_from_config
from mvreg.train import lr_factor, step_seed
from mvreg.train.loop import _build_model
from mvreg.train.step import TrainStep, make_optimizer

SCHEMA = "train_speed/2"
PAPER_DRRS = 400_000  # the paper's training DRRs (cross-view and the ablation)
#: Each model's training budget in DRRs (target images): the paper's 400,000; DiffPose's recipe 800,000.
MODEL_DRRS = {"cross": PAPER_DRRS, "single": PAPER_DRRS, "diffpose": 2 * PAPER_DRRS}
#: The row label of each model (``mvreg.evaluate``'s option names them the same way).
MODEL_LABELS = {"cross": "cross-view", "single": "ablation", "diffpose": "DiffPose"}


#: Default variants: the CPU has eager steps only; on CUDA every mode and network option is compared.
CPU_VARIANTS = "eager"
CUDA_VARIANTS = "eager,graph,graph+bf16,graph+cl,graph+bf16+cl"


def parse_variants(text: str, cuda: bool) -> list[dict]:
    """``"eager,graph+bf16"`` → ``[{"mode": "eager", "amp": False, "channels_last": False}, ...]``."""
    out = []
    for item in (t.strip() for t in text.split(",")):
        mode, *opts = item.split("+")
        if mode not in ("eager", "graph") or any(o not in ("bf16", "cl") for o in opts) or len(set(opts)) < len(opts):
            raise ValueError(f"variant {item!r}: expected eager or graph, optionally +bf16 and/or +cl")
        if not cuda and (mode == "graph" or opts):
            raise ValueError(f"variant {item!r} needs a CUDA device (the CPU runs eager steps only)")
        out.append({"name": item, "mode": mode, "amp": "bf16" in opts, "channels_last": "cl" in opts})
    return out


def _scene(cfg, device: torch.device):
    """The benchmark's scene, built as ``mvreg.train`` builds it from ``cfg``: the CT of ``cfg.data.volume``
    (``--ct``), else the built-in phantom of ``cfg.data.phantom_shape``, and the detector of ``cfg``."""
    return build_scene_from_config(cfg, device)


def volume_info(scene) -> dict:
    """What the rows record about the volume: its source, shape (voxels) and spacing (mm, the affine's
    column norms)."""
    affine = scene.affine.double().cpu()
    spacing = affine[:3, :3].norm(dim=0).tolist()
    return {"source": scene.source, "shape": [int(n) for n in scene.hu.shape],
            "spacing_mm": [round(float(x), 4) for x in spacing]}


def volume_line(vol: dict) -> str:
    """``"volume: cxr.nii 512×512×133 voxels, 0.703×0.703×2.5 mm"``."""
    shape = "×".join(str(n) for n in vol["shape"])
    spacing = "×".join(f"{x:.3g}" for x in vol["spacing_mm"])
    return f"volume: {vol['source']} {shape} voxels, {spacing} mm"


def model_config(*, size: int, volume_size: int, batch: int, views: int, model: str, method: str,
                 ct: str | None = None, landmarks: str | None = None) -> C.Config:
    """The config a row trains with: the ``cpu`` preset's settings at ``size``² and ``batch`` samples of ``views``
    views, then the model's recipe as ``mvreg.train --single-view`` applies it (``diffpose``: one view per sample
    and its heads, whatever ``views`` says)."""
    cfg = C.preset("cpu")
    cfg.detector.size = size
    cfg.data.phantom_shape = (volume_size,) * 3
    cfg.data.volume = ct
    cfg.data.landmarks = landmarks
    cfg.data.method = method
    cfg.train.batch_size = batch
    cfg.sampling.views = views
    if model == "single":
        C.apply_single_view_recipe(cfg, "ablation")
    elif model == "diffpose":
        C.apply_single_view_recipe(cfg, "diffpose")
    elif model != "cross":
        raise ValueError(f"model must be cross, single or diffpose, got {model!r}")
    return cfg.validate()


def bench(
    *,
    size: int,
    volume_size: int,
    batch: int,
    views: int,
    single_view: bool = False,
    device: torch.device,
    warmup: int,
    steps: int,
    repeats: int,
    variant: dict,
    method: str,
    scenes: dict | None = None,
    model: str | None = None,
    ct: str | None = None,
    landmarks: str | None = None,
) -> dict:
    """Time one variant of one model (``cross``, ``single`` or ``diffpose``; ``single_view=True`` without
    ``model``: ``single``): ``warmup`` untimed steps (plus a graph's warm-up and capture), ``steps``
    synchronised steps, then ``repeats`` × ``steps`` pipelined ones; one result row."""
    model = model or ("single" if single_view else "cross")
    cfg = model_config(size=size, volume_size=volume_size, batch=batch, views=views, model=model, method=method,
                       ct=ct, landmarks=landmarks)
    single_view = cfg.loss.single_view
    views = cfg.sampling.views
    t0 = time.perf_counter()
    key = (size, volume_size, method, ct, landmarks)
    scene = (scenes or {}).get(key)
    if scene is None:
        scene = _scene(cfg, device)
        if scenes is not None:
            scenes[key] = scene  # the variants of one size share it (every step sets its volume anyway)
    setup_s = time.perf_counter() - t0
    dist = cfg.sampling.distribution()
    # the network as mvreg.train builds it (the recipe's heads and output scaling; seed cfg.train.seed = 0)
    net = _build_model(cfg, dist, device, variant["channels_last"])
    graph = variant["mode"] == "graph"
    opt = make_optimizer(net.parameters(), cfg, capturable=graph)
    total = warmup + steps * (1 + repeats) + 8
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, total, 0, 1.0))
    weights = LossWeights(single_view=single_view)
    notes = []
    train_step = TrainStep(
        net, scene, opt, sched, cfg, dist, weights, mode=variant["mode"], amp=variant["amp"],
        channels_last=variant["channels_last"], say=notes.append,
    )
    counter = iter(range(10**9))

    def step():
        train_step(step_seed(0, 0, next(counter)))

    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    # a graph row warms up eagerly and captures inside its untimed steps
    untimed = warmup + (train_step.warmup_steps + 1 if graph else 0)
    first_ms = measure.run_warmup(step, device, untimed)
    stats = measure.time_repeats(step, device, steps)
    piped = measure.time_pipelined(step, device, calls=steps, repeats=repeats)
    log = train_step.read_log()
    peak = _peak_memory(device)
    step_s = piped["median_ms"] / 1e3
    renders = batch * views * (2 if single_view else 1 + views)
    drrs = batch * views  # training DRRs (target images) per step, as mvreg.train counts views per step
    budget = MODEL_DRRS[model]
    return {
        "image_size": size,
        "volume_shape": [int(n) for n in scene.hu.shape],
        "volume": volume_info(scene),
        "batch_size": batch,
        "views": views,
        "model": model,
        "loss": "single-view" if single_view else "cross-view",
        "method": method,
        "variant": variant["name"],
        "step_mode": variant["mode"],
        "ran": train_step.mode,
        "captured": train_step.captured,
        "fallback": train_step.fallback,
        "amp": variant["amp"],
        "channels_last": variant["channels_last"],
        "setup_s": setup_s,
        "untimed_steps": untimed,
        "first_step_ms": first_ms,
        **stats,
        "pipelined_ms": piped["median_ms"],
        "pipelined": piped,
        "last_loss": log["loss"],
        "nonfinite_losses": log["nonfinite"],
        "views_per_step": drrs,
        "renders_per_step": renders,
        "views_per_s": drrs / step_s,
        "renders_per_s": renders / step_s,
        # the paper's 400,000 training DRRs at this row's rate (every model: the same count)
        "paper_schedule_s": PAPER_DRRS * step_s / drrs,
        # this model's own budget: 400,000 DRRs (cross, single) or DiffPose's 800,000, in steps and seconds
        "model_drrs": budget,
        "model_steps": -(-budget // drrs),
        "model_schedule_s": budget * step_s / drrs,
        **peak,
    }


def _peak_memory(device: torch.device) -> dict:
    """The memory a training process needs: on CUDA the peak of torch's allocations during this row (model,
    optimizer, volume, activations, renders); on the CPU the process's peak resident set so far (VmHWM: all of
    it, Python and libraries included, the number to compare with a machine's RAM)."""
    if device.type == "cuda":
        return {"peak_device_bytes": torch.cuda.max_memory_allocated(device), "peak_rss_bytes": None}
    hwm = measure.proc_status_kb("VmHWM")
    return {"peak_device_bytes": None, "peak_rss_bytes": None if hwm is None else hwm * 1024}


def _table(rows: list[dict]) -> str:
    """The printed table; its first line names the volume of the rows (one per run)."""
    headers = ["size", "model", "variant", "ran", "step ms median (min-max)", "pipelined ms", "views/step",
               "views/s", "renders/s", "400k DRRs", "its budget", "peak memory"]
    table = run_record.format_table(
        headers,
        [
            [
                f"{r['image_size']}²",
                MODEL_LABELS.get(r.get("model"), r["loss"]),
                r["variant"],
                r["ran"] + (" (capture failed)" if r["fallback"] else ""),
                f"{r['median_ms']:.1f} ({r['min_ms']:.1f}-{r['max_ms']:.1f})",
                f"{r['pipelined_ms']:.1f}",
                str(r["views_per_step"]),
                f"{r['views_per_s']:.1f}",
                f"{r['renders_per_s']:.1f}",
                f"{r['paper_schedule_s'] / 60:.1f} min",
                f"{r['model_drrs'] // 1000}k: {r['model_schedule_s'] / 60:.1f} min",
                run_record.fmt_bytes(r["peak_device_bytes"] if r["peak_device_bytes"] is not None else r["peak_rss_bytes"])
                + (" (GPU)" if r["peak_device_bytes"] is not None else " (RSS)"),
            ]
            for r in rows
        ],
    )
    vols = {volume_line(r["volume"]) for r in rows if r.get("volume")}
    return "\n".join(sorted(vols)) + "\n" + table if vols else table


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    p.add_argument("--device", default=None, help="'cpu', 'cuda' or 'cuda:N' (default: cuda when available)")
    p.add_argument(
        "--sizes", default=None, help="comma-separated DRR sizes (default: 64 on CPU, 128,256 on CUDA)"
    )
    p.add_argument(
        "--volume-size", type=int, default=None, help="phantom voxels per side (default: 64 CPU, 256 CUDA)"
    )
    p.add_argument("--batch-size", type=int, default=8, help="multi-view samples per step")
    p.add_argument("--views", type=int, default=2, help="views per sample")
    p.add_argument("--single-view", action="store_true",
                   help="also time the ablation (the cross-view term off, the same pairs)")
    p.add_argument("--diffpose", action="store_true",
                   help="also time DiffPose's recipe (one view per sample, its heads; its budget is 800,000 DRRs)")
    p.add_argument("--ct", default=None, metavar="PATH",
                   help="time on this CT (HU; NIfTI, or any format mvreg.train --volume reads) instead of the "
                   "phantom, e.g. DiffDRR's chest CT")
    p.add_argument("--landmarks", default=None, metavar="PATH",
                   help="with --ct: its landmarks, checked as mvreg.train --landmarks checks them")
    p.add_argument("--method", default="siddon", choices=("siddon", "trilinear"), help="renderer")
    p.add_argument(
        "--variants",
        default=None,
        help=f"comma-separated step variants: eager|graph[+bf16][+cl] (default: {CPU_VARIANTS!r} on CPU, "
        f"{CUDA_VARIANTS!r} on CUDA; with --amp / --channels-last: eager and graph with those options)",
    )
    p.add_argument("--amp", action="store_true", help="bfloat16 autocast for the network in every row (CUDA)")
    p.add_argument("--channels-last", action="store_true", help="channels-last network in every row (CUDA)")
    p.add_argument("--warmup", type=int, default=3, help="untimed steps first")
    p.add_argument("--steps", type=int, default=10, help="timed steps (synchronised; and per pipelined run)")
    p.add_argument("--repeats", type=int, default=3, help="pipelined runs of --steps back-to-back steps")
    p.add_argument("--json", default=None, help="JSON output (default runs/train_speed_<device>.json)")
    args = p.parse_args(argv)
    if args.landmarks and not args.ct:
        p.error("--landmarks needs --ct (the phantom has its own landmarks)")
    for path in (args.ct, args.landmarks):
        if path and not Path(path).exists():
            p.error(f"not found: {path}")
    device = measure.resolve_device(args.device)
    cuda = device.type == "cuda"
    for name in ("warmup", "steps", "repeats"):
        if getattr(args, name) < (0 if name == "warmup" else 1):
            p.error(f"--{name} must be {'>= 0' if name == 'warmup' else '>= 1'}, got {getattr(args, name)}")
    if args.variants is None:
        opts = ("+bf16" if args.amp else "") + ("+cl" if args.channels_last else "")
        if opts and not cuda:
            p.error("--amp and --channels-last are CUDA options")
        args.variants = f"eager{opts},graph{opts}" if opts else (CUDA_VARIANTS if cuda else CPU_VARIANTS)
    try:
        variants = parse_variants(args.variants, cuda)
    except ValueError as exc:
        p.error(str(exc))
    sizes = [int(s) for s in (args.sizes or ("128,256" if cuda else "64")).split(",")]
    volume_size = args.volume_size or (256 if cuda else 64)
    t_start = time.perf_counter()
    machine = run_record.machine_info()
    gpu = run_record.gpu_info(device)
    where = gpu["name"] if gpu else f"{machine.get('cpu_model')} ({torch.get_num_threads()} torch threads)"
    out = args.json or str(run_record.REPO_ROOT / "runs" / f"train_speed_{device.type}.json")
    rows: list[dict] = []
    scenes: dict = {}
    models = ["cross"] + (["single"] if args.single_view else []) + (["diffpose"] if args.diffpose else [])
    for size in sizes:
        for model in models:
            for variant in variants:
                row = bench(
                    size=size,
                    volume_size=volume_size,
                    batch=args.batch_size,
                    views=args.views,
                    model=model,
                    ct=args.ct,
                    landmarks=args.landmarks,
                    device=device,
                    warmup=args.warmup,
                    steps=args.steps,
                    repeats=args.repeats,
                    variant=variant,
                    method=args.method,
                    scenes=scenes,
                )
                rows.append(row)
                print(f"{_table([row]).splitlines()[-1]}", flush=True)
                # rewritten after every row: a run stopped at a deadline keeps the rows it finished
                run_record.write_run_record(
                    out, schema=SCHEMA, t_start=t_start, device=device, machine=machine, gpu=gpu, args=args,
                    rows=rows, table=_table(rows),
                )
                measure.free_memory(device)
    table = _table(rows)
    vol = f"CT {args.ct}" if args.ct else f"phantom {volume_size}³"
    print(
        f"mvreg training throughput on {where}, {vol}, batch {args.batch_size} × "
        f"{args.views} views (DiffPose: 1), {args.method}"
    )
    print(table)
    for r in rows:
        if r["fallback"]:
            print(f"note: {r['variant']} at {r['image_size']}² ({r['model']}): capture failed: {r['fallback']}")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
