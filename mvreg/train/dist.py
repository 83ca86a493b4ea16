"""Distributed set-up under ``torchrun`` (DistributedDataParallel, NCCL or gloo) and the replica check."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from ..files.atomic import write_text_atomic


@dataclass
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    enabled: bool = False

    @property
    def main(self) -> bool:
        return self.rank == 0


def setup_distributed(device_opt: str) -> tuple[Dist, torch.device]:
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


def unwrap(model: torch.nn.Module) -> torch.nn.Module:
    return model.module if hasattr(model, "module") else model


def record_replicas(model: torch.nn.Module, out: Path, dist_: Dist) -> None:
    """Write every process's per-tensor parameter sums (and sums of squares) to ``ddp_replicas.json``, so a
    run (or a test) can confirm that the DistributedDataParallel replicas stayed identical."""
    import torch.distributed as dist

    params = [p.detach().double() for p in unwrap(model).parameters()]
    mine = {
        "rank": dist_.rank,
        "sum": [float(p.sum()) for p in params],
        "sumsq": [float((p * p).sum()) for p in params],
    }
    gathered: list[Any] = [None] * dist_.world
    dist.all_gather_object(gathered, mine)
    if dist_.main:
        write_text_atomic(out / "ddp_replicas.json", json.dumps(gathered))
