"""Fine-registration speed of ``mvreg.register.register``: groups of views, ``--iterations`` steps, per engine.

One repeat is one whole registration (``--iterations`` optimisation steps, every view of every group rendered in
one ``warp_drr`` call per step, forward and backward, the similarity, the view weighting and the Adam step),
timed by ``register()`` itself between two device synchronisations (the setup before the loop — DRR modules,
prepared targets — is reported apart; a CUDA graph's warm-up and capture are inside the time and also reported
apart). Each row is one image size × similarity × batch size (``--groups``: pairs registered together) ×
engine (``--engines``: ``loop`` the host drives every operation, ``static`` the one-function iteration called
eagerly, ``graph`` that iteration replayed as a CUDA graph).

Columns: the median (min–max) time of a registration, ms per iteration, pairs per second, and for the static /
graph engines the host time per iteration (``time.perf_counter`` around the launches or graph replays, without
synchronising: the median over the first 32 iterations of one launch or graph replay, before a GPU slower than
the host fills the launch queue; the JSON's ``issue_ms_per_iteration`` is the whole run's host time per
iteration, queue waits included) and the device time per iteration (CUDA events).
The issue's targets on one H100, checked at the end (rows of 256², 500 iterations, 2 views): 500 iterations of
one pair ≤ 0.5 s, 32 pairs in one batch ≥ 4 pairs/s, host time per iteration of the graph replay ≤ 0.2 ms.

Methodology (benchmarks/README.md): ``--warmup`` untimed registrations first (Warp's kernel compile or cache
load, allocator growth); the table reports the median and the spread (min–max) of ``--repeats`` timed ones,
the JSON also every time, and the final 3D mTRE to show the runs converged (clean targets rendered at known
poses, starts perturbed by 2° / 10 mm per component about the CT centre).

    python benchmarks/register_speed.py                     # CPU: 64² of a 64³ phantom, 1 and 4 pairs, loop / static
    python benchmarks/register_speed.py --device cuda       # GPU: 256² of a 256³ phantom, 1 and 32 pairs, loop / graph
    python benchmarks/register_speed.py --device cpu --sizes 16 --volume-size 16 --iterations 5 --repeats 1 \
        --groups 1,2 --similarities ncc                     # a quick rehearsal on CPU
"""

from __future__ import annotations

import argparse
import json
import math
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
from mvreg import metrics as M
from mvreg.register import PoseModel, RegisterConfig, register, registration_volume
from mvreg.sampling import sample_twists
from mvreg.scene import build_scene_from_config

