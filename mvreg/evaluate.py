"""``python -m mvreg.evaluate``: the paper's experiments (Tables I and II) on simulated or real X-rays.

For every CT (one per trained checkpoint, or the phantom by default): sample random same-CT pairs of views from
the training distribution (temporal twists, or the fixed PA + LAT rig), simulate their X-rays with realistic
degradations (:mod:`mvreg.simulate`: Poisson noise, detector blur, gamma / contrast change, collimation), run
the coarse stage (a single inference of each regressor: the single-view baseline and the cross-view model) and
then fine registration (:mod:`mvreg.register`) on each pair, and report per X-ray image:

- **3D mTRE** (mm): landmarks moved by the true and the estimated pose (the headline metric);
- **mean projection distance** (mm): the landmarks projected by both poses, distance on the detector;
- **DiffPose evaluator (×0.194)**: the figure DiffPose's evaluator computes (:func:`mvreg.metrics.diffpose_error`),
  the one the paper's and DiffPose's published "mTRE" are; not a distance;
- **SMRSR** (% of images under 1) of each of the three, labelled;
- rotation (deg) and translation (source position, mm) errors, and failures.

With ``--deepfluoro FILE`` and checkpoints trained on its specimens (``mvreg.train --volume FILE --specimen N``)
the same runs on the real X-rays, paired at random per specimen as in the paper. Without checkpoints,
``--init-noise DEG,MM`` starts fine registration from the true poses perturbed by that much (for CI and for
measuring the fine stage alone).

Outputs (``--out DIR``, atomic): ``results.json`` (every view's numbers, the summaries, the configuration and the
machine), ``tables.md`` (Markdown tables shaped like the paper's Tables I and II — mean ± std per CT and in
total, SMRSR — plus the other metrics), and with ``--figures`` (matplotlib) a box plot and registration
overlays.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import math
import os
import platform
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch

from . import metrics as M
from ._cli import Progress, argv_with_config
from .degrade import Degradation, degrade
from .io.atomic import write_json_atomic, write_text_atomic
from .io.checkpoints import load_checkpoint, load_regressor
from .io.files import detector_from_dict
from .register import (
    PoseModel,
    RegisterConfig,
    _volume_box,
    check_ct,
    check_geometry,
    predict_twists,
    register,
    register_preset,
    registration_volume,
)
from .register.options import _add_register_options, register_config_from_args

__all__ = [
    "METRICS",
    "aggregate",
    "build_parser",
    "deepfluoro_pairs",
    "main",
    "markdown_tables",
    "perturb_poses",
    "sample_pairs",
    "simulate_images",
    "view_metrics",
]

RESULTS_FORMAT = "mvreg-evaluation-v1"

#: Method names in the tables: DiffPose's single-view recipe, and our own model without its cross-view term.
DIFFPOSE_METHOD = "DiffPose (single-view)"
ABLATION_METHOD = "single-view ablation (ours, no cross term)"

#: Attenuation (mm⁻¹) given to DiffDRR's density 1 when X-rays are simulated from it (``--sim-intensity diffdrr``).
DIFFDRR_MU_SCALE = 0.05

#: Per-view metrics: key → (label, unit).
METRICS = {
    "mtre_3d_mm": ("3D mTRE", "mm"),
    "mrpe_mm": ("mean projection distance (detector)", "mm"),
    "diffpose_error": ("DiffPose evaluator (x0.194)", "(mm x 0.194)"),
    "rot_deg": ("rotation error", "deg"),
    "trans_mm": ("translation error (source)", "mm"),
}


# ----------------------------------------------------------------------------------------------------------
# data
# ----------------------------------------------------------------------------------------------------------


def sample_pairs(scene, sampling_cfg, n_pairs: int, generator: torch.Generator):
    """Random pairs of views from the training distribution: twists ``(P, 2, 6)`` (rad, mm) and poses
    ``T_world_from_cam (P, 2, 4, 4)`` float64 (temporal views: ``ε_2 = ε_1 + ε``; fixed views: one shared ε)."""
    from .sampling import sample_twists

    eps = sample_twists(n_pairs, 2, sampling_cfg.distribution(), generator=generator, dtype=torch.float64)
    return eps, scene.poses(eps.to(scene.device)).cpu()


def simulate_images(
    scene,
    T: torch.Tensor,
    degradation: Degradation,
    *,
    generator: torch.Generator,
    intensity: str = "mu",
    bone_multiplier: float = 1.0,
    oversample: int = 1,
    chunk: int = 32,
) -> torch.Tensor:
    """Simulated X-rays ``(P, N, 1, H, W)`` (line-integral domain, float32) at poses ``T (P, N, 4, 4)``.

    ``intensity``: ``"mu"`` — physical attenuation (``warp_drr.hu_to_mu``, bone × ``bone_multiplier``),
    through Beer–Lambert and the degradations; ``"diffdrr"`` — the training density scaled to attenuation by
    :data:`DIFFDRR_MU_SCALE` (the renderer's own model: isolates the degradations from the model mismatch). ``oversample``: render at ``k×`` the
    detector resolution and average down (partial-pixel realism) before degrading.
    """
    import warp_drr

    from .preprocess import resize_detector
    from .scene import intensity_volume

    P, N = T.shape[:2]
    det = scene.detector
    if oversample > 1:
        det = resize_detector(det, det.height * oversample, det.width * oversample)
    vol = intensity_volume(scene.hu, intensity, bone_multiplier)
    if intensity == "diffdrr":
        # a unitless density in [0, 1]: give it an attenuation scale (1 ↔ 0.05 mm⁻¹, dense bone) so that the
        # Beer–Lambert and photon-noise steps see realistic optical depths instead of underflowing
        vol = vol * DIFFDRR_MU_SCALE
    drr = warp_drr.DRR(vol, scene.affine, det, method="siddon", check=False)
    flat = T.reshape(P * N, 4, 4).to(scene.device).float()
    out = []
    with torch.no_grad():
        for s in range(0, P * N, chunk):
            img = drr(flat[s : s + chunk])
            if oversample > 1:
                img = torch.nn.functional.avg_pool2d(img, oversample)
            out.append(degrade(img, degradation, generator=generator))
    return torch.cat(out).reshape(P, N, 1, scene.detector.height, scene.detector.width)


def perturb_poses(T: torch.Tensor, center, rot_deg: float, trans_mm: float, generator: torch.Generator):
    """Poses ``(..., 4, 4)`` perturbed about ``center`` (world mm) in their own camera axes: a twist with
    rotation components ``N(0, rot_deg²)`` (degrees) and translation components ``N(0, trans_mm²)`` (mm)."""
    T = torch.as_tensor(T, dtype=torch.float64)
    flat = T.reshape(-1, 4, 4)
    std = torch.tensor([math.radians(rot_deg)] * 3 + [trans_mm] * 3, dtype=torch.float64)
    noise = torch.randn(flat.shape[0], 6, generator=generator, dtype=torch.float64) * std
    pm = PoseModel.independent(flat[None], center)
    return pm.poses(noise[None])[0].reshape(T.shape)


def deepfluoro_pairs(path, specimen, detector_size: int, seed: int, pairs_per_image: int = 1):
    """All X-rays of a DeepFluoro specimen, preprocessed as DiffPose does (crop 1436, blur, log, min-max,
    resize to ``detector_size``), paired at random with other X-rays of the same specimen.

    ``pairs_per_image = K ≥ 1`` (the paper's count, ``K = 1``: 366 pairs for DeepFluoro's 366 X-rays): every X-ray
    is the first view of ``K`` pairs with distinct random partners and is counted in those pairs only (the
    partner, registered with it, counts in its own pairs). ``K = 0``: disjoint random pairs, each X-ray in one
    pair and counted there (with an odd count the last one is paired with a random other and counted once).

    Returns:
        ``(images (P, 2, 1, h, w), T (P, 2, 4, 4), detector, names (P, 2), counted (P, 2) bool)``.
    """
    from .data.deepfluoro import DeepFluoroFile
    from .preprocess import DEEPFLUORO

    recipe = dataclasses.replace(DEEPFLUORO, size=detector_size)
    with DeepFluoroFile(path) as f:
        spec_name = f.specimen(specimen).name
        ids = f.specimen(specimen).projections
        imgs, poses, names, det = [], [], [], None
        for i in ids:
            p = f.projection(specimen, i)
            im, d = recipe.apply(torch.from_numpy(p.image), p.detector)
            if det is not None and (d.cx, d.cy) != (det.cx, det.cy):
                raise ValueError(
                    f"{spec_name}: projections with different principal points cannot share a batch"
                )
            det = d
            imgs.append(im)
            poses.append(p.T_world_from_cam)
            names.append(f"{spec_name}/{i:03d}")
    if len(ids) < 2:
        raise ValueError(f"{spec_name}: pairs need at least 2 projections, the file has {len(ids)}")
    n = len(ids)
    if not (isinstance(pairs_per_image, int) and 0 <= pairs_per_image <= n - 1):
        raise ValueError(f"{spec_name}: --pairs-per-image must be in 0..{n - 1} for {n} X-rays, got {pairs_per_image}")
    gen = torch.Generator().manual_seed(seed)
    pairs, counted = [], []
    if pairs_per_image == 0:
        order = torch.randperm(n, generator=gen).tolist()
        for a in range(0, n - 1, 2):
            pairs.append((order[a], order[a + 1]))
            counted.append((True, True))
        if n % 2:
            last = order[-1]
            other = order[int(torch.randint(0, n - 1, (1,), generator=gen))]
            pairs.append((last, other))
            counted.append((True, False))
    else:
        for a in range(n):
            others = [b for b in range(n) if b != a]
            pick = torch.randperm(n - 1, generator=gen)[:pairs_per_image].tolist()
            for k in pick:
                pairs.append((a, others[k]))
                counted.append((True, False))
    images = torch.stack([torch.stack([imgs[a], imgs[b]]) for a, b in pairs])[:, :, None]
    T = torch.stack([torch.stack([poses[a], poses[b]]) for a, b in pairs])
    return images, T, det, [[names[a], names[b]] for a, b in pairs], torch.tensor(counted)


# ----------------------------------------------------------------------------------------------------------
# metrics and tables
# ----------------------------------------------------------------------------------------------------------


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
    own SMRSR, and the median 3D mTRE, rotation and translation errors and failures."""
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
                ),
                ("median 3D mTRE (mm)", "rotation (deg)", "translation (mm)", "failed"),
                stage,
            )
        )
    return "\n".join(parts)


