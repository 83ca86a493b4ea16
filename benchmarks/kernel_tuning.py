"""Compare warp_drr launch settings on one workload: lane mapping, CUDA block size, volume storage dtype.

    python benchmarks/kernel_tuning.py --device cuda --json tuning.json

Prints a table (median [min-max] ms per forward and forward+backward call, GPU-synchronised) and writes JSON.
The workload is a volume of the chest CT's shape and spacing (512 x 512 x 133, 0.703 x 0.703 x 2.5 mm) made in
code, seen in an AP view at sdd 1020 mm; Siddon's cost depends on the geometry, not the values.
"""

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))

import _measure as measure
import _record as run_record

import warp_drr


def chest_like_volume(device, dtype, seed=0):
    gen = torch.Generator().manual_seed(seed)
    shape, spacing = (512, 512, 133), (0.703, 0.703, 2.5)
    vol = (torch.rand(shape, generator=gen) * 0.02).to(device=device, dtype=dtype)
    affine = torch.diag(torch.tensor([*spacing, 1.0], dtype=torch.float64))
    affine[:3, 3] = -torch.tensor([(n - 1) * s / 2 for n, s in zip(shape, spacing)], dtype=torch.float64)
    return vol, affine


def ap_poses(batch, device, sdr=510.0):
    """Camera z along world +y (anterior -> posterior), rows along world -z, columns along world +x."""
    T = torch.eye(4, device=device).repeat(batch, 1, 1)
    T[:, :3, :3] = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]], device=device)
    T[:, 1, 3] = -sdr
    T[:, 0, 3] = torch.linspace(-5.0, 5.0, batch, device=device)  # distinct poses
    return T


def run(args):
    device = measure.resolve_device(args.device)
    rows = []
    for dtype_name in args.dtypes.split(","):
        vol, affine = chest_like_volume(device, getattr(torch, dtype_name))
        for method in args.methods.split(","):
            for size, batch in [tuple(int(x) for x in cfg.split("x")) for cfg in args.configs.split(",")]:
                det = warp_drr.Detector.from_fov(size, args.fov, 1020.0)
                drr = warp_drr.DRR(vol, affine, det, method=method, check=False,
                                   samples_per_voxel=args.samples_per_voxel)
                T = ap_poses(batch, device)
                for lanes in args.lanes.split(","):
                    for block in [int(b) for b in args.blocks.split(",")]:
                        row = dict(dtype=dtype_name, method=method, size=size, batch=batch, lanes=lanes,
                                   block=block)
                        lane_map = lanes == "adaptive"
                        with warp_drr.settings.override(adaptive_lanes=lane_map, cuda_block_dim=block):
                            row.update(_timings(drr, affine, T, device, args))
                        rows.append(row)
                        print(_line(row), flush=True)
    return dict(machine=run_record.machine_info(), gpu=run_record.gpu_info(device), git=run_record.git_info(),
                versions=run_record.package_versions(["torch", "warp-lang"]), rows=rows)


def _timings(drr, affine, T, device, args) -> dict:
    """Forward, forward + backward and project() of one module, under the settings in force."""

    def forward():
        with torch.no_grad():
            return drr(T)

    def forward_backward():
        pose = T.clone().requires_grad_()
        drr(pose).mean().backward()
        return pose.grad

    row = {"forward": measure.time_fn(forward, device, repeats=args.repeats, warmup=2),
           "forward+backward": measure.time_fn(forward_backward, device, repeats=args.repeats, warmup=2)}
    # project() on the same rays, explicit, in DiffDRR's (B, H*W, 3) layout, with the launch's locality
    # ordering on and off.
    batch = T.shape[0]
    sources, targets = drr.rays(T)
    sources, targets = sources.reshape(batch, 1, 3), targets.reshape(batch, -1, 3)

    volume = drr.volume

    def project():
        with torch.no_grad():
            return warp_drr.project(volume, affine, sources, targets, check=False)

    row["project"] = {}
    for order in args.orders.split(","):
        with warp_drr.settings.override(order_rays={"on": "always", "off": "never"}[order]):
            row["project"][order] = measure.time_fn(project, device, repeats=args.repeats, warmup=2)
    return row


def _line(row):
    f, b = row["forward"], row["forward+backward"]
    return (f"{row['dtype']:8s} {row['method']:9s} {row['size']:5d}² B{row['batch']:<3d} {row['lanes']:9s} "
            f"block {row['block']:4d}  fwd {f['median_ms']:9.3f} ms [{f['min_ms']:.3f}-{f['max_ms']:.3f}]  "
            f"fwd+bwd {b['median_ms']:9.3f} ms [{b['min_ms']:.3f}-{b['max_ms']:.3f}]"
            + "".join(f"  project(order {k}) {v['median_ms']:9.3f} ms" for k, v in row.get("project", {}).items()))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default=None, help="cpu or cuda (default: cuda when available)")
    p.add_argument("--methods", default="siddon,trilinear")
    p.add_argument("--dtypes", default="float32,float16", help="volume storage dtypes")
    p.add_argument("--configs", default="256x8", help="detector size x batch, comma list, e.g. 256x8,512x8")
    p.add_argument("--lanes", default="adaptive,rowmajor", help="lane mappings to compare")
    p.add_argument("--blocks", default="128,256", help="CUDA block sizes to compare")
    p.add_argument("--orders", default="on,off", help="project() locality ordering of rays to compare")
    p.add_argument("--samples-per-voxel", type=float, default=1.0)
    p.add_argument("--fov", type=float, default=512.0, help="detector side, mm")
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--json", default=None, help="write the results here")
    args = p.parse_args(argv)
    result = run(args)
    if args.json:
        run_record.write_json(args.json, result)
    return result


if __name__ == "__main__":
    main()
