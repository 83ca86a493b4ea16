"""``python -m mvreg.train``: train the multi-view pose regressor on DRRs rendered on the fly (paper §3B).

With no arguments it trains on the built-in pelvis phantom with the CPU preset (under 10 minutes on 2 cores)
and writes checkpoints, logs and the resolved config to ``runs/mvreg``. ``--preset gpu`` is the paper's scale.
Under ``torchrun --nproc_per_node K`` the same command trains with DistributedDataParallel (NCCL on GPUs,
gloo on CPU); every process renders its own samples. See docs/training.md.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import signal
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch

from . import config as C
from . import metrics as M
from .io.atomic import save_atomic, write_text_atomic
from .io.checkpoints import CHECKPOINT_FORMAT, MODEL_FORMAT, load_training_state
from .losses import LossWeights, multiview_loss, ncc
from .model import PoseRegressor
from .sampling import sample_twists

__all__ = [
    "build_parser",
    "config_from_args",
    "lr_factor",
    "main",
    "save_atomic",
    "step_seed",
    "train",
    "training_step",
    "validate",
]


# ----------------------------------------------------------------------------------------------------------
# small pure helpers
# ----------------------------------------------------------------------------------------------------------


def lr_factor(step: int, total: int, warmup: int, final_ratio: float) -> float:
    """Learning-rate multiplier at 0-based ``step``: linear warm-up over ``warmup`` steps to 1, then cosine
    decay to ``final_ratio`` at the last step (``total − 1``)."""
    if warmup > 0 and step < warmup:
        return (step + 1) / warmup
    span = max(total - warmup - 1, 1)
    progress = min(max(step - warmup, 0) / span, 1.0)
    return final_ratio + (1 - final_ratio) * 0.5 * (1 + math.cos(math.pi * progress))


def step_seed(seed: int, rank: int, step: int) -> int:
    """A 63-bit seed for (run seed, process rank, step) — a splitmix64 hash.

    Seeding every step's sampling from its index (instead of carrying a generator) makes ``--resume`` exact by
    construction and lets every process stop and checkpoint without exchanging random states.
    """
    mask = (1 << 64) - 1
    x = (seed * 0x9E3779B97F4A7C15 + rank * 0xBF58476D1CE4E5B9 + step * 0x94D049BB133111EB + 1) & mask
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & mask
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & mask
    return (x ^ (x >> 31)) >> 1


def _fmt_time(seconds: float) -> str:
    seconds = max(0, int(seconds))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}h{m:02d}m" if h else f"{m}m{s:02d}s"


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
    "world": ("data", "world"),
    "image_size": ("detector", "size"),
    "lr": ("optim", "lr"),
    "seed": ("train", "seed"),
    "amp": ("train", "amp"),
    "val_samples": ("train", "val_samples"),
    "log_every": ("train", "log_every"),
    "ckpt_every": ("train", "ckpt_every"),
    "threads": ("train", "threads"),
}

# What a resumed run may change; everything else must match the checkpoint's configuration.
_RESUME_MUTABLE = {("train", k) for k in ("steps", "out", "device", "log_every", "ckpt_every", "threads")}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m mvreg.train",
        description=(
            "Train the multi-view (cross-view constrained) pose regressor on DRRs rendered on the fly. Without "
            "arguments: the built-in pelvis phantom, CPU preset (< 10 min on 2 cores), output in runs/mvreg. "
            "Precedence: --preset < --config file < options. Under torchrun --nproc_per_node K it trains with "
            "DistributedDataParallel (NCCL on GPU, gloo on CPU); --batch-size is per process."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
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
    p.add_argument("--steps", type=int, metavar="N", help="total optimisation steps")
    p.add_argument(
        "--epochs", type=int, metavar="N", help="total epochs (sets --steps to N × steps per epoch)"
    )
    p.add_argument("--steps-per-epoch", type=int, metavar="N", help="steps between validations")
    p.add_argument("--batch-size", type=int, metavar="B", help="multi-view samples per step and process")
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
        help="landmarks for validation mTRE: CSV 'name,x,y,z' or JSON, world mm",
    )
    p.add_argument("--world", choices=("RAS", "LPS"), help="world axes of the CT (for the PA reference view)")
    p.add_argument("--image-size", type=int, metavar="PX", help="DRR / network input size in pixels (square)")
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
        "--ckpt-every and --threads may change",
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


def _apply(cfg: C.Config, overrides: dict[str, dict[str, Any]], source: str) -> C.Config:
    overrides = {s: dict(t) for s, t in overrides.items()}
    epochs = overrides.get("train", {}).pop("__epochs__", None)
    C.apply_overrides(cfg, overrides, source=source)
    if epochs is not None:
        n = epochs
        if not (isinstance(n, int) and n >= 1):
            raise C.ConfigError(f"--epochs must be a positive integer, got {n!r}")
        cfg.train.steps = n * cfg.train.steps_per_epoch
    return cfg


def config_from_args(args: argparse.Namespace) -> C.Config:
    """Resolve preset < config file < options into a validated :class:`~mvreg.config.Config`."""
    given = vars(args)
    file_data = C.load_config_file(given["config"]) if "config" in given else {}
    name = given.get("preset", file_data.get("preset", "cpu"))
    cfg = C.preset(name)
    if "single_view" in given:
        C.apply_single_view_recipe(cfg, given["single_view"])
    if file_data:
        C.apply_overrides(cfg, file_data, source=str(given["config"]))
    _apply(cfg, _cli_overrides(args), source="command line")
    return cfg.validate()


# ----------------------------------------------------------------------------------------------------------
# distributed setup
# ----------------------------------------------------------------------------------------------------------


@dataclass
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    enabled: bool = False

    @property
    def main(self) -> bool:
        return self.rank == 0


def _setup_distributed(device_opt: str) -> tuple[Dist, torch.device]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if device_opt == "auto":
        kind = "cuda" if torch.cuda.is_available() else "cpu"
    else:
        kind = "cuda" if device_opt.startswith("cuda") else "cpu"
    if kind == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"--device {device_opt} requested but CUDA is not available to torch")
    if world <= 1:
        device = torch.device(device_opt if device_opt not in ("auto",) else kind)
        if device.type == "cuda" and device.index is None:
            device = torch.device("cuda", 0)
        return Dist(), device
    import torch.distributed as dist

    rank = int(os.environ["RANK"])
    local_rank = int(os.environ.get("LOCAL_RANK", rank))
    if kind == "cuda":
        device = torch.device("cuda", local_rank)
        torch.cuda.set_device(device)
        backend = "nccl"
    else:
        device = torch.device("cpu")
        backend = "gloo"
    dist.init_process_group(backend=backend)
    return Dist(rank=rank, world=world, local_rank=local_rank, enabled=True), device


# ----------------------------------------------------------------------------------------------------------
# logging
# ----------------------------------------------------------------------------------------------------------


class RunLog:
    """JSON-lines log of every record, CSV files for train and validation rows, and TensorBoard scalars when
    the ``tensorboard`` package is importable. Only the main process writes."""

    def __init__(self, out: Path, enabled: bool, resume_step: int | None):
        self.enabled = enabled
        self.out = out
        self.tb = None
        if not enabled:
            return
        out.mkdir(parents=True, exist_ok=True)
        self.jsonl = out / "metrics.jsonl"
        self.csv = {"train": out / "train.csv", "val": out / "val.csv"}
        if resume_step is None:
            for p in [self.jsonl, *self.csv.values()]:
                if p.exists():
                    p.unlink()
        else:
            self._truncate(resume_step)
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(out / "tensorboard"))
        except ImportError:  # tensorboard not installed: the JSON / CSV logs are enough
            self.tb = None

    def _truncate(self, step: int) -> None:
        """Drop records after the resumed step, so the logs read as one uninterrupted run."""
        if self.jsonl.exists():
            lines = [ln for ln in self.jsonl.read_text().splitlines() if ln.strip()]
            kept = [ln for ln in lines if json.loads(ln).get("step", 0) <= step]
            write_text_atomic(self.jsonl, "".join(k + "\n" for k in kept))
        for p in self.csv.values():
            if p.exists():
                with p.open(newline="") as f:
                    rows = list(csv.reader(f))
                if rows:
                    head, body = rows[0], rows[1:]
                    si = head.index("step")
                    body = [r for r in body if int(r[si]) <= step]
                    with p.open("w", newline="") as f:
                        csv.writer(f).writerows([head, *body])

    def write(self, kind: str, record: dict[str, Any]) -> None:
        if not self.enabled:
            return
        record = {"kind": kind, **record}
        with self.jsonl.open("a") as f:
            f.write(json.dumps(record) + "\n")
        path = self.csv[kind]
        fields = [k for k in record if k != "kind"]
        new = not path.exists()
        if not new:
            with path.open(newline="") as f:
                header = next(csv.reader(f), None)
            if header is not None:
                fields = header
        with path.open("a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow({k: record.get(k, "") for k in fields})
        if self.tb is not None:
            for k, v in record.items():
                if isinstance(v, (int, float)) and k != "step":
                    self.tb.add_scalar(f"{kind}/{k}", v, record["step"])

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()


def _say(dist_: Dist, *msg: Any) -> None:
    if dist_.main:
        print(*msg, flush=True)


# ----------------------------------------------------------------------------------------------------------
# training pieces
# ----------------------------------------------------------------------------------------------------------


def _noisy(images: torch.Tensor, noise_max: float, generator: torch.Generator) -> torch.Tensor:
    """Add Gaussian noise of std ``U(0, noise_max) × image std`` per image (``(M, 1, H, W)``)."""
    if noise_max <= 0:
        return images
    M = images.shape[0]
    level = torch.rand(M, 1, 1, 1, generator=generator, device=images.device) * noise_max
    std = images.flatten(1).std(1).view(M, 1, 1, 1)
    noise = torch.randn(images.shape, generator=generator, device=images.device, dtype=images.dtype)
    return images + level * std * noise


class _Interrupt:
    """SIGINT / SIGTERM set a flag that the loop checks between steps (a checkpoint is then written); a second
    signal interrupts at once."""

    def __init__(self):
        self.flag = False
        self._old = {}

    def __enter__(self):
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._old[sig] = signal.signal(sig, self._handle)
            except ValueError:  # not the main thread: leave the default handlers
                pass
        return self

    def _handle(self, signum, frame):
        if self.flag:
            raise KeyboardInterrupt
        self.flag = True
        print(
            f"\n[mvreg.train] received signal {signum}: finishing this step, writing a checkpoint, stopping "
            "(send it again to stop at once)",
            file=sys.stderr,
            flush=True,
        )

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old)
        return False


def _validation_set(cfg: C.Config, scene, dist_: Dist):
    """The fixed held-out samples (same on every process, independent of the training seed) and this
    process's shard of them, with its target images rendered once at the validation contrast."""
    dist_cfg = cfg.sampling.distribution()
    gen = torch.Generator().manual_seed(cfg.train.val_seed)
    eps = sample_twists(
        cfg.train.val_samples, cfg.sampling.views, dist_cfg, generator=gen, dtype=torch.float32
    )
    idx = list(range(dist_.rank, cfg.train.val_samples, dist_.world))
    eps_shard = eps[idx].to(scene.device)
    scene.set_contrast(cfg.data.val_bone_multiplier)
    B, N, H = eps_shard.shape[0], cfg.sampling.views, cfg.detector.size
    images = torch.empty(B, N, 1, H, H, device=scene.device)
    with torch.no_grad():
        for start in range(0, B, 16):
            chunk = eps_shard[start : start + 16]
            rendered = scene.render(scene.poses(chunk).reshape(-1, 4, 4))
            images[start : start + chunk.shape[0]] = rendered.reshape(chunk.shape[0], N, 1, H, H)
    return idx, eps_shard, images