# ----------------------------------------------------------------------------------------------------------
# running
# ----------------------------------------------------------------------------------------------------------


def method_register_config(method: str, reg_cfg: RegisterConfig) -> RegisterConfig:
    """The fine-registration settings of a method: DiffPose's baseline always gets DiffPose's test-time recipe
    (``diffpose`` preset, one view at a time) with this evaluation's DRR model and border; the others ``reg_cfg``."""
    if method != DIFFPOSE_METHOD:
        return reg_cfg
    return register_preset(
        "diffpose",
        mode="independent",
        border=reg_cfg.border,
        intensity=reg_cfg.intensity,
        bone_multiplier=reg_cfg.bone_multiplier,
        return_best=reg_cfg.return_best,
        trajectory_every=reg_cfg.trajectory_every,
    )


def registration_label(cfg: RegisterConfig, fixed: bool) -> str:
    """One line naming a fine-registration setting; the joint mode of temporal views is marked "oracle twists"
    (it is given the true twists between the views, which real pairs do not have)."""
    mode = cfg.mode
    if mode == "joint":
        mode = "joint through the fixed rig" if fixed else "joint, oracle twists"
    scales = ",".join(str(f) for f in cfg.scales)
    return (
        f"{mode}, {cfg.similarity}, schedule {cfg.schedule}, scales {scales}, lr {cfg.lr_rot:g} / {cfg.lr_trans:g}, "
        f"{cfg.iterations} iterations, returns the {cfg.returned_iterate}"
    )


