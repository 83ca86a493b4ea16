"""One CT's evaluation (a case): each method's coarse stage, then fine registration of every pair, measured."""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Any

import torch

from ..files.checkpoints import load_regressor
from ..metrics import body_coverage
from ..register import (
    REGISTER_PRESETS,
    PoseModel,
    RegisterConfig,
    predict_twists,
    register,
    registration_bone,
    registration_volume,
)
from ..register.starts import start_model
from ..sampling import volume_center
from .tables import view_metrics

#: Method names in the tables: DiffPose's single-view recipe, and our own model without its cross-view term.
DIFFPOSE_METHOD = "DiffPose (single-view)"


ABLATION_METHOD = "single-view ablation (ours, no cross term)"


def perturb_poses(T: torch.Tensor, center, rot_deg: float, trans_mm: float, generator: torch.Generator):
    """Poses ``(..., 4, 4)`` perturbed about ``center`` (world mm) in their own camera axes: a twist with
    rotation components ``N(0, rot_deg²)`` (degrees) and translation components ``N(0, trans_mm²)`` (mm)."""
    T = torch.as_tensor(T, dtype=torch.float64)
    flat = T.reshape(-1, 4, 4)
    std = torch.tensor([math.radians(rot_deg)] * 3 + [trans_mm] * 3, dtype=torch.float64)
    noise = torch.randn(flat.shape[0], 6, generator=generator, dtype=torch.float64) * std
    pm = PoseModel.independent(flat[None], center)
    return pm.poses(noise[None])[0].reshape(T.shape)


def registration_defaults(args) -> None:
    """Fill the registration options left unset (in place) from the X-rays: on simulated X-rays the DRRs know
    the simulation's physics (μ from HU, its bone contrast) and only the degradations differ; on real X-rays
    DiffPose's density at 2.5; the border the simulated shutters may cover."""
    if args.intensity is None:
        args.intensity = "diffdrr" if args.deepfluoro else args.sim_intensity
    if args.bone_multiplier is None:
        args.bone_multiplier = 2.5 if args.deepfluoro else args.sim_bone
    if args.border is None:  # simulated shutters cover at most --collimation of each side
        args.border = 0.0 if (args.deepfluoro or args.clean) else float(args.collimation or 0.0)


def method_register_config(method: str, reg_cfg: RegisterConfig) -> RegisterConfig:
    """The fine-registration settings of a method: DiffPose's baseline always gets DiffPose's test-time recipe
    (``diffpose`` preset, one view at a time) with this evaluation's DRR model, border, checks, returned
    iterate, trajectory and engine; the others ``reg_cfg``."""
    if method != DIFFPOSE_METHOD:
        return reg_cfg
    ours = reg_cfg.local
    base = REGISTER_PRESETS["diffpose"]
    local = dataclasses.replace(
        base.local, return_best=ours.return_best, trajectory_every=ours.trajectory_every, engine=ours.engine,
        similarity=dataclasses.replace(base.local.similarity, border=ours.similarity.border),
    )  # fmt: skip
    return dataclasses.replace(base, local=local, mode="independent", drr=reg_cfg.drr, checks=reg_cfg.checks)


@dataclass
class Case:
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


def working_case(case: Case, size: int | None) -> Case:
    """The case the fine registration sees at a working size: its X-rays resized to ``size²`` and their
    detector with them (the same field, coarser pixels; the regressor and the metrics keep the full size);
    ``None``: the case as it is."""
    from ..preprocess import resize, resize_detector

    H, W = case.images.shape[-2:]
    if size is None or (size, size) == (H, W):
        return case
    return dataclasses.replace(case, images=resize(case.images, size), detector=resize_detector(case.detector, size, size))


@dataclasses.dataclass
class FineRun:
    """The fine registration of a case's ``P`` pairs: poses ``T (P, 2, 4, 4)``, per pair and view its status
    (``"status: reason"``), similarities ``(P, 2, 2)`` initial / final, the optimisation seconds of each batch,
    the iterations per pair, the engine of each batch, the start hypotheses (or ``None``), whether each view
    ended below the retries' threshold (``None`` without retries), its verification score, how much its X-ray
    shows (``RegistrationResult.structure``), and each stage's wall time summed over the batches (s;
    ``RegistrationResult.stage_s``)."""

    T: torch.Tensor
    status: list
    sims: torch.Tensor
    times: list
    iters: list
    engines: list
    starts: list | None
    low: list
    ver: list
    structure: list
    stage_s: dict


