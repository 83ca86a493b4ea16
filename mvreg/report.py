"""``python -m mvreg.report RUN [RUN ...]``: validation curves and final numbers of training runs as Markdown.

Reads each run directory's ``val.csv``, ``config.toml`` and ``summary.json`` (written by ``mvreg.train``) and
prints one table of the validation curves side by side (3D mTRE mean / median per run) and one table of the
final numbers — for ``docs/training.md`` and the cross-view vs single-view comparison.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

__all__ = ["curves_table", "final_table", "load_run", "main"]


def load_run(path) -> dict:
    """``{"name", "loss", "rows": [val rows as floats], "summary": dict | None}`` of one run directory."""
    path = Path(path)
    val = path / "val.csv"
    if not val.is_file():
        raise FileNotFoundError(f"{path}: no val.csv (is this an mvreg.train output directory?)")
    with val.open(newline="") as f:
        rows = [{k: float(v) for k, v in r.items() if v != ""} for r in csv.DictReader(f)]
    if not rows:
        raise ValueError(f"{val}: no validation rows")
    loss = "?"
    cfg_path = path / "config.toml"
    if cfg_path.is_file():
        from .training_config import from_dict, load_config_file, single_view_recipe

        cfg = from_dict(load_config_file(cfg_path))
        recipe = single_view_recipe(cfg)
        loss = {
            None: f"cross-view (N={cfg.sampling.views})",
            "diffpose": "DiffPose (single-view)",
            "ablation": "single-view ablation (no cross term)",
        }[recipe]
    summary = json.loads((path / "summary.json").read_text()) if (path / "summary.json").is_file() else None
    return {"name": path.name, "loss": loss, "rows": rows, "summary": summary}


def curves_table(runs: list[dict]) -> str:
    """Markdown table: step, then mTRE mean / median (mm) of every run at that step."""
    steps = sorted({int(r["step"]) for run in runs for r in run["rows"]})
    head = "| step | " + " | ".join(f"{run['name']} mTRE mean / median (mm)" for run in runs) + " |"
    lines = [head, "|" + "---|" * (len(runs) + 1)]
    for s in steps:
        cells = []
        for run in runs:
            row = next((r for r in run["rows"] if int(r["step"]) == s), None)
            cells.append("" if row is None else f"{row['mtre_mm']:.2f} / {row['mtre_median_mm']:.2f}")
        lines.append(f"| {s} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def final_table(runs: list[dict]) -> str:
    """Markdown table of every run's last validation row and training throughput."""
    lines = [
        "| run | loss | step | 3D mTRE mean (mm) | 3D mTRE median (mm) | rot (deg) | trans (mm) | mean projection distance (mm) | NCC | views/s |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for run in runs:
        r = run["rows"][-1]
        rate = run["summary"]["views_per_s"] if run["summary"] else float("nan")
        lines.append(
            f"| {run['name']} | {run['loss']} | {int(r['step'])} | {r['mtre_mm']:.2f} | {r['mtre_median_mm']:.2f} | "
            f"{r['rot_deg']:.2f} | {r['trans_mm']:.2f} | {r['mrpe_mm']:.2f} | {r['ncc']:.3f} | {rate:.1f} |"
        )
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m mvreg.report", description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", help="mvreg.train output directories")
    args = p.parse_args(argv)
    try:
        runs = [load_run(r) for r in args.runs]
    except (FileNotFoundError, ValueError) as exc:
        print(f"mvreg.report: error: {exc}", file=sys.stderr)
        return 2
    print(curves_table(runs))
    print()
    print(final_table(runs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