@dataclass
class _Case:
    """One CT: its scene, the evaluation pairs and the methods to compare."""

    label: str
    scene: Any
    detector: Any
    images: torch.Tensor  # (P, 2, 1, H, W)
    T_true: torch.Tensor  # (P, 2, 4, 4)
    eps_true: torch.Tensor | None  # (P, 2, 6) for simulated pairs
    counted: torch.Tensor  # (P, 2) bool
    names: list
    methods: dict[str, Any] = field(default_factory=dict)  # name → checkpoint dict, or None (perturbed truth)
    fixed: bool = False


def _fine(
    case: _Case, T0: torch.Tensor, eps_hat, reg_cfg: RegisterConfig, batch: int, method: str, progress=None
):
    """Fine registration of every pair of a case, ``batch`` pairs per call; returns (T (P, 2, 4, 4), status
    (P, 2), similarity (P, 2, 2): initial / final, seconds per call)."""
    scene = case.scene
    P = T0.shape[0]
    center = _volume_box(tuple(scene.hu.shape), scene.affine)[0]
    A = scene.T_world_from_iso.cpu()
    refs = scene.view_references(2).cpu()
    volume = registration_volume(scene, reg_cfg)
    outs, status, sims, times, iters = [], [], [], [], []
    for s in range(0, P, batch):
        sl = slice(s, min(P, s + batch))
        if reg_cfg.mode == "independent":
            pm = PoseModel.independent(T0[sl], center)
        else:
            d = None
            if not case.fixed:
                if case.eps_true is None:
                    raise ValueError(
                        "--mode joint needs known twists between the views (simulated temporal pairs)"
                    )
                d = case.eps_true[sl] - case.eps_true[sl][:, :1]
            pm = (
                PoseModel.tied_from_twists(eps_hat[sl], A, refs, d)
                if eps_hat is not None
                else PoseModel.tied_from_poses(T0[sl], A, refs, d)
            )
        if progress is not None:
            progress.label = f"pairs {sl.start + 1}-{sl.stop} of {P}"
        res = register(
            volume,
            scene.affine,
            case.detector,
            case.images[sl].to(scene.device),
            pm,
            reg_cfg,
            method=method,
            progress=progress,
        )
        outs.append(res.T_world_from_cam)
        status += [
            [f"{st}: {r}" if r else st for st, r in zip(sr, rr)] for sr, rr in zip(res.status, res.reasons)
        ]
        sims.append(torch.stack([res.similarity_initial, res.similarity], -1))
        times.append(res.time_s)
        iters += res.iterations
    return torch.cat(outs), status, torch.cat(sims), times, iters


