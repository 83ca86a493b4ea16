"""The run log (``train.csv``, ``log.jsonl``) and the lines and table training prints."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import torch

from ..files.atomic import write_text_atomic
from .dist import Dist


def fmt_time(seconds: float) -> str:
    seconds = max(0, int(seconds))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}h{m:02d}m" if h else f"{m}m{s:02d}s"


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


def say(dist_: Dist, *msg: Any) -> None:
    if dist_.main:
        print(*msg, flush=True)


def val_line(step: int, m: dict[str, float]) -> str:
    return (
        f"[val]   step {step:>6} | mTRE {m['mtre_mm']:.2f} mm (median {m['mtre_median_mm']:.2f}) | rot "
        f"{m['rot_deg']:.2f} deg | trans {m['trans_mm']:.2f} mm | mRPE {m['mrpe_mm']:.2f} mm | NCC {m['ncc']:.3f}"
    )


def summary_table(history: list[dict[str, float]], rate: float, device: torch.device) -> str:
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