@torch.no_grad()
def validate(model: torch.nn.Module, scene, cfg: C.Config, val, dist_: Dist) -> dict[str, float]:
    """Single-inference errors on the held-out samples: 3D mTRE (mean and median, mm), rotation (deg) and
    translation (mm) errors, mRPE on the detector (mm), and NCC between each target image and the render at
    its predicted pose. Every view counts once. Gathered over processes."""
    idx, eps, images = val
    # The plain module, not the DDP wrapper: shards may differ in size, and a DDP forward can hold a collective.
    model = _unwrap(model)
    was_training = model.training
    model.eval()
    scene.set_contrast(cfg.data.val_bone_multiplier)
    K = scene.detector.K.to(scene.device)
    spacing = (scene.detector.row_spacing, scene.detector.col_spacing)
    pts = scene.points.to(scene.device)
    rows = []
    for start in range(0, len(idx), 16):
        e = eps[start : start + 16]
        im = images[start : start + 16]
        B, N = e.shape[:2]
        pred = model(im.reshape(B * N, *im.shape[2:])).reshape(B, N, 6)
        T = scene.poses(e.double())
        T_hat = scene.poses(pred.double())
        rendered = scene.render(T_hat.reshape(-1, 4, 4))
        n = ncc(im.reshape(B * N, *im.shape[2:]), rendered).reshape(B, N)
        per = torch.stack(
            [
                M.mtre_3d(T, T_hat, pts),
                M.rotation_error_deg(T, T_hat),
                M.translation_error_mm(T, T_hat),
                M.reprojection_error_mm(T, T_hat, pts, K, spacing),
                n.double(),
            ],
            dim=-1,
        )  # (B, N, 5)
        rows.append(per.reshape(B * N, 5).cpu())
    local = torch.cat(rows) if rows else torch.empty(0, 5, dtype=torch.float64)
    if dist_.enabled:
        import torch.distributed as dist

        gathered: list[Any] = [None] * dist_.world
        dist.all_gather_object(gathered, local)
        local = torch.cat(gathered)
    if was_training:
        model.train()
    mtre = local[:, 0]
    return {
        "mtre_mm": float(mtre.mean()),
        "mtre_median_mm": float(mtre.median()),
        "rot_deg": float(local[:, 1].mean()),
        "trans_mm": float(local[:, 2].mean()),
        "mrpe_mm": float(local[:, 3].mean()),
        "ncc": float(local[:, 4].mean()),
    }


