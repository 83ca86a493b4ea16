"""One training step (:func:`training_step`) and its schedule: the learning-rate factor and the per-step
seeds."""

from __future__ import annotations

import math
import time

import torch

from .. import config as C
from ..losses import LossWeights, multiview_loss
from ..sampling import sample_twists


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


def _noisy(images: torch.Tensor, noise_max: float, generator: torch.Generator) -> torch.Tensor:
    """Add Gaussian noise of std ``U(0, noise_max) × image std`` per image (``(M, 1, H, W)``)."""
    if noise_max <= 0:
        return images
    M = images.shape[0]
    level = torch.rand(M, 1, 1, 1, generator=generator, device=images.device) * noise_max
    std = images.flatten(1).std(1).view(M, 1, 1, 1)
    noise = torch.randn(images.shape, generator=generator, device=images.device, dtype=images.dtype)
    return images + level * std * noise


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