def _evaluate_case(case: _Case, reg_cfg, args, device, method: str, progress=None) -> list[dict[str, Any]]:
    records = []
    P = case.T_true.shape[0]
    pts = case.scene.points.cpu()
    for name, ckpt in case.methods.items():
        gen = torch.Generator().manual_seed(args.seed + 7)
        eps_hat = None
        if ckpt is None:
            center = _volume_box(tuple(case.scene.hu.shape), case.scene.affine)[0]
            rot, trans = args.init_noise
            T0 = perturb_poses(case.T_true, center, rot, trans, gen)
            stage0 = "initial"
        else:
            model = load_regressor(ckpt, device)
            size = ckpt["config"].detector.size
            flat = case.images.reshape(P * 2, *case.images.shape[2:]).to(device)
            eps_hat = torch.cat(
                [predict_twists(model, flat[s : s + 64], size) for s in range(0, P * 2, 64)]
            ).cpu()
            eps_hat = eps_hat.reshape(P, 2, 6)
            T0 = case.scene.poses(eps_hat.to(case.scene.device)).cpu().double()
            stage0 = "coarse"
        cfg_m = method_register_config(name, reg_cfg)
        t0 = time.perf_counter()
        if progress is not None:
            progress.message(f"{case.label} {name}: fine registration of {P} pairs")
        T_fine, status, sims, times, iters = _fine(case, T0, eps_hat, cfg_m, args.batch_pairs, method, progress)
        wall = time.perf_counter() - t0
        before = view_metrics(case.T_true, T0, pts, case.detector)
        after = view_metrics(case.T_true, T_fine, pts, case.detector)
        for p in range(P):
            for i in range(2):
                j = p * 2 + i
                base = {
                    "ct": case.label,
                    "method": name,
                    "pair": p,
                    "view": i,
                    "image": case.names[p][i],
                    "counted": bool(case.counted[p, i]),
                }
                records.append(
                    {**base, "stage": stage0, **{k: v[j] for k, v in before.items()}, "status": "ok"}
                )
                records.append(
                    {
                        **base,
                        "stage": "fine",
                        **{k: v[j] for k, v in after.items()},
                        "status": status[p][i].split(":")[0],
                        "reason": status[p][i].partition(": ")[2],
                        "similarity_initial": float(sims[p, i, 0]),
                        "similarity": float(sims[p, i, 1]),
                        "iterations": iters[p],
                    }
                )
        counted = int(case.counted.sum())
        print(
            f"[mvreg.evaluate] {case.label} {name}: {P} pairs, {counted} X-rays counted | "
            f"{registration_label(cfg_m, case.fixed)} | fine registration {wall:.1f} s "
            f"({sum(times) / max(P, 1):.2f} s of optimisation per pair in batches of {args.batch_pairs})",
            flush=True,
        )
    return records


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m mvreg.evaluate",
        description=(
            "Evaluate coarse (regressor) and fine registration on random same-CT pairs of simulated X-rays (or "
            "DeepFluoro's real ones) and write Markdown / JSON tables shaped like the paper's Tables I and II."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    m = p.add_argument_group("methods")
    m.add_argument("--cross", nargs="+", metavar="PT", help="cross-view checkpoints (model.pt), one per CT")
    m.add_argument(
        "--diffpose",
        nargs="+",
        metavar="PT",
        help="DiffPose baseline checkpoints (mvreg.train --single-view), one per CT; refined with DiffPose's "
        "test-time recipe (--preset diffpose), independently per view",
    )
    m.add_argument(
        "--single",
        nargs="+",
        metavar="PT",
        help="single-view ablation checkpoints (mvreg.train --single-view ablation: ours without the cross "
        "term), one per CT; refined like the cross-view model",
    )
    m.add_argument(
        "--init-noise",
        metavar="DEG,MM",
        help="no regressor: start fine registration from the true poses perturbed by N(0, DEG²) per rotation "
        "component and N(0, MM²) per translation component",
    )
    d = p.add_argument_group("data")
    d.add_argument(
        "--pairs", type=int, default=10, help="random pairs per CT (simulated X-rays; both views counted)"
    )
    d.add_argument(
        "--pairs-per-image",
        type=int,
        default=1,
        help="real X-rays: pairs per X-ray, each with a random partner of the same specimen, the X-ray counted "
        "in its own pairs (1: the paper's count); 0: disjoint random pairs, every X-ray once",
    )
    d.add_argument("--seed", type=int, default=2024, help="seed of the pairs, the degradations and the noise")
    d.add_argument(
        "--deepfluoro",
        metavar="H5",
        help="evaluate on DeepFluoro's real X-rays (checkpoints trained on its specimens; or --specimens)",
    )
    d.add_argument(
        "--specimens", metavar="LIST", help="with --deepfluoro and --init-noise: specimens, e.g. 1,2,3"
    )
    d.add_argument("--phantom-seeds", default="0", help="without checkpoints: phantom CTs, e.g. 0,1,2")
    d.add_argument(
        "--phantom-shape", type=int, default=64, help="without checkpoints: phantom voxels per side"
    )
    d.add_argument("--size", type=int, default=64, help="without checkpoints: detector pixels per side")
    d.add_argument(
        "--fixed-views", action="store_true", help="without checkpoints: pairs are a fixed PA + LAT rig"
    )
    s = p.add_argument_group("simulated X-rays")
    deg = Degradation()
    s.add_argument(
        "--photons", type=float, default=deg.photons, help="photons per unattenuated pixel (0: no noise)"
    )
    s.add_argument("--blur", type=float, default=deg.blur_sigma, help="detector blur sigma, px (0: none)")
    s.add_argument(
        "--gamma", default=",".join(str(g) for g in deg.gamma), help="gamma range LOW,HIGH ('none')"
    )
    s.add_argument(
        "--contrast", default=",".join(str(c) for c in deg.contrast), help="contrast range ('none')"
    )
    s.add_argument(
        "--collimation", type=float, default=deg.collimation, help="max shutter margin per side (0: none)"
    )
    s.add_argument("--clean", action="store_true", help="no degradations at all")
    s.add_argument(
        "--sim-intensity",
        choices=("mu", "diffdrr"),
        default="mu",
        help="mu: physical attenuation and Beer-Lambert; diffdrr: the training density",
    )
    s.add_argument("--sim-bone", type=float, default=1.0, help="bone multiplier of the simulated X-rays")
    s.add_argument("--oversample", type=int, default=1, help="render at k x the resolution and average down")
    _add_register_options(p, simulated=True)
    o = p.add_argument_group("output")
    o.add_argument("--out", default="runs/evaluate", metavar="DIR", help="results.json and tables.md go here")
    o.add_argument("--batch-pairs", type=int, default=16, help="pairs registered together in one batch")
    o.add_argument("--figures", action="store_true", help="box plot and overlays (needs matplotlib)")
    o.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:K")
    o.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: default)")
    o.add_argument(
        "--progress",
        choices=("auto", "on", "off"),
        default="auto",
        help="progress lines on stderr (auto: only on a terminal)",
    )
    p.add_argument(
        "--config",
        metavar="FILE",
        help="TOML, YAML or JSON file of options (option = value, top level or under [evaluate]); "
        "options given on the command line win",
    )
    return p


