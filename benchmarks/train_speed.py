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
what the trainer sees: it never waits on the device between log lines). views/s and the last column, the
paper's schedule of 400,000 training DRRs, use the pipelined time.

    python benchmarks/train_speed.py                          # CPU: 64² DRRs of a 64³ phantom, eager
    python benchmarks/train_speed.py --device cuda            # GPU: 128² and 256², eager, graph, +bf16, +cl
    python benchmarks/train_speed.py --device cuda --sizes 256 --batch-size 8 --single-view --json out.json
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
from mvreg.model import PoseRegressor
from mvreg.scene import build_scene
from mvreg.train import lr_factor, step_seed
from mvreg.train.step import TrainStep, make_optimizer

SCHEMA = "train_speed/2"
PAPER_DRRS = 400_000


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
    """The benchmark's scene: the built-in phantom of ``cfg.data.phantom_shape`` and the detector of ``cfg``."""
    size, method = cfg.detector.size, cfg.data.method
    return build_scene(
        volume=None,
        landmarks=None,
        world="RAS",
        phantom_shape=cfg.data.phantom_shape,
        phantom_fov_mm=cfg.data.phantom_fov_mm,
        phantom_seed=0,
        detector_size=size,
        sdd=cfg.detector.sdd,
        detector_extent_mm=cfg.detector.extent_mm,
        sod=cfg.sampling.sod,
        intensity=cfg.data.intensity,
        method=method,
        device=device,
    )


def bench(
    *,
    size: int,
    volume_size: int,
    batch: int,
    views: int,
    single_view: bool,
    device: torch.device,
    warmup: int,
    steps: int,
    repeats: int,
    variant: dict,
    method: str,
    scenes: dict | None = None,
) -> dict:
    """Time one variant: ``warmup`` untimed steps (plus a graph's warm-up and capture), ``steps`` synchronised
    steps, then ``repeats`` × ``steps`` pipelined ones; one result row."""
    cfg = C.preset("cpu")
    cfg.detector.size = size
    cfg.data.phantom_shape = (volume_size,) * 3
    cfg.data.method = method
    cfg.train.batch_size = batch
    cfg.sampling.views = views
    cfg.loss.single_view = single_view
    cfg.validate()
    t0 = time.perf_counter()
    key = (size, volume_size, method)
    scene = (scenes or {}).get(key)
    if scene is None:
        scene = _scene(cfg, device)
        if scenes is not None:
            scenes[key] = scene  # the variants of one size share it (every step sets its volume anyway)
    setup_s = time.perf_counter() - t0
    dist = cfg.sampling.distribution()
    torch.manual_seed(0)
    model = PoseRegressor(out_scale=dist.std(), out_bias=dist.mean()).to(device)
    if variant["channels_last"]:
        model = model.to(memory_format=torch.channels_last)
    graph = variant["mode"] == "graph"
    opt = make_optimizer(model.parameters(), cfg, capturable=graph)
    total = warmup + steps * (1 + repeats) + 8
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, total, 0, 1.0))
    weights = LossWeights(single_view=single_view)
    notes = []
    train_step = TrainStep(
        model, scene, opt, sched, cfg, dist, weights, mode=variant["mode"], amp=variant["amp"],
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
    return {
        "image_size": size,
        "volume_shape": list(cfg.data.phantom_shape),
        "batch_size": batch,
        "views": views,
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
        "views_per_step": batch * views,
        "renders_per_step": renders,
        "views_per_s": batch * views / step_s,
        "renders_per_s": renders / step_s,
        "paper_schedule_s": PAPER_DRRS * step_s / (batch * views),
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
    headers = ["size", "loss", "variant", "ran", "step ms median (min-max)", "pipelined ms", "views/s",
               "renders/s", "400k DRRs", "peak memory"]
    return run_record.format_table(
        headers,
        [
            [
                f"{r['image_size']}²",
                r["loss"],
                r["variant"],
                r["ran"] + (" (capture failed)" if r["fallback"] else ""),
                f"{r['median_ms']:.1f} ({r['min_ms']:.1f}-{r['max_ms']:.1f})",
                f"{r['pipelined_ms']:.1f}",
                f"{r['views_per_s']:.1f}",
                f"{r['renders_per_s']:.1f}",
                f"{r['paper_schedule_s'] / 60:.1f} min",
                run_record.fmt_bytes(r["peak_device_bytes"] if r["peak_device_bytes"] is not None else r["peak_rss_bytes"])
                + (" (GPU)" if r["peak_device_bytes"] is not None else " (RSS)"),
            ]
            for r in rows
        ],
    )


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
    p.add_argument("--single-view", action="store_true", help="also time the single-view baseline loss")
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
    for size in sizes:
        for single in [False, True] if args.single_view else [False]:
            for variant in variants:
                row = bench(
                    size=size,
                    volume_size=volume_size,
                    batch=args.batch_size,
                    views=args.views,
                    single_view=single,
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
    print(
        f"mvreg training throughput on {where}, phantom {volume_size}³, batch {args.batch_size} × "
        f"{args.views} views, {args.method}"
    )
    print(table)
    for r in rows:
        if r["fallback"]:
            print(f"note: {r['variant']} at {r['image_size']}² ({r['loss']}): capture failed: {r['fallback']}")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
