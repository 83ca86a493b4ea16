"""The ``python -m mvreg.train`` command line: options, ``--set`` and config-file overrides, then
:func:`mvreg.train.train`."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from .. import training_config as C
from .._cli import HelpFormatter, quiet_warp_on_cpu
from .loop import train
from .resume import apply_overrides_and_epochs

__all__ = ["build_parser", "config_from_args", "main"]


# ----------------------------------------------------------------------------------------------------------
# command line
# ----------------------------------------------------------------------------------------------------------

# CLI option → (section, key). Options are parsed with SUPPRESS defaults so only the given ones override.
_CLI_FIELDS = {
    "out": ("train", "out"),
    "steps": ("train", "steps"),
    "steps_per_epoch": ("train", "steps_per_epoch"),
    "batch_size": ("train", "batch_size"),
    "views": ("sampling", "views"),
    "mode": ("sampling", "mode"),
    "specimen": ("data", "specimen"),
    "device": ("train", "device"),
    "volume": ("data", "volume"),
    "landmarks": ("data", "landmarks"),
    "mask": ("data", "mask"),
    "labels": ("data", "labels"),
    "world": ("data", "world"),
    "image_size": ("detector", "size"),
    "lr": ("optim", "lr"),
    "seed": ("train", "seed"),
    "amp": ("train", "amp"),
    "val_samples": ("train", "val_samples"),
    "log_every": ("train", "log_every"),
    "ckpt_every": ("train", "ckpt_every"),
    "threads": ("train", "threads"),
    "step_mode": ("train", "step_mode"),
    "channels_last": ("train", "channels_last"),
}


def _per_preset(section: str, key: str) -> str:
    """A field's value under each preset, e.g. ``"cpu 800, gpu 25,000"`` (the defaults --help states)."""
    values = {name: getattr(getattr(C.preset(name), section), key) for name in sorted(C.PRESETS)}
    return ", ".join(f"{name} {value:,}" for name, value in values.items())


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m mvreg.train",
        description=(
            "Train the multi-view (cross-view constrained) pose regressor on DRRs rendered on the fly. Without "
            "arguments: the built-in pelvis phantom, CPU preset (< 10 min on 2 cores), output in runs/mvreg. "
            "Precedence: --preset < --config file < options. Under torchrun --nproc_per_node K it trains with "
            "DistributedDataParallel (NCCL on GPU, gloo on CPU); --batch-size is per process."
        ),
        formatter_class=HelpFormatter,
        argument_default=argparse.SUPPRESS,
    )
    S = argparse.SUPPRESS
    p.add_argument(
        "--config", metavar="FILE", help="TOML, YAML or JSON config (sections as in docs/training.md)"
    )
    p.add_argument(
        "--preset",
        choices=sorted(C.PRESETS),
        default=S,
        help="starting point: 'cpu' (default; 64² DRRs of a 64³ phantom, 800 steps) or 'gpu' (the paper's scale: "
        "256² DRRs, 256³ phantom, batch 8 pairs, 25,000 steps = 400,000 DRRs)",
    )
    p.add_argument(
        "--out",
        metavar="DIR",
        help="output directory: checkpoints, logs, resolved config (default runs/mvreg)",
    )
    p.add_argument(
        "--steps",
        type=int,
        metavar="N",
        help=f"total optimisation steps (default per preset: {_per_preset('train', 'steps')}; "
        f"{C.DIFFPOSE_STEP_FACTOR} × that with --single-view diffpose)",
    )
    p.add_argument(
        "--epochs", type=int, metavar="N", help="total epochs (sets --steps to N × steps per epoch)"
    )
    p.add_argument("--steps-per-epoch", type=int, metavar="N", help="steps between validations")
    p.add_argument(
        "--batch-size",
        type=int,
        metavar="B",
        help="multi-view samples per step and process "
        f"(default per preset: {_per_preset('train', 'batch_size')})",
    )
    p.add_argument(
        "--views", type=int, metavar="N", help="views per sample (the paper: 2; the cross term needs >= 2)"
    )
    p.add_argument(
        "--mode",
        choices=("temporal", "fixed"),
        help="'temporal': views near one reference tied by sampled twists (the paper's 3B); 'fixed': PA + LAT "
        "views rotated by sampling.fixed_theta about the patient's long axis, one shared patient pose (3C)",
    )
    p.add_argument("--device", metavar="DEV", help="'auto' (CUDA if available), 'cpu', 'cuda' or 'cuda:K'")
    p.add_argument(
        "--volume",
        metavar="PATH",
        help="CT in HU to train on instead of the built-in phantom: NIfTI; with the formats extra a DICOM series "
        "folder, NRRD, MHA / MHD; or a DeepFluoro .h5 file with --specimen",
    )
    p.add_argument(
        "--specimen",
        metavar="ID",
        help="with --volume a DeepFluoro .h5 file: the specimen, paper number 1-6 or group name (17-1882)",
    )
    p.add_argument(
        "--landmarks",
        metavar="PATH",
        help="landmarks for validation mTRE, world mm: CSV 'name,x,y,z', JSON, or 3D Slicer markups "
        "(.mrk.json, .fcsv; LPS or RAS as the file states)",
    )
    p.add_argument("--mask", metavar="SEG", help="a label volume (integer labels) on the CT's voxel grid: the DRRs render only the structures --labels names")
    p.add_argument(
        "--labels", metavar="K,K,...", help="with --mask: the labels to render, e.g. 1,2 (default: every nonzero one)"
    )
    p.add_argument("--world", choices=("RAS", "LPS"), help="world axes of the CT (for the PA reference view)")
    p.add_argument(
        "--image-size",
        type=int,
        metavar="PX",
        help="DRR / network input size in pixels, square "
        f"(default per preset: {_per_preset('detector', 'size')})",
    )
    p.add_argument("--lr", type=float, help="peak Adam learning rate (the paper: 1e-3)")
    p.add_argument("--seed", type=int, help="seed of the model initialisation and the training samples")
    p.add_argument(
        "--single-view",
        nargs="?",
        const="diffpose",
        choices=C.SINGLE_VIEW_RECIPES,
        help="train a single-view baseline: diffpose (the default: DiffPose's recipe, one view per sample, its "
        "heads and DRR budget) or ablation (ours without the cross-view term)",
    )
    p.add_argument(
        "--amp", action="store_const", const=True, help="bfloat16 autocast for the network (CUDA only)"
    )
    p.add_argument(
        "--step-mode",
        choices=C.STEP_MODES,
        help="how a training step runs: 'graph' (CUDA: captured once as a CUDA graph, then replayed), 'eager' "
        "(op by op) or 'auto' (the default: graph on one CUDA process, eager otherwise; a failed capture falls "
        "back to eager with one line saying why)",
    )
    p.add_argument(
        "--channels-last",
        action="store_const",
        const=True,
        help="channels-last memory order for the network (CUDA only)",
    )
    p.add_argument(
        "--val-samples", type=int, metavar="N", help="held-out multi-view samples validated every epoch"
    )
    p.add_argument("--log-every", type=int, metavar="N", help="progress line every N steps")
    p.add_argument(
        "--ckpt-every", type=int, metavar="N", help="checkpoint every N steps (and always at the end)"
    )
    p.add_argument("--threads", type=int, metavar="N", help="torch CPU threads (0 = torch's default)")
    p.add_argument(
        "--set",
        action="append",
        metavar="SECTION.KEY=VALUE",
        default=S,
        help="override any config field, e.g. --set loss.gamma=0.02 --set sampling.rot_std=0.1,0.05,0.1 (repeatable)",
    )
    p.add_argument(
        "--resume",
        nargs="?",
        const="auto",
        metavar="CKPT",
        help="continue exactly from a checkpoint (default OUT/last.pt); only --steps, --out, --device, --log-every, "
        "--ckpt-every, --threads, --step-mode and --channels-last may change",
    )
    p.add_argument(
        "--stop-after",
        type=int,
        metavar="N",
        help="checkpoint and stop after N steps in this session (for time-limited jobs; continue with --resume)",
    )
    p.add_argument(
        "--time-budget",
        type=float,
        metavar="S",
        help="wall-clock budget of this session in seconds, setup included: training stops early enough to "
        "validate and write last.pt and model.pt inside it, and summary.json records that the budget ended "
        "the run (continue with --resume)",
    )
    p.add_argument(
        "--print-config", action="store_const", const=True, help="print the resolved config as TOML and exit"
    )
    return p


