"""Per-view metrics, their summaries and the Markdown tables shaped like the paper's Tables I and II."""

from __future__ import annotations

import math
from typing import Any

import torch

from .. import metrics as M

#: Per-view metrics: key → (label, unit).
METRICS = {
    "mtre_3d_mm": ("3D mTRE", "mm"),
    "mrpe_mm": ("mean projection distance (detector)", "mm"),
    "diffpose_error": ("DiffPose evaluator (x0.194)", "(mm x 0.194)"),
    "rot_deg": ("rotation error", "deg"),
    "trans_mm": ("translation error (source)", "mm"),
}


def view_metrics(
    T_true: torch.Tensor, T_est: torch.Tensor, points: torch.Tensor, detector
) -> dict[str, list]:
    """Per-view metrics (:data:`METRICS`) of poses ``(..., 4, 4)`` flattened to lists."""
    e = M.pose_errors(T_true.reshape(-1, 4, 4), T_est.reshape(-1, 4, 4), points, detector)
    return {k: v.tolist() for k, v in e.items()}


def _stage_summary(values: dict[str, list]) -> dict[str, Any]:
    out = {k: M.summarize(v) for k, v in values.items() if k in METRICS}
    out["smrsr_3d"] = M.smrsr(values["mtre_3d_mm"])
    out["smrsr_mpd"] = M.smrsr(values["mrpe_mm"])
    out["smrsr_diffpose"] = M.smrsr(values["diffpose_error"])
    return out


def aggregate(records: list[dict[str, Any]]) -> dict[str, Any]:
    """Summaries per (CT, method, stage) and in total per (method, stage) from per-view records
    ``{"ct", "method", "stage", "counted", <metric>: value, "status"}``."""
    cts = list(dict.fromkeys(r["ct"] for r in records))
    methods = list(dict.fromkeys(r["method"] for r in records))
    stages = list(dict.fromkeys(r["stage"] for r in records))

    def pick(ct, method, stage):
        rows = [r for r in records if r["method"] == method and r["stage"] == stage and r["counted"]]
        if ct is not None:
            rows = [r for r in rows if r["ct"] == ct]
        vals = {k: [r[k] for r in rows] for k in METRICS}
        summary = _stage_summary(vals)
        summary["failed"] = sum(r.get("status") == "failed" for r in rows)
        summary["warnings"] = sum(r.get("status") == "warning" for r in rows)
        # how well the status tells the gross failures: views over 10 mm (or not finite) reported "ok"
        summary["over_10mm_ok"] = sum(r.get("status") == "ok" and not r["mtre_3d_mm"] <= 10 for r in rows)
        summary["n"] = len(rows)
        # what a row rests on: the registered pairs with a counted view, and the distinct X-rays counted
        summary["pairs"] = len({(r["ct"], r.get("pair")) for r in rows})
        summary["images"] = len({(r["ct"], r.get("image", id(r))) for r in rows})
        return summary

    out: dict[str, Any] = {"cts": cts, "methods": methods, "stages": stages, "per_ct": {}, "total": {}}
    for ct in cts:
        out["per_ct"][ct] = {m: {s: pick(ct, m, s) for s in stages} for m in methods}
    out["total"] = {m: {s: pick(None, m, s) for s in stages} for m in methods}
    return out


def _pm(s: dict[str, float], digits: int = 2) -> str:
    if not s or s.get("n", 0) == 0 or not math.isfinite(s["mean"]):
        return "–"
    return f"{s['mean']:.{digits}f} ± {s['std']:.{digits}f}"


def markdown_tables(summary: dict[str, Any], ct_labels: dict[str, str] | None = None) -> str:
    """Markdown tables shaped like the paper's Tables I (before) and II (after fine registration): per CT and
    in total, how many pairs and X-rays the row rests on, for each method 3D mTRE mean ± std (mm) and its SMRSR;
    then the same shape for DiffPose's evaluator figure (×0.194) and the mean projection distance, each with its
    own SMRSR, and the median 3D mTRE, rotation and translation errors, failures, views flagged (status not
    ``ok``) and views over 10 mm that were reported ``ok`` (after fine registration)."""
    methods, cts = summary["methods"], summary["cts"]
    labels = ct_labels or {c: c for c in cts}
    stage_titles = {
        "coarse": "before fine registration (single inference of the regressor)",
        "initial": "before fine registration (given initial poses)",
        "fine": "after fine registration",
    }
    parts = []

    def table(title: str, cell, header_pair, stage):
        head = "| CT | pairs / X-rays | " + " | ".join(f"{m}: {h}" for m in methods for h in header_pair) + " |"
        sep = "| --- | --- |" + " --- |" * (len(methods) * len(header_pair))
        rows = []

        def count(d):
            first = d[methods[0]][stage]
            return f"{first['pairs']} / {first['images']}"

        for ct in cts:
            cells = [c for m in methods for c in cell(summary["per_ct"][ct][m])]
            rows.append(f"| {labels[ct]} | {count(summary['per_ct'][ct])} | " + " | ".join(cells) + " |")
        cells = [c for m in methods for c in cell(summary["total"][m])]
        rows.append(f"| **Total** | {count(summary['total'])} | " + " | ".join(cells) + " |")
        return "\n".join([f"**{title}**", "", head, sep, *rows, ""])

    for n, stage in enumerate(summary["stages"], start=1):
        title = stage_titles.get(stage, stage)
        roman = {1: "I", 2: "II"}.get(n, str(n))
        parts.append(
            table(
                f"Table {roman} — 3D mTRE (mm) and SMRSR (% of X-rays under 1 mm), {title}",
                lambda d, s=stage: (_pm(d[s]["mtre_3d_mm"]), f"{d[s]['smrsr_3d']:.1f} %"),
                ("3D mTRE (mm)", "SMRSR"),
                stage,
            )
        )
    for stage in summary["stages"]:
        title = stage_titles.get(stage, stage)
        parts.append(
            table(
                f"DiffPose evaluator (×0.194; the figure the paper's and DiffPose's tables report, not a distance) "
                f"and its SMRSR (% under 1), {title}",
                lambda d, s=stage: (_pm(d[s]["diffpose_error"], 3), f"{d[s]['smrsr_diffpose']:.1f} %"),
                ("DiffPose evaluator (×0.194)", "SMRSR"),
                stage,
            )
        )
        parts.append(
            table(
                f"Mean projection distance on the detector (mm) and its SMRSR (% under 1 mm), {title}",
                lambda d, s=stage: (_pm(d[s]["mrpe_mm"]), f"{d[s]['smrsr_mpd']:.1f} %"),
                ("mean projection distance (mm)", "SMRSR"),
                stage,
            )
        )
        parts.append(
            table(
                f"Other errors, {title}",
                lambda d, s=stage: (
                    f"{d[s]['mtre_3d_mm']['median']:.2f}",
                    _pm(d[s]["rot_deg"]),
                    _pm(d[s]["trans_mm"]),
                    f"{d[s]['failed']}/{d[s]['n']}",
                    f"{d[s]['failed'] + d[s]['warnings']}/{d[s]['n']}" if s == "fine" else "–",
                    f"{d[s]['over_10mm_ok']}/{d[s]['n']}" if s == "fine" else "–",
                ),
                ("median 3D mTRE (mm)", "rotation (deg)", "translation (mm)", "failed", "flagged (not ok)",
                 "over 10 mm reported ok"),
                stage,
            )
        )
    return "\n".join(parts)