def _unwrap(model: torch.nn.Module) -> torch.nn.Module:
    return model.module if hasattr(model, "module") else model


def _reference_info(scene) -> dict[str, Any]:
    det = scene.detector
    return {
        "T_world_from_iso": scene.T_world_from_iso.cpu(),
        "T_iso_from_cam": scene.T_iso_from_cam.cpu(),
        "detector": asdict(det),
        "points": scene.points.cpu(),
        "point_names": list(scene.point_names),
        "source": scene.source,
        # What registration checks a CT and images against (a checkpoint is patient- and geometry-specific).
        "volume_shape": list(scene.hu.shape),
        "affine": scene.affine.cpu(),
        "world": scene.world,
        "view_refs": None if scene.view_refs is None else scene.view_refs.cpu(),
    }


def _checkpoint(step, cfg, model, optimizer, scheduler, scene, history, dist_: Dist) -> dict[str, Any]:
    state = {
        "format": CHECKPOINT_FORMAT,
        "step": step,
        "config": C.to_dict(cfg),
        "model": _unwrap(model).state_dict(),
        "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(),
        "torch_rng": torch.get_rng_state(),
        "world_size": dist_.world,
        "history": history,
        "reference": _reference_info(scene),
    }
    if torch.cuda.is_available():
        state["cuda_rng"] = torch.cuda.get_rng_state_all()
    return state