def _range(text: str, what: str):
    if text is None or str(text).lower() == "none":
        return None
    try:
        lo, hi = (float(x) for x in str(text).split(","))
    except ValueError:
        raise ValueError(f"--{what} must be LOW,HIGH or 'none', got {text!r}") from None
    return (lo, hi)


def _degradation(args) -> Degradation:
    if args.clean:
        return Degradation.none()
    return Degradation(
        photons=args.photons or None,
        blur_sigma=args.blur or None,
        gamma=_range(args.gamma, "gamma"),
        contrast=_range(args.contrast, "contrast"),
        collimation=args.collimation or None,
    )


def _cases(args, device) -> list[_Case]:
    """Build one case per CT from the checkpoints (or the phantom / DeepFluoro specimens for --init-noise)."""
    from . import config as C
    from .scene import build_scene_from_config

    if args.init_noise is not None and (args.cross or args.single or args.diffpose):
        raise ValueError("--init-noise replaces the regressors: give it without --cross / --single / --diffpose")
    cross, single, diffpose = list(args.cross or []), list(args.single or []), list(args.diffpose or [])
    if args.init_noise is None and not cross and not single and not diffpose:
        default = Path("runs/mvreg/model.pt")
        if not default.is_file():
            raise ValueError(
                "no regressor given: pass --cross / --single checkpoints (python -m mvreg.train writes "
                "runs/mvreg/model.pt), or --init-noise DEG,MM to evaluate fine registration alone"
            )
        cross = [str(default)]
    counts = {k: len(v) for k, v in (("--cross", cross), ("--single", single), ("--diffpose", diffpose)) if v}
    if len(set(counts.values())) > 1:
        raise ValueError(f"give one checkpoint per CT for every method: {counts}")
    degradation = _degradation(args)
    entries = []  # (cfg, {method: ckpt or None})
    if args.init_noise is not None:
        if args.deepfluoro:
            if not args.specimens:
                raise ValueError("--deepfluoro with --init-noise needs --specimens, e.g. 1,2,3,4,5,6")
            for sp in args.specimens.split(","):
                cfg = C.preset("cpu")
                cfg.data.volume, cfg.data.specimen = args.deepfluoro, sp.strip()
                cfg.detector.size = args.size
                entries.append((cfg.validate(), {"perturbed truth": None}))
        else:
            for seed in args.phantom_seeds.split(","):
                cfg = C.preset("cpu")
                cfg.data.phantom_seed = int(seed)
                cfg.data.phantom_shape = (args.phantom_shape,) * 3
                cfg.detector.size = args.size
                if args.fixed_views:
                    cfg.sampling.mode = "fixed"
                entries.append((cfg.validate(), {"perturbed truth": None}))
    else:
        n = max(len(cross), len(single), len(diffpose))
        for k in range(n):
            methods = {}
            if diffpose:
                methods[DIFFPOSE_METHOD] = load_checkpoint(diffpose[k])
            if single:
                methods[ABLATION_METHOD] = load_checkpoint(single[k])
            if cross:
                methods["cross-view"] = load_checkpoint(cross[k])
            ref = next(iter(methods.values()))
            cfg = C.from_dict(C.to_dict(ref["config"]))
            if args.deepfluoro and str(cfg.data.volume or "").lower().endswith((".h5", ".hdf5")):
                cfg.data.volume = args.deepfluoro
            entries.append((cfg.validate(), methods))
    cases = []
    for idx, (cfg, methods) in enumerate(entries, start=1):
        scene = build_scene_from_config(cfg, device)
        for ck in methods.values():
            if ck is None:
                continue
            check_ct(ck["reference"], scene, ck["path"])
            check_geometry(
                detector_from_dict(ck["reference"]["detector"]),
                scene.detector,
                what=f"{cfg.data.volume or 'the phantom'}",
            )
            if ck["config"].sampling.mode != cfg.sampling.mode:
                raise ValueError(
                    f"{ck['path']}: trained for {ck['config'].sampling.mode} views, unlike the others"
                )
        label = f"CT{idx}"
        fixed = cfg.sampling.mode == "fixed"
        if args.deepfluoro and str(cfg.data.volume or "").lower().endswith((".h5", ".hdf5")):
            images, T, det, names, counted = deepfluoro_pairs(
                cfg.data.volume, cfg.data.specimen, cfg.detector.size, args.seed + idx, args.pairs_per_image
            )
            if fixed:
                raise ValueError(
                    "DeepFluoro's X-rays are temporal views: use a checkpoint trained with mode temporal"
                )
            for ck in methods.values():
                if ck is not None:
                    check_geometry(
                        detector_from_dict(ck["reference"]["detector"]), det, what="the preprocessed X-rays"
                    )
            cases.append(_Case(label, scene, det, images, T, None, counted, names, methods, False))
            continue
        gen = torch.Generator().manual_seed(args.seed + 1000 * idx)
        eps, T = sample_pairs(scene, cfg.sampling, args.pairs, gen)
        images = simulate_images(
            scene,
            T,
            degradation,
            generator=gen,
            intensity=args.sim_intensity,
            bone_multiplier=args.sim_bone,
            oversample=args.oversample,
        )
        names = [[f"{label}/pair{p:03d}/view{i}" for i in range(2)] for p in range(args.pairs)]
        counted = torch.ones(args.pairs, 2, dtype=torch.bool)
        cases.append(_Case(label, scene, scene.detector, images, T, eps, counted, names, methods, fixed))
    return cases