SCHEMA = "register_speed/2"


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
    engine: str,
    seed: int = 0,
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
    gen = torch.Generator().manual_seed(seed)
    eps = sample_twists(groups, views, cfg.sampling.distribution(), generator=gen, dtype=torch.float64)
    T = scene.poses(eps.to(device)).cpu()
    reg_cfg = RegisterConfig().with_settings({
        "local.iterations": iterations, "local.similarity.measure": similarity,
        "local.optimizer.schedule": schedule, "mode": mode, "local.engine": engine,
    })  # fmt: skip
    volume = registration_volume(scene, reg_cfg)
    import warp_drr

    with torch.no_grad():
        drr = warp_drr.DRR(volume, scene.affine, scene.detector, method=method, check=False)
        for _ in range(100):
            targets = drr(T.reshape(-1, 4, 4).to(device).float()).reshape(groups, views, 1, size, size)
            flat = targets.flatten(2)
            # a sampled pose may miss the CT (a constant X-ray, which registration refuses): draw that group again
            missed = (flat.amax(2) <= flat.amin(2)).any(1).cpu()
            if not bool(missed.any()):
                break
            eps[missed] = sample_twists(int(missed.sum()), views, cfg.sampling.distribution(), generator=gen,
                                        dtype=torch.float64)
            T = scene.poses(eps.to(device)).cpu()
        else:
            raise RuntimeError("100 draws of the pose distribution left a view outside the CT")
    noise = torch.randn(groups, views, 6, generator=gen, dtype=torch.float64)
    noise = noise * torch.tensor([math.radians(2.0)] * 3 + [10.0] * 3, dtype=torch.float64)
    T0 = PoseModel.for_scene(scene, T).poses(noise)  # the truth moved about the CT centre
    model = PoseModel.for_scene(scene, T0, mode=mode, twists=eps if mode == "joint" else None)

    def run():
        return register(volume, scene.affine, scene.detector, targets, model, reg_cfg, method=method)

    for _ in range(warmup):
        run()
    times, setups, results = [], [], []
    for _ in range(repeats):
        measure.sync(device)
        res = run()
        times.append(res.time_s)
        setups.append(res.setup_s)
        results.append(res)
    stats = measure.summarize(times)
    last = results[-1]
    mtre0 = M.mtre_3d(T, last.T_initial, scene.points)
    mtre1 = M.mtre_3d(T, last.T_world_from_cam, scene.points)
    timing = [r.engine_timing for r in results if r.engine_timing]

    def median(vals):
        vals = sorted(vals)
        return vals[len(vals) // 2] if vals else None

    def per_iteration_ms(key):
        return median([1e3 * t[key] / t["iterations_launched"] for t in timing if t.get(key) is not None])

    capture = sorted(1e3 * t["capture_s"] for t in timing) if last.engine == "graph" else []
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
        "engine_asked": engine,
        "engine": last.engine,
        "scene_setup_s": setup_scene_s,
        "register_setup_ms_median": 1e3 * sorted(setups)[len(setups) // 2],
        **stats,
        "ms_per_iteration": stats["median_ms"] / iterations,
        "pairs_per_s": groups / (stats["median_ms"] / 1e3),
        "drrs_per_s": groups * views * iterations / (stats["median_ms"] / 1e3),
        "host_ms_per_iteration": median([1e3 * t["call_s"] for t in timing]),
        "issue_ms_per_iteration": per_iteration_ms("launch_s"),
        "device_ms_per_iteration": per_iteration_ms("device_s"),
        "capture_ms_median": capture[len(capture) // 2] if capture else None,
        "mtre_initial_mm": mtre0.flatten().tolist(),
        "mtre_final_mm": mtre1.flatten().tolist(),
        "status": [s for row in last.status for s in row],
    }


def targets(rows: list[dict], cuda: bool) -> list[dict]:
    """The issue's targets against the rows that measure them (256², 500 iterations, 2 views, on CUDA)."""

    def find(groups, engine):
        return [
            r for r in rows
            if cuda and r["image_size"] == 256 and r["iterations"] == 500 and r["views"] == 2
            and r["groups"] == groups and r["engine"] == engine
        ]  # fmt: skip

    out = []
    for r in find(1, "graph") or [None]:
        ms = None if r is None else r["median_ms"]
        out.append(("500 iterations, one 2-view pair, 256²" + (f" ({r['similarity']})" if r else ""),
                    None if ms is None else f"{ms / 1e3:.3f} s", "<= 0.5 s", None if ms is None else ms <= 500))
    for r in find(32, "graph") or [None]:
        v = None if r is None else r["pairs_per_s"]
        out.append(("32 pairs in one batch, 500 iterations each, 256²" + (f" ({r['similarity']})" if r else ""),
                    None if v is None else f"{v:.2f} pairs/s", ">= 4 pairs/s", None if v is None else v >= 4))
    for r in find(1, "graph") or [None]:
        h = None if r is None else r["host_ms_per_iteration"]
        out.append(("host time per registration iteration (graph replay)" + (f" ({r['similarity']})" if r else ""),
                    None if h is None else f"{h:.3f} ms", "<= 0.2 ms", None if h is None else h <= 0.2))
    verdict = {True: "met", False: "NOT met", None: "not measured (needs --device cuda, 256², 500 iterations)"}
    return [{"target": t, "measured": m, "goal": g, "verdict": verdict[ok]} for t, m, g, ok in out]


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
    p.add_argument(
        "--groups",
        default=None,
        help="comma-separated batch sizes: groups (pairs) registered together in one call (default: 1,4 on CPU, "
        "1,32 on CUDA)",
    )
    p.add_argument(
        "--engines",
        default=None,
        help="comma-separated: loop, static, graph (CUDA only) (default: loop,static on CPU, loop,graph on CUDA)",
    )
    p.add_argument("--iterations", type=int, default=500, help="optimisation steps per registration")
    p.add_argument("--similarities", default="ncc,mncc", help="comma-separated: ncc, mncc, gc")
    p.add_argument("--schedule", default="none", choices=("none", "step", "plateau"))
    p.add_argument("--mode", default="independent", choices=("independent", "joint"))
    p.add_argument("--method", default="siddon", choices=("siddon", "trilinear"), help="renderer")
    p.add_argument("--warmup", type=int, default=1, help="untimed registrations first")
    p.add_argument("--repeats", type=int, default=5, help="timed registrations")
    p.add_argument("--seed", type=int, default=0, help="seed of the poses and the starts")
    p.add_argument("--json", default=None, help="JSON output (default runs/register_speed_<device>.json)")
    args = p.parse_args(argv)
    device = measure.resolve_device(args.device)
    cuda = device.type == "cuda"

    def ints(text, what):
        try:
            vals = [int(v) for v in str(text).split(",") if v.strip()]
        except ValueError:
            vals = []
        if not vals or min(vals) < 1:
            p.error(f"{what} must be comma-separated positive integers, got {text!r}")
        return vals

    sizes = ints(args.sizes or ("256" if cuda else "64"), "--sizes")
    groups_list = ints(args.groups or ("1,32" if cuda else "1,4"), "--groups")
    engines = [e.strip() for e in (args.engines or ("loop,graph" if cuda else "loop,static")).split(",") if e.strip()]
    bad = [e for e in engines if e not in ("loop", "static", "graph")]
    if bad or not engines:
        p.error(f"--engines must name loop, static or graph, got {args.engines!r}")
    if "graph" in engines and not cuda:
        p.error("--engines graph needs --device cuda (a CUDA graph); use loop,static on the CPU")
    volume_size = args.volume_size or (256 if cuda else 64)
    t_start = time.perf_counter()
    rows = []
    for size in sizes:
        for sim in [s.strip() for s in args.similarities.split(",") if s.strip()]:
            for groups in groups_list:
                for engine in engines:
                    rows.append(
                        bench(
                            size=size,
                            volume_size=volume_size,
                            views=args.views,
                            groups=groups,
                            iterations=args.iterations,
                            similarity=sim,
                            schedule=args.schedule,
                            mode=args.mode,
                            device=device,
                            warmup=args.warmup,
                            repeats=args.repeats,
                            method=args.method,
                            engine=engine,
                            seed=args.seed,
                        )
                    )
                    measure.free_memory(device)
    machine = run_record.machine_info()
    gpu = run_record.gpu_info(device)
    where = gpu["name"] if gpu else f"{machine.get('cpu_model')} ({torch.get_num_threads()} torch threads)"
    headers = [
        "size",
        "similarity",
        "pairs",
        "engine",
        f"{args.iterations} iterations: median (min-max)",
        "ms / iteration",
        "pairs/s",
        "host ms / iteration",
        "device ms / iteration",
        "capture",
        "mTRE after (mm, median)",
    ]

    def opt(v, fmt):
        return "-" if v is None else format(v, fmt)

    table_rows = [
        [
            f"{r['image_size']}²",
            r["similarity"],
            str(r["groups"]),
            r["engine"] if len(r["engine"]) < 24 else r["engine"][:21] + "...",
            f"{run_record.fmt_ms(r['median_ms'])} ({run_record.fmt_ms(r['min_ms'])}-{run_record.fmt_ms(r['max_ms'])})",
            f"{r['ms_per_iteration']:.3f}",
            f"{r['pairs_per_s']:.2f}",
            opt(r["host_ms_per_iteration"], ".3f"),
            opt(r["device_ms_per_iteration"], ".3f"),
            run_record.fmt_ms(r["capture_ms_median"]),
            f"{sorted(r['mtre_final_mm'])[len(r['mtre_final_mm']) // 2]:.2f}",
        ]
        for r in rows
    ]
    table = run_record.format_table(headers, table_rows)
    goals = targets(rows, cuda)
    goal_table = run_record.format_table(
        ["target", "measured", "goal", "verdict"], [[t["target"], t["measured"] or "-", t["goal"], t["verdict"]] for t in goals]
    )
    print(
        f"mvreg fine registration on {where}, phantom {volume_size}³, {args.views} views per pair, {args.mode}, "
        f"schedule {args.schedule}, {args.method}"
    )
    print(table)
    print()
    print(goal_table)
    out = args.json or str(run_record.REPO_ROOT / "runs" / f"register_speed_{device.type}.json")
    path = run_record.write_run_record(
        out, schema=SCHEMA, t_start=t_start, device=device, machine=machine, gpu=gpu, args=args, rows=rows,
        table=table + "\n\n" + goal_table,
    )
    record = json.loads(Path(path).read_text())
    record["targets"] = goals
    run_record.write_json(path, record)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
