"""The ``python -m mvreg.simulate`` command line: simulated views of a CT at sampled poses, for
``python -m mvreg.register`` (docs/registration.md)."""

from __future__ import annotations

import argparse
import sys
from dataclasses import asdict
from pathlib import Path

import torch

from ..degrade import Degradation
from .._cli import HelpFormatter, add_device_option
from ..files.atomic import save_npy_atomic, save_png16_atomic, write_json_atomic
from ..files.geometry import detector_dict
from .xrays import sample_views, simulate_images

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m mvreg.simulate",
        description="Simulate degraded X-rays of a CT at sampled poses (the training distribution), and write "
        "the images, their detector and the true poses for python -m mvreg.register.",
        formatter_class=HelpFormatter,
    )
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument(
        "--checkpoint",
        metavar="PT",
        help="take the CT, detector and pose distribution from a mvreg.train checkpoint (default: the phantom)",
    )
    p.add_argument(
        "--volume",
        metavar="PATH",
        help="with --checkpoint: the CT it was trained on, found elsewhere (default: the path the checkpoint "
        "records, or the same path relative to the checkpoint's folder)",
    )
    p.add_argument(
        "--landmarks", metavar="PATH", help="with --checkpoint: its landmarks file, found elsewhere"
    )
    p.add_argument("--size", type=int, default=64, help="detector pixels per side (without --checkpoint)")
    p.add_argument(
        "--phantom-shape", type=int, default=64, help="phantom voxels per side (without --checkpoint)"
    )
    p.add_argument("--views", type=int, default=2, help="views of one sample (its twists as in training)")
    p.add_argument("--seed", type=int, default=0, help="pose and noise seed")
    p.add_argument(
        "--photons", type=float, default=Degradation.photons, help="photons per pixel (0: no noise)"
    )
    p.add_argument(
        "--blur", type=float, default=Degradation.blur_sigma, help="detector blur sigma, px (0: none)"
    )
    p.add_argument("--clean", action="store_true", help="no degradation at all")
    p.add_argument("--png", action="store_true", help="also write 16-bit PNGs")
    add_device_option(p, default="cpu")
    return p


def main(argv: list[str] | None = None) -> int:
    from .. import training_config as C
    from ..files.checkpoints import load_checkpoint
    from ..scene import build_scene_from_config

    args = build_parser().parse_args(argv)
    try:
        from .._cli import parse_device

        device = parse_device(args.device)
        if args.checkpoint:
            cfg = load_checkpoint(args.checkpoint, volume=args.volume, landmarks=args.landmarks)["config"]
        elif args.volume is not None or args.landmarks is not None:
            raise ValueError("--volume and --landmarks point a --checkpoint at its files: give --checkpoint too")
        else:
            cfg = C.preset("cpu")
            cfg.detector.size = args.size
            cfg.data.phantom_shape = (args.phantom_shape,) * 3
            cfg.sampling.views = args.views
            cfg.validate()
        if cfg.sampling.mode == "fixed" and args.views != 2:
            raise ValueError("a fixed-view (PA + LAT) checkpoint simulates exactly 2 views")
        scene = build_scene_from_config(cfg, device)
        deg = (
            Degradation.none()
            if args.clean
            else Degradation(photons=args.photons or None, blur_sigma=args.blur or None)
        )
        import warp_drr

        gen = torch.Generator().manual_seed(args.seed)
        eps, T = sample_views(scene, cfg.sampling, 1, args.views, gen)
        # physical attenuation (bone x 1) through the degradations, rendered as the scene renders
        images = simulate_images(scene, T, deg, generator=gen, method=scene.drr.method)[0]
        T = T[0]
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        files = []
        for i in range(args.views):
            f = out / f"view{i}.npy"
            save_npy_atomic(f, images[i, 0].cpu().numpy())
            files.append(f.name)
            if args.png:
                save_png16_atomic(out / f"view{i}.png", images[i, 0])
        write_json_atomic(out / "detector.json", detector_dict(scene.detector))
        write_json_atomic(
            out / "truth.json",
            {
                "format": "mvreg-poses-v1",
                "ct": scene.source,
                "images": files,
                "T_world_from_cam": T.cpu().tolist(),
                "twists": eps[0].tolist(),
                "degradation": asdict(deg),
                # what the X-rays integrate, so that mvreg.register renders matching DRRs by itself
                "physics": {
                    "intensity": "mu",
                    "bone_multiplier": 1.0,
                    "mu_water_per_mm": warp_drr.MU_WATER_70KEV,
                    "method": scene.drr.method,
                },
            },
        )
    except (FileNotFoundError, ValueError, ImportError) as exc:
        print(f"mvreg.simulate: error: {exc}", file=sys.stderr)
        return 2
    print(f"mvreg.simulate: wrote {args.views} views of {scene.source} to {out} (truth.json, detector.json)")
    return 0