def _resume_config(
    saved: dict[str, Any], overrides: dict[str, dict[str, Any]], file_data: dict[str, Any]
) -> C.Config:
    """The checkpoint's config with the allowed changes; any other requested change is an error."""
    cfg = C.from_dict(saved)
    requested = C.from_dict(saved)
    if file_data:
        C.apply_overrides(requested, file_data, source="config file")
    _apply(requested, overrides, source="command line")
    changed = []
    for section in C._SECTIONS:
        a, b = getattr(cfg, section), getattr(requested, section)
        for key in vars(a):
            if getattr(a, key) == getattr(b, key):
                continue
            if (section, key) in _RESUME_MUTABLE:
                setattr(a, key, getattr(b, key))
            else:
                changed.append(
                    f"{section}.{key}: checkpoint {getattr(a, key)!r}, requested {getattr(b, key)!r}"
                )
    if changed:
        allowed = ", ".join(f"{s}.{k}" for s, k in sorted(_RESUME_MUTABLE))
        raise C.ConfigError(
            "a resumed run keeps its configuration, but these differ: "
            + "; ".join(changed)
            + f" (may change: {allowed})"
        )
    return cfg.validate()


def _sync_time(device: torch.device) -> float:
    """``time.perf_counter()`` after the device's queued work has finished (CUDA runs asynchronously)."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return time.perf_counter()


def training_step(
    model,
    scene,
    optimizer,
    scheduler,
    cfg: C.Config,
    distribution,
    weights: LossWeights,
    *,
    seed: int,
    gen: torch.Generator,
    dev_gen: torch.Generator,
    use_amp: bool = False,
):
    """One optimisation step on freshly rendered samples.

    Seeds both generators from ``seed``; samples ``batch_size × views`` twists and the input noise from
    ``dev_gen`` (on the training device; the CPU generator itself on CPU) and one bone multiplier from ``gen``
    (CPU); renders the target DRRs, adds the noise, predicts, evaluates :func:`mvreg.losses.multiview_loss`
    (which renders the predicted and cross-view poses), back-propagates through the renderer, clips the
    gradient and steps the optimizer and the scheduler.

    Returns:
        ``(loss output, gradient norm (0-d tensor), bone multiplier)``.
    """
    B, N, H = cfg.train.batch_size, cfg.sampling.views, cfg.detector.size
    lo, hi = cfg.data.bone_multiplier
    device = scene.device
    gen.manual_seed(seed)
    if dev_gen is not gen:
        dev_gen.manual_seed(seed ^ 0x5DEECE66D)
    # Twists are drawn on the device generator: a host-to-device copy of CPU draws would wait for the GPU.
    eps = sample_twists(B, N, distribution, generator=dev_gen)
    multiplier = lo + (hi - lo) * float(torch.rand((), generator=gen))
    scene.set_contrast(multiplier)
    with torch.no_grad():
        images = scene.render(scene.poses(eps).reshape(B * N, 4, 4)).reshape(B, N, 1, H, H)
    inputs = _noisy(images.reshape(B * N, 1, H, H), cfg.data.noise_max, dev_gen)
    with torch.autocast(device_type=device.type, dtype=torch.bfloat16, enabled=use_amp):
        pred = model(inputs).reshape(B, N, 6)
    out = multiview_loss(
        images,
        eps,
        pred.float(),
        poses=scene.poses,
        render=scene.render,
        focal_length=cfg.detector.sdd,
        weights=weights,
    )
    optimizer.zero_grad(set_to_none=True)
    out.total.backward()
    clip = cfg.optim.grad_clip if cfg.optim.grad_clip > 0 else float("inf")
    grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), clip)
    optimizer.step()
    scheduler.step()
    return out, grad_norm, multiplier


def train(
    cfg: C.Config,
    *,
    resume: str | None = None,
    stop_after: int | None = None,
    time_budget: float | None = None,
    overrides: dict | None = None,
    file_data: dict | None = None,
) -> dict[str, Any]:
    """Run training. Returns a summary: final step, last validation metrics, throughput, paths.

    Args:
        cfg: the resolved config (ignored in favour of the checkpoint's when resuming).
        resume: a checkpoint path, or ``"auto"`` for ``<out>/last.pt``.
        stop_after: stop (with a checkpoint) after this many steps in this session.
        time_budget: wall-clock seconds this call may take, counted from its start (setup, validation and
            checkpoints included). Training stops at the last step that leaves time for a final validation and
            the checkpoints (``last.pt`` and ``model.pt``); the summary's ``stopped_by`` is then
            ``"time_budget"``. ``None``: no limit.
        overrides, file_data: the command line's and config file's settings, checked against the
            checkpoint's config when resuming.
    """
    t_start = time.perf_counter()
    if time_budget is not None and not (math.isfinite(time_budget) and time_budget > 0):
        raise C.ConfigError(f"--time-budget must be a positive number of seconds, got {time_budget!r}")
    ckpt = None
    if resume is not None:
        path = Path(cfg.train.out) / "last.pt" if resume == "auto" else Path(resume)
        ckpt = load_training_state(path)
        cfg = _resume_config(ckpt["config"], overrides or {}, file_data or {})
    dist_, device = _setup_distributed(cfg.train.device)
    try:
        budget = None if time_budget is None else _Budget(t_start, time_budget, dist_.enabled)
        return _train(cfg, ckpt, stop_after, dist_, device, budget)
    finally:
        if dist_.enabled:
            import torch.distributed as dist

            dist.destroy_process_group()


class _Budget:
    """A wall-clock budget for one training call. ``exhausted()`` says whether one more step would leave too
    little time for what must follow it: a validation and the checkpoints, each estimated by its last measured
    duration, plus the steps until the next point where processes can agree to stop (every step for one process;
    every ``log_every`` steps under DDP, where the decision costs a collective)."""

    def __init__(self, t_start: float, seconds: float, distributed: bool):
        self.t_start, self.seconds, self.distributed = t_start, float(seconds), distributed
        self.validation_s = 0.0
        self.save_s = 0.0
        self.step_s = 0.0  # moving average of one step's wall time
        self._t_prev: float | None = None

    def step_done(self, now: float) -> None:
        if self._t_prev is not None:
            dt = now - self._t_prev
            self.step_s = dt if self.step_s == 0 else 0.8 * self.step_s + 0.2 * dt
        self._t_prev = now

    def paused(self, now: float) -> None:
        """Validation or a checkpoint ran: the next step's time starts afresh."""
        self._t_prev = now

    def exhausted(self, now: float, steps_to_decision: int) -> bool:
        reserve = self.validation_s + self.save_s + (steps_to_decision + 1) * self.step_s
        return now - self.t_start + reserve >= self.seconds

    def elapsed(self) -> float:
        return time.perf_counter() - self.t_start


def _train(
    cfg: C.Config, ckpt, stop_after, dist_: Dist, device: torch.device, budget: _Budget | None = None
) -> dict[str, Any]:
    from .scene import build_scene_from_config

    if cfg.train.threads:
        torch.set_num_threads(cfg.train.threads)
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = True  # fixed input size: let cuDNN pick the fastest convolutions
    out = Path(cfg.train.out)
    t_setup = time.perf_counter()
    scene = build_scene_from_config(cfg, device)
    distribution = cfg.sampling.distribution()
    torch.manual_seed(cfg.train.seed)  # identical initial weights on every process
    scale = distribution.std() if cfg.model.standardize_outputs else None
    bias = distribution.mean() if cfg.model.standardize_outputs else None
    model = PoseRegressor(
        norm=cfg.model.norm,
        norm_groups=cfg.model.norm_groups,
        hidden=cfg.model.hidden,
        out_scale=scale,
        out_bias=bias,
    ).to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.optim.lr, weight_decay=cfg.optim.weight_decay)
    total = cfg.train.steps
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: lr_factor(s, total, cfg.optim.warmup_steps, cfg.optim.final_lr_ratio)
    )
    start_step, history = 0, []
    if ckpt is not None:
        _unwrap(model).load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
        torch.set_rng_state(ckpt["torch_rng"])
        start_step, history = int(ckpt["step"]), list(ckpt.get("history", []))
        if ckpt.get("world_size", 1) != dist_.world:
            _say(
                dist_,
                f"[mvreg.train] note: checkpoint written by {ckpt.get('world_size')} process(es), resuming "
                f"with {dist_.world}: training continues, but not sample-for-sample as the original run",
            )
    if dist_.enabled:
        from torch.nn.parallel import DistributedDataParallel as DDP

        # Buffers are broadcast only for batch norm (its running statistics); the regressor's other buffers
        # (output scale and bias) are constants, and broadcasting them would add a collective to every forward.
        model = DDP(
            model,
            device_ids=[device.index] if device.type == "cuda" else None,
            broadcast_buffers=cfg.model.norm == "batch",
        )

    if dist_.main:
        out.mkdir(parents=True, exist_ok=True)
        write_text_atomic(out / "config.toml", C.dump_toml(cfg))
    log = RunLog(out, dist_.main, start_step if ckpt is not None else None)
    weights = LossWeights(cfg.loss.beta_local, cfg.loss.beta_cross, cfg.loss.gamma, cfg.loss.single_view)
    val = _validation_set(cfg, scene, dist_)
    B, N, H = cfg.train.batch_size, cfg.sampling.views, cfg.detector.size
    use_amp = cfg.train.amp and device.type == "cuda"
    views_per_step = B * N * dist_.world
    _say(
        dist_,
        f"[mvreg.train] {scene.source} {tuple(scene.hu.shape)} | {H}x{H} DRRs, {N} views x {B} samples x "
        f"{dist_.world} process(es) per step | {'single-view baseline' if cfg.loss.single_view else 'cross-view loss'}"
        f"{' | fixed PA+LAT views' if cfg.sampling.mode == 'fixed' else ''} | "
        f"device {device} | steps {start_step}->{total} | setup {time.perf_counter() - t_setup:.1f}s | out {out}",
    )
    if start_step == 0 and not history:
        t_val = time.perf_counter()
        metrics = validate(model, scene, cfg, val, dist_)
        if budget is not None:
            budget.validation_s = time.perf_counter() - t_val
        history.append({"step": 0, **metrics})
        log.write("val", {"step": 0, "epoch": 0, **metrics})
        _say(dist_, _val_line(0, metrics))

    def save(step: int, final: bool = False) -> None:
        state = _checkpoint(step, cfg, model, optimizer, scheduler, scene, history, dist_)
        if dist_.main:
            save_atomic(state, out / "last.pt")
            if final:
                save_atomic(
                    {
                        "format": MODEL_FORMAT,
                        "step": step,
                        "config": state["config"],
                        "model": state["model"],
                        "reference": state["reference"],
                    },
                    out / "model.pt",
                )

    gen = torch.Generator()
    dev_gen = torch.Generator(device=device) if device.type == "cuda" else gen
    step = start_step
    session_steps = 0
    t_loop = _sync_time(device)
    t_last, steps_since, t_excluded = t_loop, 0, 0.0
    interrupted = False
    stopped_by = "steps"
    decide_every = cfg.train.log_every if dist_.enabled else 1
    if budget is not None:
        budget.paused(time.perf_counter())
    model.train()
    with _Interrupt() as stop:
        while step < total:
            # Setup alone used the budget (one process only: under DDP the ranks' clocks could disagree here).
            first = step == start_step and not dist_.enabled
            if first and budget is not None and budget.exhausted(time.perf_counter(), 0):
                _say(dist_, "[mvreg.train] the time budget ran out before the first step of this session")
                stopped_by = "time_budget"
                break
            out_loss, grad_norm, multiplier = training_step(
                model,
                scene,
                optimizer,
                scheduler,
                cfg,
                distribution,
                weights,
                seed=step_seed(cfg.train.seed, dist_.rank, step),
                gen=gen,
                dev_gen=dev_gen,
                use_amp=use_amp,
            )
            step += 1
            session_steps += 1
            steps_since += 1
            budget_hit = False
            if budget is not None:
                now = time.perf_counter()
                budget.step_done(now)
                if step < total and (step - start_step) % decide_every == 0:
                    budget_hit = budget.exhausted(now, decide_every)
                    if dist_.enabled:  # every process stops at the same step, or the others would hang
                        import torch.distributed as dist

                        flag = torch.tensor([1.0 if budget_hit else 0.0], device=device)
                        dist.all_reduce(flag)
                        budget_hit = bool(flag.item() > 0)
            last = step == total or budget_hit

            if step % cfg.train.log_every == 0 or last:
                loss_v = float(out_loss.total.detach())  # host sync only at log points
                if not math.isfinite(loss_v):
                    raise FloatingPointError(
                        f"training loss became {loss_v} at step {step}; lower --lr or check the CT"
                    )
                now = time.perf_counter()
                rate = steps_since * views_per_step / max(now - t_last, 1e-9)
                rec = {
                    "step": step,
                    "epoch": step / cfg.train.steps_per_epoch,
                    "loss": loss_v,
                    "lr": scheduler.get_last_lr()[0],
                    "grad_norm": float(grad_norm),
                    "views_per_s": rate,
                    "bone_multiplier": multiplier,
                    **{k: float(v) for k, v in out_loss.parts.items()},
                }
                log.write("train", rec)
                eta = (total - step) * (now - t_last) / max(steps_since, 1)
                cross = f" cross {rec['loss_cross']:.3f}" if "loss_cross" in rec else ""
                _say(
                    dist_,
                    f"[train] step {step:>6}/{total} | loss {loss_v:.4f} (local {rec['loss_local']:.3f}{cross}) "
                    f"| ncc {rec['ncc_local']:.3f} | lr {rec['lr']:.2e} | |g| {rec['grad_norm']:.2f} "
                    f"| {rate:.1f} views/s | eta {_fmt_time(eta)}",
                )
                t_last, steps_since = time.perf_counter(), 0

            if step % cfg.train.steps_per_epoch == 0 or last:
                t_pause = _sync_time(device)
                metrics = validate(model, scene, cfg, val, dist_)
                history.append({"step": step, **metrics})
                log.write("val", {"step": step, "epoch": step / cfg.train.steps_per_epoch, **metrics})
                _say(dist_, _val_line(step, metrics))
                t_last = time.perf_counter()
                t_excluded += t_last - t_pause
                if budget is not None:
                    budget.validation_s = t_last - t_pause
                    budget.paused(t_last)

            stop_now = stop.flag or (stop_after is not None and session_steps >= stop_after)
            if dist_.enabled:
                # Every process must stop at the same step, or the others would wait forever in all-reduce: the
                # flags are combined at log points (and every step with --stop-after, which tests use).
                if step % cfg.train.log_every == 0 or stop_after is not None or step == total:
                    import torch.distributed as dist

                    flag = torch.tensor([1.0 if stop_now else 0.0], device=device)
                    dist.all_reduce(flag)
                    stop_now = bool(flag.item() > 0)
                else:
                    stop_now = False
            if step % cfg.train.ckpt_every == 0 or last or stop_now:
                t_pause = _sync_time(device)
                save(step, final=last)
                t_done = time.perf_counter()
                t_excluded += t_done - t_pause
                if budget is not None:
                    budget.save_s = t_done - t_pause
                    budget.paused(t_done)
            if budget_hit:
                stopped_by = "time_budget"
                _say(
                    dist_,
                    f"[mvreg.train] time budget of {budget.seconds:.0f} s reached at step {step}/{total} "
                    f"({budget.elapsed():.0f} s elapsed): wrote {out / 'model.pt'} and {out / 'last.pt'} "
                    "(continue with --resume)",
                )
                break
            if stop_now and step < total:
                interrupted = True
                stopped_by = "signal" if stop.flag else "stop_after"
                _say(
                    dist_,
                    f"[mvreg.train] stopped at step {step}; checkpoint {out / 'last.pt'} (continue with --resume)",
                )
                break
    t_train = _sync_time(device) - t_loop - t_excluded
    log.close()
    if dist_.enabled:
        _record_replicas(model, out, dist_)
    final = history[-1] if history else {}
    rate = session_steps * views_per_step / t_train if t_train > 0 else float("nan")
    summary = {
        "step": step,
        "total_steps": total,
        "interrupted": interrupted,
        "stopped_by": stopped_by,
        "time_budget_s": None if budget is None else budget.seconds,
        "elapsed_s": None if budget is None else budget.elapsed(),
        "views_per_s": rate,
        "val": final,
        "history": history,
        "out": str(out),
    }
    if dist_.main and not interrupted:
        _say(dist_, _summary_table(history, rate, device))
        write_text_atomic(out / "summary.json", json.dumps(summary, indent=2))
    summary["model"] = _unwrap(model)
    return summary