def _figures(out: Path, summary, records) -> None:
    from .viz import require_matplotlib

    plt = require_matplotlib()
    methods, stages = summary["methods"], summary["stages"]
    fig, ax = plt.subplots(figsize=(1.6 + 1.4 * len(methods) * len(stages), 4))
    data, labels = [], []
    for m in methods:
        for s in stages:
            data.append(
                [r["mtre_3d_mm"] for r in records if r["method"] == m and r["stage"] == s and r["counted"]]
            )
            labels.append(f"{m}\n{s}")
    # matplotlib 3.9 renamed boxplot's labels= to tick_labels= (and later removed labels=)
    kw = "tick_labels" if "tick_labels" in inspect.signature(ax.boxplot).parameters else "labels"
    ax.boxplot(data, showfliers=True, **{kw: labels})
    ax.set_yscale("log")
    ax.axhline(1.0, color="gray", lw=0.8, ls="--")
    ax.set_ylabel("3D mTRE (mm)")
    fig.tight_layout()
    tmp = out / f".mtre_boxplot.tmp{os.getpid()}.png"
    fig.savefig(tmp, dpi=120)
    os.replace(tmp, out / "mtre_boxplot.png")
    plt.close(fig)


def run(args) -> dict[str, Any]:
    from ._cli import parse_device as _device

    if args.threads:
        torch.set_num_threads(args.threads)
    if args.init_noise is not None:
        try:
            args.init_noise = tuple(float(x) for x in str(args.init_noise).split(","))
            assert len(args.init_noise) == 2
        except (ValueError, AssertionError):
            raise ValueError(f"--init-noise must be DEG,MM, got {args.init_noise!r}") from None
    if args.pairs < 1 or args.batch_pairs < 1:
        raise ValueError("--pairs and --batch-pairs must be >= 1")
    device = _device(args.device)
    # The DRRs of fine registration: on simulated X-rays the renderer knows the simulation's physics (μ from
    # HU, its bone contrast) and only the degradations differ; on real X-rays DiffPose's density at 2.5.
    if args.drr_intensity is None:
        args.drr_intensity = "diffdrr" if args.deepfluoro else args.sim_intensity
    if args.bone_multiplier is None:
        args.bone_multiplier = 2.5 if args.deepfluoro else args.sim_bone
    if args.border is None:  # simulated shutters cover at most --collimation of each side
        args.border = 0.0 if (args.deepfluoro or args.clean) else float(args.collimation or 0.0)
    reg_cfg = register_config_from_args(args)
    t0 = time.perf_counter()
    cases = _cases(args, device)
    records = []
    progress = Progress("mvreg.evaluate", getattr(args, "progress", "auto"))
    for case in cases:
        records += _evaluate_case(case, reg_cfg, args, device, case.scene.drr.method, progress)
    summary = aggregate(records)
    labels = {c.label: f"{c.label} ({c.scene.source})" for c in cases}
    fixed = any(c.fixed for c in cases)
    setting = {m: registration_label(method_register_config(m, reg_cfg), fixed) for m in summary["methods"]}
    tables = (
        "Fine registration (preset " + args.preset + "):\n\n"
        + "".join(f"- {m}: {lab}\n" for m, lab in setting.items())
        + "\n"
        + markdown_tables(summary, labels)
    )
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    doc = {
        "format": RESULTS_FORMAT,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "command": "python -m mvreg.evaluate " + " ".join(sys.argv[1:]),
        "wall_s": time.perf_counter() - t0,
        "machine": _machine(device),
        "cts": {c.label: c.scene.source for c in cases},
        "metrics": {k: {"label": lab, "unit": u} for k, (lab, u) in METRICS.items()},
        "register": asdict(reg_cfg),
        "register_preset": args.preset,
        "registration_by_method": setting,
        "pairs_per_image": None if not args.deepfluoro else args.pairs_per_image,
        "simulation": None
        if args.deepfluoro
        else {
            **asdict(_degradation(args)),
            "intensity": args.sim_intensity,
            "bone_multiplier": args.sim_bone,
            "oversample": args.oversample,
        },
        "init_noise": args.init_noise,
        "pairs": args.pairs,
        "seed": args.seed,
        "summary": summary,
        "views": records,
        "tables_markdown": tables,
    }
    write_json_atomic(out / "results.json", doc)
    header = (
        f"<!-- python -m mvreg.evaluate {' '.join(sys.argv[1:])} | {doc['machine']['device_name']} | "
        f"{doc['created']} -->\n\n"
    )
    write_text_atomic(out / "tables.md", header + tables)
    if args.figures:
        try:
            _figures(out, summary, records)
        except ImportError as exc:
            print(f"mvreg.evaluate: figures skipped: {exc}", file=sys.stderr)
    return doc