def _fine(
    case: Case, T0: torch.Tensor, eps_hat, reg_cfg: RegisterConfig, batch: int, method: str, progress=None
) -> FineRun:
    """Fine registration of every pair of a case, ``batch`` pairs per call (each pair's result the one it gets
    alone)."""
    scene = case.scene
    P = T0.shape[0]
    volume = registration_volume(scene, reg_cfg)
    bone = registration_bone(scene) if reg_cfg.local.similarity.fit_bone else None
    outs, status, sims, times, iters, engines, starts, low, ver, shown = [], [], [], [], [], [], [], [], [], []
    stage_s: dict[str, float] = {}
    for s in range(0, P, batch):
        sl = slice(s, min(P, s + batch))
        if reg_cfg.mode == "joint" and not case.fixed and case.eps_true is None:
            raise ValueError("--mode joint needs known twists between the views (simulated temporal pairs)")
        # the simulation's twists: the temporal views' relation (oracle twists), as --mode joint uses them
        twists = None if case.fixed or case.eps_true is None else case.eps_true[sl].double()
        start = start_model(
            scene, reg_cfg, T0[sl], eps_hat=None if eps_hat is None else eps_hat[sl], fixed=case.fixed,
            twists=twists, targets=case.images[sl], detector=case.detector, volume=volume, method=method,
            bone=bone,
        )  # fmt: skip
        if start.choice is not None:
            starts += _hypotheses_record(start)
        pm = start.model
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
            bone=bone,
        )
        outs.append(res.T_world_from_cam)
        status += [
            [f"{st}: {r}" if r else st for st, r in zip(sr, rr)] for sr, rr in zip(res.status, res.reasons)
        ]
        sims.append(torch.stack([res.similarity_initial, res.similarity], -1))
        times.append(res.time_s)
        iters += res.iterations
        engines.append(res.engine)
        G, N = res.similarity.shape
        low += [[None] * N] * G if res.retries is None else res.retries["still_below"].tolist()
        ver += res.verification.tolist()
        shown += res.structure.tolist()
        for name, sec in res.stage_s.items():
            stage_s[name] = stage_s.get(name, 0.0) + sec
    return FineRun(
        torch.cat(outs), status, torch.cat(sims), times, iters, engines, starts or None, low, ver, shown, stage_s
    )


#: Pairs registered together by default (``--batch-pairs 0``): a GPU renders a larger batch in one launch per
#: step (50 temporal pairs of the chest CT in one batch: 1.50 s per pair against 1.64 s in batches of 16, one
#: H100, docs/results.md); on a CPU 16 keeps the memory down (larger CPU batches were not timed). A pair
#: registered in a batch ends as it does alone, so the batch changes the wall time only.
DEFAULT_BATCH_PAIRS = {"cuda": 64, "cpu": 16}


def batch_pairs(args, device) -> int:
    """The pairs per registration batch: ``args.batch_pairs``, or for 0 :data:`DEFAULT_BATCH_PAIRS` of the device."""
    return args.batch_pairs or DEFAULT_BATCH_PAIRS.get(torch.device(device).type, 16)


def _hypotheses_record(start) -> list:
    """Per pair and view of a cross-view start: ``{"start_hypothesis": the view whose estimate it starts from
    (or "mean"), "disagreement_mm": the partner's hypothesis' 3D distance from the view's own estimate}``."""
    chosen, gap = start.choice.chosen, start.disagreement_mm
    return [
        [{"start_hypothesis": "mean" if int(chosen[p, i]) == 2 else int(chosen[p, i]),
          "disagreement_mm": float(gap[p, i, 1 - i])} for i in range(2)]
        for p in range(chosen.shape[0])
    ]  # fmt: skip


def evaluate_case(case: Case, reg_cfg, args, device, method: str, progress=None) -> list[dict[str, Any]]:
    records = []
    P = case.T_true.shape[0]
    pts = case.scene.points.cpu()
    # how much of each X-ray shows the patient at its true pose: a view mostly outside the field cannot be
    # registered from its image, and benchmarks report such views apart (metrics.IN_FIELD_COVERAGE)
    coverage = body_coverage(case.scene.hu, case.scene.affine, case.detector, case.T_true.to(case.scene.hu.device))
    for name, ckpt in case.methods.items():
        gen = torch.Generator().manual_seed(args.seed + 7)
        eps_hat = None
        t_coarse = time.perf_counter()
        if ckpt is None:
            center = volume_center(tuple(case.scene.hu.shape), case.scene.affine)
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
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        coarse_s = time.perf_counter() - t_coarse if ckpt is not None else 0.0
        cfg_m = method_register_config(name, reg_cfg)
        t0 = time.perf_counter()
        if progress is not None:
            progress.message(f"{case.label} {name}: fine registration of {P} pairs")
        run = _fine(
            working_case(case, getattr(args, "work_size", None)), T0, eps_hat, cfg_m, batch_pairs(args, device), method,
            progress,
        )  # fmt: skip
        wall = time.perf_counter() - t0
        T_fine, status, sims, starts = run.T, run.status, run.sims, run.starts
        stage_per_pair = {k: v / P for k, v in run.stage_s.items()}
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
                    "body_coverage": float(coverage[p, i]),
                }
                records.append(
                    {
                        **base,
                        "stage": stage0,
                        **{k: v[j] for k, v in before.items()},
                        "status": "ok",
                        "wall_per_pair_s": coarse_s / P,  # the regressor's (checkpoint load included)
                    }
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
                        "iterations": run.iters[p],
                        "low_similarity": run.low[p][i],  # still below retries.below after the retries
                        "verification_score": run.ver[p][i],
                        "structure": run.structure[p][i],  # how much the X-ray shows (checks.min_structure)
                        "wall_per_pair_s": wall / P,  # fine registration of the method's pairs, per pair
                        "stage_wall_per_pair_s": stage_per_pair,  # the same, stage by stage
                        "T_world_from_cam": T_fine[p, i].tolist(),  # mm; for overlays and re-rendering
                        **(starts[p][i] if starts else {}),
                    }
                )
        counted = int(case.counted.sum())
        print(
            f"[mvreg.evaluate] {case.label} {name}: {P} pairs, {counted} X-rays counted | "
            f"{cfg_m.describe(case.fixed)} | fine registration {wall:.1f} s "
            f"({sum(run.times) / max(P, 1):.2f} s of optimisation per pair in batches of {batch_pairs(args, device)}, "
            f"{', '.join(sorted(set(run.engines)))}; per pair "
            f"{', '.join(f'{k} {v:.2f} s' for k, v in stage_per_pair.items())})",
            flush=True,
        )
    return records
