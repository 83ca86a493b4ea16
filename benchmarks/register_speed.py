"""Fine-registration speed of ``mvreg.register.register``: a multi-view group, ``--iterations`` steps.

One repeat is one whole registration (``--iterations`` optimisation steps, every view of the group rendered in
one ``warp_drr`` call per step, forward and backward, the similarity, the view weighting and the Adam step),
timed by ``register()`` itself between two device synchronisations (the setup before the loop — DRR modules,
prepared targets — is reported apart). The issue's target: 500 iterations of a 2-view pair at 256² in ≤ 1 s on
one H100.

Methodology (benchmarks/README.md): ``--warmup`` untimed registrations first (Warp's kernel compile or cache
load, allocator growth); the table reports the median and the spread (min–max) of ``--repeats`` timed ones,
the JSON also every time, and the final 3D mTRE to show the runs converged (clean targets rendered at known
poses, starts perturbed by 2° / 10 mm per component about the CT centre).

    python benchmarks/register_speed.py                                   # CPU: 64² of a 64³ phantom
    python benchmarks/register_speed.py --device cuda                     # GPU: 256² of a 256³ phantom, ncc and mncc
    python benchmarks/register_speed.py --device cuda --sizes 128,256 --similarities ncc --json out.json
"""

from __future__ import annotations

import argparse
import math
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
from mvreg import metrics as M
from mvreg.register import PoseModel, RegisterConfig, _volume_box, register, registration_volume
from mvreg.sampling import sample_twists
from mvreg.scene import build_scene_from_config

SCHEMA = "register_speed/1"


