"""One CT's evaluation (a case): each method's coarse stage, then fine registration of every pair, measured."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import torch

from ..files.checkpoints import load_regressor
from ..register import (
    PoseModel,
    RegisterConfig,
    predict_twists,
    register,
    register_preset,
    registration_bone,
    registration_volume,
)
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
        max_move_mm=reg_cfg.max_move_mm,
        min_field_fraction=reg_cfg.min_field_fraction,
        engine=reg_cfg.engine,
    )


def _grid_label(cfg: RegisterConfig, points: int) -> str:
    """The translation grid of ``points`` per axis, as :func:`registration_label` names it."""
    return (
        f"a translation grid of {points}³ ({cfg.global_grid_mm:g} mm, 1/{cfg.global_grid_scale}, "
        f"{cfg.global_grid_keep} maxima)"
    )


def registration_label(cfg: RegisterConfig, fixed: bool) -> str:
    """One line naming a fine-registration setting; the joint mode of temporal views is marked "oracle twists"
    (it is given the true twists between the views, which real pairs do not have)."""
    mode = cfg.mode
    if mode == "joint":
        mode = "joint through the fixed rig" if fixed else "joint, oracle twists"
    scales = ",".join(str(f) for f in cfg.scales)
    if cfg.scale_shares is not None or cfg.scale_lr is not None:
        its = ",".join(str(n) for n in cfg.iterations_per_scale())
        scales += f" ({its} iterations, lr x{','.join(f'{x:g}' for x in cfg.lr_per_scale())})"
    if cfg.carry_moments and len(cfg.scales) > 1:
        scales += " (Adam carried over)"
    return (
        f"{mode}, {cfg.similarity}, schedule {cfg.schedule}, scales {scales}, lr {cfg.lr_rot:g} / {cfg.lr_trans:g}, "
        f"{cfg.iterations} iterations"
        + (
            f", {cfg.restarts} restarts ({cfg.restart_rot_deg:g}°, {cfg.restart_trans_mm:g} mm)"
            if cfg.restarts
            else ""
        )
        + (
            f", global stage {cfg.global_candidates} x {cfg.global_rounds} rounds ({cfg.global_rot_deg:g}°, "
            f"{cfg.global_trans_mm:g} mm, 1/{cfg.global_scale}, keep {cfg.global_keep})"
            + (f" after {_grid_label(cfg, cfg.global_grid)}" if cfg.global_grid else "")
            if cfg.global_candidates
            else ""
        )
        + (
            f", up to {cfg.retries} retries below similarity {cfg.retry_below:g} "
            f"(spread x{cfg.retry_widen:g} each"
            + (f", {_grid_label(cfg, cfg.retry_grid)}" if cfg.retry_grid else "")
            + ")"
            if cfg.retries
            else ""
        )
        + (", bone contrast fitted" if cfg.fit_bone else "")
        + (
            ", starts chosen among the cross-view hypotheses" + ("" if fixed else " (oracle twists)")
            if cfg.hypotheses == "cross"
            else ""
        )
        + f", returns the {cfg.returned_iterate}"
    )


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


def _fine(
    case: Case, T0: torch.Tensor, eps_hat, reg_cfg: RegisterConfig, batch: int, method: str, progress=None
):
    """Fine registration of every pair of a case, ``batch`` pairs per call (each pair's result the one it gets
    alone); returns (T (P, 2, 4, 4), status (P, 2), similarity (P, 2, 2): initial / final, seconds per call,
    iterations per pair, the engine of each call, the start hypotheses (or ``None``) and, per pair and view,
    whether it ended below the retries' threshold (``None`` without retries))."""
    scene = case.scene
    P = T0.shape[0]
    volume = registration_volume(scene, reg_cfg)
    bone = registration_bone(scene) if reg_cfg.fit_bone else None
    outs, status, sims, times, iters, engines, starts, low = [], [], [], [], [], [], [], []
    for s in range(0, P, batch):
        sl = slice(s, min(P, s + batch))
        twists = None
        if reg_cfg.mode == "joint" and not case.fixed:
            if case.eps_true is None:
                raise ValueError("--mode joint needs known twists between the views (simulated temporal pairs)")
            twists = case.eps_true[sl]
        T0_sl, eps_sl = T0[sl], None if eps_hat is None else eps_hat[sl]
        if eps_sl is not None and reg_cfg.hypotheses == "cross":
            eps_sl, picked = _cross_view_starts(case, sl, eps_sl, reg_cfg, volume, bone, method)
            T0_sl = scene.poses(eps_sl.to(scene.device)).cpu().double()
            starts += picked
        pm = PoseModel.for_scene(scene, T0_sl, mode=reg_cfg.mode, fixed=case.fixed, twists=twists,
                                 eps_hat=eps_sl)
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
    return torch.cat(outs), status, torch.cat(sims), times, iters, engines, starts or None, low


def _cross_view_starts(case: Case, sl: slice, eps_hat, reg_cfg: RegisterConfig, volume, bone, method: str):
    """``reg_cfg.hypotheses = "cross"``: the pairs ``sl``'s starts chosen among both views' estimates through
    the views' relation (:func:`mvreg.register.hypotheses.choose_twists`). Returns the start twists
    ``(p, 2, 6)`` and, per pair and view, ``{"start_hypothesis": the view whose estimate it starts from (or
    "mean"), "disagreement_mm": the partner's hypothesis' 3D distance from the view's own estimate}``."""
    from ..register.hypotheses import choose_for_scene

    scene = case.scene
    offsets = None
    if not case.fixed:
        if case.eps_true is None:
            raise ValueError(
                "--hypotheses cross needs the views' relation: a fixed rig or the temporal views' twists"
            )
        tw = case.eps_true[sl].double()
        offsets = tw - tw[:, :1]  # the oracle twists between the views, as --mode joint uses them
    choice, gap = choose_for_scene(scene, volume, case.detector, case.images[sl].to(scene.device), eps_hat,
                                   reg_cfg, offsets=offsets, method=method, bone=bone)  # fmt: skip
    picked = [
        [
            {"start_hypothesis": "mean" if int(choice.chosen[p, i]) == 2 else int(choice.chosen[p, i]),
             "disagreement_mm": float(gap[p, i, 1 - i])}
            for i in range(2)
        ]
        for p in range(eps_hat.shape[0])
    ]  # fmt: skip
    return choice.eps_start, picked


def evaluate_case(case: Case, reg_cfg, args, device, method: str, progress=None) -> list[dict[str, Any]]:
    records = []
    P = case.T_true.shape[0]
    pts = case.scene.points.cpu()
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
        T_fine, status, sims, times, iters, engines, starts, low = _fine(
            case, T0, eps_hat, cfg_m, args.batch_pairs, method, progress
        )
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
                        "iterations": iters[p],
                        "low_similarity": low[p][i],  # still below --retry-below after the retries
                        "wall_per_pair_s": wall / P,  # fine registration of the method's pairs, per pair
                        "T_world_from_cam": T_fine[p, i].tolist(),  # mm; for overlays and re-rendering
                        **(starts[p][i] if starts else {}),
                    }
                )
        counted = int(case.counted.sum())
        print(
            f"[mvreg.evaluate] {case.label} {name}: {P} pairs, {counted} X-rays counted | "
            f"{registration_label(cfg_m, case.fixed)} | fine registration {wall:.1f} s "
            f"({sum(times) / max(P, 1):.2f} s of optimisation per pair in batches of {args.batch_pairs}, "
            f"{', '.join(sorted(set(engines)))})",
            flush=True,
        )
    return records