def _parse_set(items: list[str]) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for item in items:
        key, sep, value = item.partition("=")
        section, dot, name = key.strip().partition(".")
        if not sep or not dot or not name:
            raise C.ConfigError(f"--set expects SECTION.KEY=VALUE, got {item!r}")
        out.setdefault(section, {})[name] = value.strip()
    return out


def _cli_overrides(args: argparse.Namespace) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    given = vars(args)
    for opt, (section, key) in _CLI_FIELDS.items():
        if opt in given:
            out.setdefault(section, {})[key] = given[opt]
    if "epochs" in given:
        out.setdefault("train", {})["__epochs__"] = given["epochs"]
    for section, table in _parse_set(given.get("set", [])).items():
        for k, v in table.items():
            out.setdefault(section, {})[k] = v
    return out


def config_from_args(args: argparse.Namespace) -> C.Config:
    """Resolve preset < config file < options into a validated :class:`~mvreg.training_config.Config`."""
    given = vars(args)
    file_data = C.load_config_file(given["config"]) if "config" in given else {}
    name = given.get("preset", file_data.get("preset", "cpu"))
    cfg = C.preset(name)
    if "single_view" in given:
        C.apply_single_view_recipe(cfg, given["single_view"])
    if file_data:
        C.apply_overrides(cfg, file_data, source=str(given["config"]))
    apply_overrides_and_epochs(cfg, _cli_overrides(args), source="command line")
    return cfg.validate()


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    given = vars(args)
    try:
        if "stop_after" in given and given["stop_after"] < 1:
            raise C.ConfigError(f"--stop-after must be >= 1, got {given['stop_after']}")
        cfg = config_from_args(args)
        if given.get("print_config"):
            print(C.dump_toml(cfg))
            return 0
        quiet_warp_on_cpu(cfg.train.device)
        file_data = C.load_config_file(given["config"]) if "config" in given else {}
        summary = train(
            cfg,
            resume=given.get("resume"),
            stop_after=given.get("stop_after"),
            time_budget=given.get("time_budget"),
            overrides=_cli_overrides(args),
            file_data=file_data,
        )
    except (C.ConfigError, FileNotFoundError, ValueError) as exc:
        print(f"mvreg.train: error: {exc}", file=sys.stderr)
        return 2
    except FloatingPointError as exc:  # a diverged run; its last checkpoint is still on disk
        print(f"mvreg.train: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("mvreg.train: interrupted", file=sys.stderr)
        return 130
    return 130 if summary["interrupted"] and given.get("stop_after") is None else 0