def _record_replicas(model: torch.nn.Module, out: Path, dist_: Dist) -> None:
    """Write every process's per-tensor parameter sums (and sums of squares) to ``ddp_replicas.json``, so a
    run (or a test) can confirm that the DistributedDataParallel replicas stayed identical."""
    import torch.distributed as dist

    params = [p.detach().double() for p in _unwrap(model).parameters()]
    mine = {
        "rank": dist_.rank,
        "sum": [float(p.sum()) for p in params],
        "sumsq": [float((p * p).sum()) for p in params],
    }
    gathered: list[Any] = [None] * dist_.world
    dist.all_gather_object(gathered, mine)
    if dist_.main:
        write_text_atomic(out / "ddp_replicas.json", json.dumps(gathered))


def _val_line(step: int, m: dict[str, float]) -> str:
    return (
        f"[val]   step {step:>6} | mTRE {m['mtre_mm']:.2f} mm (median {m['mtre_median_mm']:.2f}) | rot "
        f"{m['rot_deg']:.2f} deg | trans {m['trans_mm']:.2f} mm | mRPE {m['mrpe_mm']:.2f} mm | NCC {m['ncc']:.3f}"
    )


def _summary_table(history: list[dict[str, float]], rate: float, device: torch.device) -> str:
    lines = [
        f"[mvreg.train] done: {rate:.1f} training views/s on {device} (renders included, validation excluded)",
        "  step | mTRE mean | mTRE median | rot deg | trans mm |   NCC",
        "  -----+-----------+-------------+---------+----------+------",
    ]
    for h in history:
        lines.append(
            f"  {h['step']:>5} | {h['mtre_mm']:9.2f} | {h['mtre_median_mm']:11.2f} | {h['rot_deg']:7.2f} | "
            f"{h['trans_mm']:8.2f} | {h['ncc']:.3f}"
        )
    return "\n".join(lines)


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


if __name__ == "__main__":
    sys.exit(main())