def bench(
    *,
    size: int,
    volume_size: int,
    views: int,
    groups: int,
    iterations: int,
    similarity: str,
    schedule: str,
    mode: str,
    device: torch.device,
    warmup: int,
    repeats: int,
    method: str,
) -> dict:
    """One configuration: ``warmup`` + ``repeats`` registrations; one result row."""
    cfg = C.preset("cpu")
    cfg.detector.size = size
    cfg.data.phantom_shape = (volume_size,) * 3
    cfg.data.method = method
    cfg.sampling.views = views
    cfg.validate()
    t0 = time.perf_counter()
    scene = build_scene_from_config(cfg, device)
    setup_scene_s = time.perf_counter() - t0
    gen = torch.Generator().manual_seed(0)
    eps = sample_twists(groups, views, cfg.sampling.distribution(), generator=gen, dtype=torch.float64)
    T = scene.poses(eps.to(device)).cpu()
    reg_cfg = RegisterConfig(iterations=iterations, similarity=similarity, schedule=schedule, mode=mode)
    volume = registration_volume(scene, reg_cfg)
    import warp_drr

    with torch.no_grad():
        drr = warp_drr.DRR(volume, scene.affine, scene.detector, method=method, check=False)
        targets = drr(T.reshape(-1, 4, 4).to(device).float()).reshape(groups, views, 1, size, size)
    center = _volume_box(tuple(scene.hu.shape), scene.affine)[0]
    noise = torch.randn(groups, views, 6, generator=gen, dtype=torch.float64)
    noise = noise * torch.tensor([math.radians(2.0)] * 3 + [10.0] * 3, dtype=torch.float64)
    T0 = PoseModel.independent(T, center).poses(noise)
    if mode == "joint":
        d = eps - eps[:, :1]
        refs = scene.view_references(views).cpu()
        model = PoseModel.tied_from_poses(T0, scene.T_world_from_iso.cpu(), refs, d)
    else:
        model = PoseModel.independent(T0, center)

    def run():
        return register(volume, scene.affine, scene.detector, targets, model, reg_cfg, method=method)

    for _ in range(warmup):
        run()
    times, setups, results = [], [], []
    for _ in range(repeats):
        B.sync(device)
        res = run()
        times.append(res.time_s)
        setups.append(res.setup_s)
        results.append(res)
    stats = B.summarize(times)
    last = results[-1]
    mtre0 = M.mtre_3d(T, last.T_initial, scene.points)
    mtre1 = M.mtre_3d(T, last.T_world_from_cam, scene.points)
    return {
        "image_size": size,
        "volume_shape": [volume_size] * 3,
        "views": views,
        "groups": groups,
        "iterations": iterations,
        "similarity": similarity,
        "schedule": schedule,
        "mode": mode,
        "method": method,
        "scene_setup_s": setup_scene_s,
        "register_setup_ms_median": 1e3 * sorted(setups)[len(setups) // 2],
        **stats,
        "ms_per_iteration": stats["median_ms"] / iterations,
        "drrs_per_s": groups * views * iterations / (stats["median_ms"] / 1e3),
        "mtre_initial_mm": mtre0.flatten().tolist(),
        "mtre_final_mm": mtre1.flatten().tolist(),
        "status": [s for row in last.status for s in row],
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    p.add_argument("--device", default=None, help="'cpu', 'cuda' or 'cuda:N' (default: cuda when available)")
    p.add_argument(
        "--sizes", default=None, help="comma-separated image sizes (default: 64 on CPU, 256 on CUDA)"
    )
    p.add_argument(
        "--volume-size", type=int, default=None, help="phantom voxels per side (default: 64 CPU, 256 CUDA)"
    )
    p.add_argument("--views", type=int, default=2, help="views per group")
    p.add_argument("--groups", type=int, default=1, help="groups registered together in one batch")
    p.add_argument("--iterations", type=int, default=500, help="optimisation steps per registration")
    p.add_argument("--similarities", default="ncc,mncc", help="comma-separated: ncc, mncc")
    p.add_argument("--schedule", default="none", choices=("none", "step", "plateau"))
    p.add_argument("--mode", default="independent", choices=("independent", "joint"))
    p.add_argument("--method", default="siddon", choices=("siddon", "trilinear"), help="renderer")
    p.add_argument("--warmup", type=int, default=1, help="untimed registrations first")
    p.add_argument("--repeats", type=int, default=5, help="timed registrations")
    p.add_argument("--json", default=None, help="JSON output (default runs/register_speed_<device>.json)")
    args = p.parse_args(argv)
    device = B.resolve_device(args.device)
    cuda = device.type == "cuda"
    sizes = [int(s) for s in (args.sizes or ("256" if cuda else "64")).split(",")]
    volume_size = args.volume_size or (256 if cuda else 64)
    t_start = time.perf_counter()
    rows = []
    for size in sizes:
        for sim in [s.strip() for s in args.similarities.split(",") if s.strip()]:
            rows.append(
                bench(
                    size=size,
                    volume_size=volume_size,
                    views=args.views,
                    groups=args.groups,
                    iterations=args.iterations,
                    similarity=sim,
                    schedule=args.schedule,
                    mode=args.mode,
                    device=device,
                    warmup=args.warmup,
                    repeats=args.repeats,
                    method=args.method,
                )
            )
            B.free_memory(device)
    machine = B.machine_info()
    gpu = B.gpu_info(device)
    where = gpu["name"] if gpu else f"{machine.get('cpu_model')} ({torch.get_num_threads()} torch threads)"
    headers = [
        "size",
        "similarity",
        f"{args.iterations} iterations: median (min-max)",
        "ms / iteration",
        "DRRs/s",
        "mTRE after (mm)",
    ]
    table_rows = [
        [
            f"{r['image_size']}²",
            r["similarity"],
            f"{B.fmt_ms(r['median_ms'])} ({B.fmt_ms(r['min_ms'])}-{B.fmt_ms(r['max_ms'])})",
            f"{r['ms_per_iteration']:.2f}",
            f"{r['drrs_per_s']:.0f}",
            ", ".join(f"{x:.2f}" for x in r["mtre_final_mm"]),
        ]
        for r in rows
    ]
    table = B.format_table(headers, table_rows)
    print(
        f"mvreg fine registration on {where}, phantom {volume_size}³, {args.groups} group(s) x {args.views} views, "
        f"{args.mode}, schedule {args.schedule}, {args.method}"
    )
    print(table)
    out = args.json or str(B.REPO_ROOT / "runs" / f"register_speed_{device.type}.json")
    B.write_run_record(
        out, schema=SCHEMA, t_start=t_start, device=device, machine=machine, gpu=gpu, args=args, rows=rows,
        table=table,
    )
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