def _machine(device: torch.device) -> dict[str, Any]:
    import warp

    info = {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "warp": warp.__version__,
        "cpu_count": os.cpu_count(),
        "torch_threads": torch.get_num_threads(),
        "device": str(device),
        "device_name": platform.processor() or platform.machine(),
    }
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    info["device_name"] = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    if device.type == "cuda":
        info["device_name"] = torch.cuda.get_device_name(device)
    return info


def main(argv: list[str] | None = None) -> int:
    """Exit status 0 on success (failed registrations are counted in the tables), 2 on bad input."""
    parser = build_parser()
    try:
        argv = argv_with_config(parser, argv, "evaluate")
    except (FileNotFoundError, ValueError) as exc:
        print(f"mvreg.evaluate: error: {exc}", file=sys.stderr)
        return 2
    args = parser.parse_args(argv)
    try:
        doc = run(args)
    except (FileNotFoundError, ValueError, ImportError) as exc:
        print(f"mvreg.evaluate: error: {exc}", file=sys.stderr)
        return 2
    if hasattr(sys.stdout, "reconfigure"):  # a C locale's stdout is ASCII; the tables hold ± and —
        sys.stdout.reconfigure(errors="replace")
    print(doc["tables_markdown"])
    print(f"[mvreg.evaluate] wrote {Path(args.out) / 'results.json'} and tables.md ({doc['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
