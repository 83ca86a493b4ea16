"""Where the renderer reads its volume from: the array (the tensor) against a Warp 3D texture, per method, size,
batch and thread mapping; and ``trilinear_texture`` (the texture's hardware filter) beside exact trilinear.

Each row times the ``DRR`` module on a batch of distinct poses (the AP view of drr_speed.py, turned and shifted per
pose) of a volume of DiffDRR's chest CT's shape made in code (512 × 512 × 133, 0.703 × 0.703 × 2.5 mm; Siddon's
cost depends on the geometry, not the values): the forward under ``torch.no_grad``, and forward + pose backward
(``image.sum().backward()``, the Jacobian path). Every texture row also states its image's largest difference from
the array's (relative to the image's maximum): 0 for Siddon and exact trilinear, the hardware filter's error for
``trilinear_texture``. Warm-up calls first (Warp's compile, the texture's creation), then ``--repeats`` calls each
bracketed by a device synchronisation; the median is reported (docs/warp_drr.md, "Volume reads").

    python benchmarks/volume_reads.py --device cuda
    python benchmarks/volume_reads.py --device cuda --methods siddon --sizes 256,512 --batches 8 --tiles 0,8,16
    python benchmarks/volume_reads.py --device cpu --volume-shape 48,48,32 --sizes 32 --batches 2   # a smoke run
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
import numpy as np
import torch
from _renderers import _centre, _hu_to_density, _synthetic_hu, diffdrr_poses, warp_poses

import warp_drr
from warp_drr import settings

SCHEMA = "volume_reads/1"
READS = ("array", "texture")


def _csv(kind):
    return lambda s: [kind(x) for x in s.split(",") if x.strip()]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--device", default=None, help="cpu or cuda (default: cuda when available)")
    p.add_argument("--methods", type=_csv(str), default=["siddon", "trilinear"],
                   help="siddon, trilinear (trilinear adds trilinear_texture rows) (default: both)")
    p.add_argument("--sizes", type=_csv(int), default=[256, 512], help="detector pixels per side (default: 256,512)")
    p.add_argument("--batches", type=_csv(int), default=[1, 8], help="poses per call (default: 1,8)")
    p.add_argument("--dtypes", type=_csv(str), default=["float32", "float16"],
                   help="volume storage dtypes (default: float32,float16)")
    p.add_argument("--tiles", type=_csv(int), default=[0],
                   help="CUDA pixel tiles (0: rows; 8, 16: square tiles) (default: 0)")
    p.add_argument("--volume-shape", type=_csv(int), default=[512, 512, 133], help="X,Y,Z (default: 512,512,133)")
    p.add_argument("--volume-spacing", type=_csv(float), default=[0.703125, 0.703125, 2.5],
                   help="voxel spacing, mm (default: 0.703125,0.703125,2.5)")
    p.add_argument("--repeats", type=int, default=20, help="timed calls per row (default: 20)")
    p.add_argument("--warmup", type=int, default=3, help="untimed calls first (default: 3)")
    p.add_argument("--seed", type=int, default=0, help="seed of the phantom and the poses (default: 0)")
    p.add_argument("--json", default=None, help="output JSON (default: runs/volume_reads_<device>.json)")
    return p


def _variants(method: str) -> list[tuple[str, str]]:
    """(method the module renders, volume_reads) pairs timed for ``method``."""
    rows = [(method, reads) for reads in READS]
    if method == "trilinear":
        rows.append(("trilinear_texture", "texture"))
    return rows


def _row(drr, T, device, args, **key) -> tuple[dict, torch.Tensor]:
    row = dict(key)
    with settings.override(volume_reads=key["reads"], cuda_pixel_tile=key["tile"]):
        with torch.no_grad():
            fwd = measure.time_fn(lambda: drr(T), device, repeats=args.repeats, warmup=args.warmup)
            image = drr(T).float()
        pose = T.clone().requires_grad_()

        def forward_backward():
            drr(pose).sum().backward()

        both = measure.time_fn(forward_backward, device, repeats=args.repeats, warmup=args.warmup)
    row["forward_ms"], row["forward_backward_ms"] = fwd["median_ms"], both["median_ms"]
    row["forward_times_ms"], row["forward_backward_times_ms"] = fwd["times_ms"], both["times_ms"]
    return row, image


def run(args) -> list[dict]:
    device = measure.resolve_device(args.device)
    shape, spacing = tuple(args.volume_shape), tuple(args.volume_spacing)
    density = _hu_to_density(_synthetic_hu(shape, spacing, args.seed))
    affine = torch.as_tensor(_centre(np.diag([*spacing, 1.0]), shape))
    rows = []
    for method in args.methods:
        for size in args.sizes:
            # the detector spans 512 mm at every size, as drr_speed.py's does
            det = warp_drr.Detector(size, size, 1020.0, 512.0 / size, 512.0 / size)
            for batch in args.batches:
                E = diffdrr_poses(batch, 510.0, args.seed, 20.0, 10.0)
                T = torch.as_tensor(warp_poses(E), dtype=torch.float32, device=device)
                for dtype in args.dtypes:
                    volume = density.to(device=device, dtype=getattr(torch, dtype))
                    for tile in args.tiles if device.type == "cuda" else [0]:
                        reference = None
                        for render_method, reads in _variants(method):
                            drr = warp_drr.DRR(volume, affine, det, method=render_method, check=False)
                            key = {"method": render_method, "size": size, "batch": batch, "dtype": dtype,
                                   "tile": tile, "reads": reads}
                            try:
                                row, image = _row(drr, T, device, args, **key)
                            except Exception as exc:  # noqa: BLE001  (recorded, not raised: the other rows run)
                                row, image = {**key, "error": f"{type(exc).__name__}: {exc}"[:300]}, None
                            if reads == "array":
                                reference = image
                            elif image is not None and reference is not None:
                                row["max_rel_diff_vs_array"] = float(
                                    (image - reference).abs().max() / reference.abs().max().clamp_min(1e-30))
                            rows.append(row)
                            print(_line(row), flush=True)
                            del drr
    return rows


def _line(row: dict) -> str:
    head = f"{row['method']:<17} {row['size']}² B{row['batch']:<2} {row['dtype']:<7} tile {row['tile']:<2} " \
           f"{row['reads']:<7}"
    if "error" in row:
        return f"{head} error: {row['error']}"
    return f"{head} forward {run_record.fmt_ms(row['forward_ms'])}, forward + backward " \
           f"{run_record.fmt_ms(row['forward_backward_ms'])}"


def table(rows: list[dict]) -> str:
    """One line per (method, size, batch, dtype, tile): array, texture and the texture's ratio."""
    out, seen = [], {}
    for r in rows:
        seen.setdefault((r["method"].replace("_texture", ""), r["size"], r["batch"], r["dtype"], r["tile"]), []).append(r)
    for (method, size, batch, dtype, tile), group in seen.items():
        by = {(r["method"], r["reads"]): r for r in group}
        array = by.get((method, "array"), {})
        for (m, reads), r in by.items():
            if reads == "array":
                continue
            a_f, t_f = array.get("forward_ms"), r.get("forward_ms")
            a_b, t_b = array.get("forward_backward_ms"), r.get("forward_backward_ms")
            out.append([m, f"{size}²", str(batch), dtype, str(tile), run_record.fmt_ms(a_f), run_record.fmt_ms(t_f),
                        f"{t_f / a_f:.2f}" if a_f and t_f else "-", run_record.fmt_ms(a_b), run_record.fmt_ms(t_b),
                        f"{t_b / a_b:.2f}" if a_b and t_b else "-",
                        f"{r['max_rel_diff_vs_array']:.1e}" if "max_rel_diff_vs_array" in r else r.get("error", "-")])
    headers = ["method", "size", "batch", "dtype", "tile", "fwd array", "fwd texture", "texture/array",
               "fwd+bwd array", "fwd+bwd texture", "texture/array", "image vs array"]
    return run_record.format_table(headers, out, "l" + "r" * 10 + "l")


def main(argv=None) -> dict:
    args = build_parser().parse_args(argv)
    t_start = time.perf_counter()
    device = measure.resolve_device(args.device)
    rows = run(args)
    text = table(rows)
    gpu = run_record.gpu_info(device)
    print(f"\nvolume reads on {gpu['name'] if gpu else 'CPU'}, volume {tuple(args.volume_shape)} "
          "(a synthetic chest-like phantom); texture/array > 1: the texture is slower")
    print(text)
    path = Path(args.json or f"runs/volume_reads_{device.type}.json")
    run_record.write_run_record(path, schema=SCHEMA, t_start=t_start, device=device,
                                machine=run_record.machine_info(), gpu=gpu, args=args, rows=rows, table=text)
    print(f"wrote {path}")
    return {"rows": rows, "table": text}


if __name__ == "__main__":
    main()
