"""Training throughput of ``mvreg.train``: training views per second, all renders included.

One training step (``mvreg.train.training_step``, the function the trainer runs) samples ``B × N`` poses,
renders their target DRRs, runs the network, renders the ``B × N`` predicted and ``B × N × (N − 1)``
cross-view poses (``B × N`` only for the single-view baseline), back-propagates through the renderer and the
network and steps Adam. A training view is one input image: views/s = ``B × N`` / step time.

Methodology (benchmarks/README.md): ``--warmup`` untimed steps first (Warp's kernel compile or cache load,
cuDNN autotuning, allocator growth); each timed step is bracketed by a device synchronisation; the table
reports the median and the spread (min–max) of ``--steps`` timed steps, the JSON also the quartiles and every
time. The last column is the paper's schedule, 400,000 training DRRs, at the median rate.

    python benchmarks/train_speed.py                          # CPU: 64² DRRs of a 64³ phantom
    python benchmarks/train_speed.py --device cuda            # GPU: 128² and 256² DRRs of a 256³ phantom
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

import _common as B
import torch

from mvreg import config as C
from mvreg.losses import LossWeights
from mvreg.model import PoseRegressor
from mvreg.scene import build_scene
from mvreg.train import lr_factor, step_seed, training_step

SCHEMA = "train_speed/1"
PAPER_DRRS = 400_000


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
    amp: bool,
    method: str,
) -> dict:
    """Time ``steps`` training steps after ``warmup`` untimed ones; one result row."""
    cfg = C.preset("cpu")
    cfg.detector.size = size
    cfg.data.phantom_shape = (volume_size,) * 3
    cfg.data.method = method
    cfg.train.batch_size = batch
    cfg.sampling.views = views
    cfg.loss.single_view = single_view
    cfg.validate()
    t0 = time.perf_counter()
    scene = build_scene(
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
    setup_s = time.perf_counter() - t0
    dist = cfg.sampling.distribution()
    torch.manual_seed(0)
    model = PoseRegressor(out_scale=dist.std(), out_bias=dist.mean()).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, warmup + steps, 0, 1.0))
    weights = LossWeights(single_view=single_view)
    gen = torch.Generator()
    dev_gen = torch.Generator(device=device) if device.type == "cuda" else gen
    counter = iter(range(10**9))

    def step():
        training_step(
            model,
            scene,
            opt,
            sched,
            cfg,
            dist,
            weights,
            seed=step_seed(0, 0, next(counter)),
            gen=gen,
            dev_gen=dev_gen,
            use_amp=amp and device.type == "cuda",
        )

    first_ms = B.run_warmup(step, device, warmup)
    stats = B.time_repeats(step, device, steps)
    med_s = stats["median_ms"] / 1e3
    renders = batch * views * (2 if single_view else 1 + views)
    return {
        "image_size": size,
        "volume_shape": list(cfg.data.phantom_shape),
        "batch_size": batch,
        "views": views,
        "loss": "single-view" if single_view else "cross-view",
        "method": method,
        "amp": amp,
        "setup_s": setup_s,
        "first_step_ms": first_ms,
        **stats,
        "views_per_step": batch * views,
        "renders_per_step": renders,
        "views_per_s": batch * views / med_s,
        "renders_per_s": renders / med_s,
        "paper_schedule_s": PAPER_DRRS * med_s / (batch * views),
    }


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
    p.add_argument("--amp", action="store_true", help="bfloat16 autocast for the network (CUDA)")
    p.add_argument("--warmup", type=int, default=3, help="untimed steps first")
    p.add_argument("--steps", type=int, default=10, help="timed steps")
    p.add_argument("--json", default=None, help="JSON output (default runs/train_speed_<device>.json)")
    args = p.parse_args(argv)
    device = B.resolve_device(args.device)
    cuda = device.type == "cuda"
    sizes = [int(s) for s in (args.sizes or ("128,256" if cuda else "64")).split(",")]
    volume_size = args.volume_size or (256 if cuda else 64)
    t_start = time.perf_counter()
    rows = []
    for size in sizes:
        for single in [False, True] if args.single_view else [False]:
            rows.append(
                bench(
                    size=size,
                    volume_size=volume_size,
                    batch=args.batch_size,
                    views=args.views,
                    single_view=single,
                    device=device,
                    warmup=args.warmup,
                    steps=args.steps,
                    amp=args.amp,
                    method=args.method,
                )
            )
            B.free_memory(device)
    machine = B.machine_info()
    gpu = B.gpu_info(device)
    where = gpu["name"] if gpu else f"{machine.get('cpu_model')} ({torch.get_num_threads()} torch threads)"
    headers = ["size", "loss", "step ms median (min-max)", "views/s", "renders/s", "400k DRRs"]
    table_rows = [
        [
            f"{r['image_size']}²",
            r["loss"],
            f"{r['median_ms']:.1f} ({r['min_ms']:.1f}-{r['max_ms']:.1f})",
            f"{r['views_per_s']:.1f}",
            f"{r['renders_per_s']:.1f}",
            f"{r['paper_schedule_s'] / 60:.1f} min",
        ]
        for r in rows
    ]
    table = B.format_table(headers, table_rows)
    print(
        f"mvreg training throughput on {where}, phantom {volume_size}³, batch {args.batch_size} × "
        f"{args.views} views, {args.method}{', bf16 network' if args.amp and cuda else ''}"
    )
    print(table)
    out = args.json or str(B.REPO_ROOT / "runs" / f"train_speed_{device.type}.json")
    B.write_run_record(
        out, schema=SCHEMA, t_start=t_start, device=device, machine=machine, gpu=gpu, args=args, rows=rows,
        table=table,
    )
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
