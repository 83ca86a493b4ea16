"""The ``python -m mvreg.register`` command line: read the checkpoint, CT, X-rays and initial poses, run
:func:`mvreg.register.register`, write the result JSON.

Over 500 lines: one command whose reading of the inputs (images, detector, poses, checkpoint, DICOM tags), pose
models and result documents serve both a single group of views and a batch of pair folders (``--pairs``)."""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch

from .._cli import HelpFormatter, Progress, add_run_options, parse_and_run
from ..files.atomic import write_json_atomic
from ..files.checkpoints import load_checkpoint, load_regressor
from ..files.geometry import detector_dict, detector_from_dict, read_json, read_poses, read_twists
from .coarse import check_ct, check_geometry, predict_twists
from .config import RESULT_FORMAT, RegisterConfig
from ..sampling import volume_center
from .problem import registration_bone, registration_volume
from .options import (
    add_register_options,
    apply_structure_options,
    check_register_options,
    chosen_preset,
    register_config_from_args,
)
from .poses import PoseModel
from .pairs import pair_args, pair_folders
from .pipeline import register
from .starts import start_model

__all__ = ["build_parser", "main", "read_poses", "run", "simulation_physics"]


# ----------------------------------------------------------------------------------------------------------
# command line
# ----------------------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m mvreg.register",
        description=(
            "Register one or more X-rays to a CT: initial poses from a trained regressor (--checkpoint) or given "
            "(--init-poses), then the paper's multi-view fine registration. Writes a JSON file with every view's "
            "T_world_from_cam (mm), similarity, iterations, time and trajectory. See docs/registration.md."
        ),
        formatter_class=HelpFormatter,
    )
    src = p.add_argument_group("initialisation")
    src.add_argument(
        "--checkpoint", metavar="PT", help="mvreg.train model.pt / last.pt: the coarse poses (and CT)"
    )
    src.add_argument(
        "--init-from-dicom",
        action="store_true",
        help="initial poses from the DICOM X-rays' C-arm tags (positioner angles, source-patient distance); "
        "convention in mvreg.carm",
    )
    src.add_argument(
        "--isocenter", metavar="X,Y,Z", help="with --init-from-dicom: the C-arm isocentre, world mm (default: CT centre)"
    )
    src.add_argument(
        "--init-poses",
        metavar="JSON",
        help="initial T_world_from_cam per view (mvreg.simulate / register JSON)",
    )
    ct = p.add_argument_group("CT (default: the checkpoint's, else the built-in phantom)")
    ct.add_argument(
        "--volume", metavar="PATH", help="CT in HU: NIfTI, or with the formats extra a DICOM series folder, NRRD, MHA / MHD; or a DeepFluoro .h5 file (with --specimen)"
    )
    ct.add_argument("--specimen", metavar="ID", help="DeepFluoro specimen: paper number 1-6 or group name")
    ct.add_argument(
        "--landmarks", metavar="PATH",
        help="landmarks for errors and figures, world mm: CSV 'name,x,y,z', JSON, or 3D Slicer markups "
        "(.mrk.json, .fcsv; LPS or RAS as the file states)"
    )
    ct.add_argument("--mask", metavar="SEG", help="a label volume (integer labels) on the CT's voxel grid: the DRRs render only the structures --labels names (default: the checkpoint's)")
    ct.add_argument("--labels", metavar="K,K,...", help="with --mask: the labels to render (default: every nonzero one)")
    ct.add_argument("--phantom-shape", type=int, default=64, help="phantom voxels per side (no checkpoint)")
    ct.add_argument("--phantom-seed", type=int, default=0, help="phantom seed (no checkpoint)")
    im = p.add_argument_group("X-rays")
    im.add_argument("--images", nargs="+", metavar="FILE", help=".npy, 16-bit .png / .tif, or .dcm (pydicom)")
    im.add_argument(
        "--pairs",
        nargs="+",
        metavar="DIR",
        help="register many pairs in one batch: pair folders (view*.npy / .png / .tif / .dcm, optional truth.json "
        "and detector.json, as mvreg.simulate writes them, and without --checkpoint the initial poses init.json), "
        "or a folder of such "
        "folders; --init-poses / --true-poses / --twists / --detector then name files inside each pair folder. "
        "Writes one document with every pair's result; each pair's result is the one it gets alone",
    )
    im.add_argument(
        "--projections",
        metavar="I,J",
        help="DeepFluoro projection numbers of --specimen (images, detector, truth)",
    )
    im.add_argument(
        "--detector",
        metavar="JSON",
        help="the images' detector {height, width, sdd, row_spacing, col_spacing, cx, cy} (mm, px); default: "
        "DICOM tags, else the checkpoint's detector",
    )
    im.add_argument(
        "--preprocess",
        choices=("auto", "deepfluoro", "none"),
        default="auto",
        help="deepfluoro: crop 1436, blur 5x5 s=1, log(65487) - log(I), min-max (DiffPose); none: min-max only; "
        "auto: deepfluoro for --projections, none otherwise",
    )
    im.add_argument("--crop", type=int, help="centre-crop to this many pixels (overrides the recipe)")
    im.add_argument("--blur", type=float, help="Gaussian blur sigma, px (overrides the recipe; 0: none)")
    im.add_argument("--log-i0", type=float, help="log transform with this I0 (overrides the recipe)")
    im.add_argument("--no-log", action="store_true", help="no log transform (images already line integrals)")
    im.add_argument(
        "--size", type=int, help="working resolution, px (default: the checkpoint's, else the images')"
    )
    tie = p.add_argument_group("views")
    tie.add_argument(
        "--fixed-views",
        action="store_true",
        help="the two views are a fixed PA + LAT rig (rotated by --theta)",
    )
    tie.add_argument("--theta", type=float, default=90.0, help="rig angle between the fixed views, degrees")
    tie.add_argument(
        "--twists",
        metavar="JSON",
        help="known per-view twists of temporal views ('twists' of mvreg.simulate's truth): oracle twists, "
        "which real pairs do not have",
    )
    add_register_options(p)
    out = p.add_argument_group("output")
    out.add_argument(
        "--true-poses", metavar="JSON", help="true poses: report errors (3D mTRE, mean projection distance, DiffPose evaluator, rotation ...)"
    )
    out.add_argument(
        "--out", default="runs/register/result.json", metavar="JSON", help="result file (atomic)"
    )
    out.add_argument("--figures", metavar="DIR", help="PNG figures (needs matplotlib)")
    out.add_argument("--method", choices=("siddon", "trilinear"), help="renderer (default: the checkpoint's)")
    add_run_options(out, p, "register")
    # Unset unless given: by default the DRR matches the physics a simulation's truth.json records.
    p.set_defaults(intensity=None, bone_multiplier=None)
    return p


def _device(name: str) -> torch.device:
    from .._cli import parse_device

    return parse_device(name)


def _scene_config(args, ckpt):
    """The training config whose data / detector / sampling sections describe the CT (checkpoint or CLI)."""
    from .. import training_config as C

    cfg = ckpt["config"] if ckpt is not None else C.preset("cpu")
    cfg = C.from_dict(C.to_dict(cfg))  # a copy
    if args.volume is not None:
        cfg.data.volume = args.volume
        cfg.data.specimen = args.specimen
    elif args.specimen is not None:
        raise ValueError("--specimen needs --volume FILE.h5 (the DeepFluoro file)")
    if args.landmarks is not None:
        cfg.data.landmarks = args.landmarks
    if ckpt is None:
        cfg.data.phantom_shape = (args.phantom_shape,) * 3
        cfg.data.phantom_seed = args.phantom_seed
        if args.fixed_views:
            cfg.sampling.mode = "fixed"
            cfg.sampling.fixed_theta = math.radians(args.theta)
    if args.method is not None:
        cfg.data.method = args.method
    apply_structure_options(cfg, args)
    return cfg.validate()



def _load_views(args, scene, ckpt):
    """Images ``(N, H, W)`` as read, their detector, names, truth poses or None, preprocessing recipe."""
    from .. import preprocess as P

    truth = None
    if args.projections is not None:
        from ..data.deepfluoro import DeepFluoroFile

        if args.images:
            raise ValueError("give either --images or --projections, not both")
        if args.volume is None or args.specimen is None:
            raise ValueError("--projections needs --volume FILE.h5 and --specimen")
        ids = [int(s) for s in args.projections.split(",") if s.strip()]
        with DeepFluoroFile(args.volume) as f:
            projs = [f.projection(args.specimen, i) for i in ids]
        dets = {(p.detector.cx, p.detector.cy) for p in projs}
        if len(dets) != 1:
            raise ValueError(
                "the projections' principal points differ after their rotations; register them apart"
            )
        images = [torch.from_numpy(p.image) for p in projs]
        detector = projs[0].detector
        names = [f"{projs[0].specimen}/{p.index:03d}" for p in projs]
        truth = torch.stack([p.T_world_from_cam for p in projs])
        recipe = P.DEEPFLUORO if args.preprocess in ("auto", "deepfluoro") else P.NONE
    else:
        if not args.images:
            raise ValueError("give the X-rays: --images FILE [FILE ...] (or DeepFluoro --projections)")
        loaded = [P.load_image(f) for f in args.images]
        images = [torch.from_numpy(a) for a, _ in loaded]
        names = [Path(f).name for f in args.images]
        shapes = {tuple(a.shape) for a in images}
        if len(shapes) != 1:
            raise ValueError(f"the images must share one size, got {sorted(shapes)}")
        if args.detector is not None:
            detector = detector_from_dict(read_json(args.detector, "detector file"))
        elif all("sdd" in m and "row_spacing" in m for _, m in loaded):
            import warp_drr

            m = loaded[0][1]
            detector = warp_drr.Detector(
                m["height"], m["width"], m["sdd"], m["row_spacing"], m["col_spacing"]
            )
        elif ckpt is not None:
            detector = scene.detector
        else:
            raise ValueError("the images' detector geometry is unknown: give --detector JSON")
        recipe = P.DEEPFLUORO if args.preprocess == "deepfluoro" else P.NONE
    recipe = dataclasses.replace(recipe)
    if args.crop is not None:
        recipe.crop = args.crop
    if args.blur is not None:
        recipe.blur_sigma = args.blur or None
    if args.log_i0 is not None:
        recipe.log_i0 = args.log_i0
    if args.no_log:
        recipe.log_i0 = None
    if args.size is not None:
        recipe.size = args.size
    elif ckpt is not None:
        recipe.size = ckpt["config"].detector.size
    stack = torch.stack(images)
    if tuple(stack.shape[-2:]) != (detector.height, detector.width):
        raise ValueError(
            f"the images are {stack.shape[-2]}x{stack.shape[-1]} pixels but the detector is "
            f"{detector.height}x{detector.width}"
        )
    if args.true_poses is not None:
        truth = read_poses(args.true_poses, len(images))
    return stack, detector, names, truth, recipe


def _errors_json(T_true, T_est, scene, detector) -> list[dict[str, float]]:
    from .. import metrics as M

    e = M.pose_errors(T_true, T_est, scene.points, detector)
    return [{k: float(v[i]) for k, v in e.items()} for i in range(T_true.shape[0])]


def _poses_from_dicom(args, scene) -> torch.Tensor:
    """``--init-from-dicom``: each image's pose ``(N, 4, 4)`` from its C-arm tags (:mod:`mvreg.carm`), about
    ``--isocenter`` (world mm) or the CT centre."""
    from ..carm import carm_from_dicom, pose_from_carm

    if args.projections is not None or not args.images:
        raise ValueError("--init-from-dicom needs the X-rays as DICOM files (--images a.dcm b.dcm)")
    if args.isocenter is not None:
        try:
            iso = torch.tensor([float(v) for v in args.isocenter.split(",")], dtype=torch.float64)
            assert iso.shape == (3,) and torch.isfinite(iso).all()
        except (ValueError, AssertionError):
            raise ValueError(f"--isocenter must be X,Y,Z (world mm), got {args.isocenter!r}") from None
    else:
        iso = volume_center(tuple(scene.hu.shape), scene.affine)
    poses = []
    for f in args.images:
        g = carm_from_dicom(f)
        poses.append(pose_from_carm(g["primary_deg"], g["secondary_deg"], g["sod_mm"], iso, world=scene.world))
    return torch.stack(poses)


def simulation_physics(path) -> dict[str, Any] | None:
    """The ``"physics"`` record of an ``mvreg.simulate`` ``truth.json`` (``{"intensity": "mu",
    "bone_multiplier": 1.0, ...}``: what its X-rays integrate), or ``None`` when the file has none."""
    data = read_json(path, "poses file")
    phys = data.get("physics") if isinstance(data, dict) else None
    if phys is None:
        return None
    if not isinstance(phys, dict) or phys.get("intensity") not in ("diffdrr", "mu"):
        raise ValueError(f"{path}: 'physics' must name an intensity 'diffdrr' or 'mu', got {phys!r}")
    try:
        phys["bone_multiplier"] = float(phys.get("bone_multiplier", 1.0))
    except (TypeError, ValueError):
        raise ValueError(f"{path}: physics.bone_multiplier must be a number, got {phys!r}") from None
    return phys


def _physics_defaults(args: argparse.Namespace) -> None:
    """Fill an unset ``--intensity`` / ``--bone-multiplier``: from the simulation's physics recorded in the
    ``--init-poses`` or ``--true-poses`` file, else the paper's defaults (DiffDRR density, bone × 2.5)."""
    phys = None
    for path in (getattr(args, "init_poses", None), getattr(args, "true_poses", None)):
        if path is not None and phys is None:
            phys = simulation_physics(path)
    d = RegisterConfig()
    if getattr(args, "intensity", None) is None:
        args.intensity = phys["intensity"] if phys else d.drr.intensity
    if getattr(args, "bone_multiplier", None) is None:
        args.bone_multiplier = phys["bone_multiplier"] if phys else d.drr.bone_multiplier


def run(args: argparse.Namespace) -> dict[str, Any]:
    """The command: returns the result document (also written to ``args.out``); with ``--pairs``, the batch
    document (:func:`_run_batch`)."""
    if getattr(args, "pairs", None):
        return _run_batch(args)
    device, reg_cfg, ckpt, cfg, scene, t0 = _setup(args)
    volume = registration_volume(scene, reg_cfg)
    pair = _prepare(args, scene, ckpt, device, reg_cfg, cfg, volume)
    setup_s = time.perf_counter() - t0
    res = _register(args, scene, pair.det, pair.images[:, None][None], pair.model, reg_cfg, cfg, volume, device)
    doc = _document(args, scene, ckpt, pair, res, 0, reg_cfg, device, setup_s)
    write_json_atomic(args.out, doc)
    if args.figures:
        from .. import viz

        try:
            viz.registration_figures(
                args.figures, scene, pair.det, pair.images, res, pair.truth, pair.names, volume
            )
        except ImportError as exc:
            print(f"mvreg.register: figures skipped: {exc}", file=sys.stderr)
    return doc


def _setup(args):
    """What every pair shares: device, registration settings, checkpoint, scene config and scene, start time."""
    from ..scene import build_scene_from_config

    if args.threads:
        torch.set_num_threads(args.threads)
    device = _device(args.device)
    _physics_defaults(args)
    check_register_options(args)  # the options' errors before any file is read
    init_dicom = getattr(args, "init_from_dicom", False)
    if args.checkpoint is None and args.init_poses is None and not init_dicom:
        raise ValueError(
            "initial poses are needed: --checkpoint (a trained regressor), --init-poses JSON or --init-from-dicom"
        )
    if init_dicom and args.init_poses is not None:
        raise ValueError("give either --init-poses or --init-from-dicom, not both")
    ckpt = (
        load_checkpoint(
            args.checkpoint,
            volume=args.volume,
            landmarks=args.landmarks,
            mask=getattr(args, "mask", None),
        )
        if args.checkpoint
        else None
    )
    cfg = _scene_config(args, ckpt)
    fixed = cfg.sampling.mode == "fixed"
    reg_cfg = register_config_from_args(args, fixed=fixed)
    args.preset = chosen_preset(args, fixed)  # recorded by name in the result documents
    t0 = time.perf_counter()
    scene = build_scene_from_config(cfg, device)
    if ckpt is not None:
        check_ct(ckpt["reference"], scene, ckpt["path"])
    return device, reg_cfg, ckpt, cfg, scene, t0


def _prepare(args, scene, ckpt, device, reg_cfg, cfg, volume) -> argparse.Namespace:
    """One pair (group of views): its images, detector, names, truth, recipe, initial poses, regressor twists
    and :class:`PoseModel` (with ``--hypotheses cross``, the starts chosen among the views' estimates;
    ``volume`` is what the DRRs integrate)."""
    init_dicom = getattr(args, "init_from_dicom", False)
    raw, detector, names, truth, recipe = _load_views(args, scene, ckpt)
    images, det = recipe.apply(raw, detector)
    N = images.shape[0]
    fixed = cfg.sampling.mode == "fixed"
    if fixed and N != 2:
        raise ValueError(f"fixed PA + LAT views need exactly 2 images, got {N}")
    eps_hat = None
    if ckpt is not None:
        trained = detector_from_dict(ckpt["reference"]["detector"])
        check_geometry(trained, det, what="the preprocessed images")
    # one source of start poses (the DICOM angles, given poses, else the regressor: run only when used)
    if init_dicom:
        T0 = _poses_from_dicom(args, scene)
    elif args.init_poses is not None:
        T0 = read_poses(args.init_poses, N)
    elif ckpt is not None:
        model = load_regressor(ckpt, device)
        eps_hat = predict_twists(model, images[:, None].to(device), trained.height).cpu()[None]  # (1, N, 6)
        T0 = scene.poses(eps_hat.to(device)).reshape(N, 4, 4).cpu().double()
    else:
        raise ValueError("no initial poses: give --checkpoint, --init-poses or --init-from-dicom")
    if reg_cfg.hypotheses == "cross" and eps_hat is None:
        raise ValueError(
            "--hypotheses cross chooses among a regressor's estimates: give --checkpoint, not given poses"
        )
    twists = None if fixed or args.twists is None else read_twists(args.twists, N)[None]
    start = start_model(
        scene, reg_cfg, T0[None], eps_hat=eps_hat, fixed=fixed, twists=twists,
        targets=images[None, :, None], detector=det, volume=volume, method=cfg.data.method,
        bone=registration_bone(scene) if reg_cfg.local.similarity.fit_bone else None,
    )  # fmt: skip
    hypotheses = None
    if start.choice is not None:
        gap = start.disagreement_mm[0]
        hypotheses = [
            {"start_hypothesis": "mean" if int(start.choice.chosen[0, i]) == N else int(start.choice.chosen[0, i]),
             "scores": start.choice.score[0, i].tolist(), "disagreement_mm": gap[i].tolist()}
            for i in range(N)
        ]  # fmt: skip
    return argparse.Namespace(
        images=images, det=det, names=names, truth=truth, recipe=recipe,
        eps_hat=None if eps_hat is None else eps_hat[0], model=start.model, fixed=fixed, hypotheses=hypotheses,
    )  # fmt: skip


def _register(args, scene, det, targets, model, reg_cfg, cfg, volume, device):
    """:func:`register` of ``targets (G, N, 1, H, W)`` from ``model``'s starts."""
    return register(
        volume,
        scene.affine,
        det,
        targets.to(device),
        model,
        reg_cfg,
        method=cfg.data.method,
        progress=Progress("mvreg.register", getattr(args, "progress", "auto")),
        bone=registration_bone(scene) if reg_cfg.local.similarity.fit_bone else None,
    )


def _document(args, scene, ckpt, pair, res, g: int, reg_cfg, device, setup_s) -> dict[str, Any]:
    """The result document of group ``g`` of ``res`` (one pair)."""
    init_dicom = getattr(args, "init_from_dicom", False)
    doc = {
        "format": RESULT_FORMAT,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "command": "python -m mvreg.register " + " ".join(sys.argv[1:]) if sys.argv else "",
        "ct": scene.source,
        "world": scene.world,
        "images": pair.names,
        "detector": detector_dict(pair.det),
        "preprocess": pair.recipe.describe(),
        "initialisation": "regressor " + ckpt["path"]
        if ckpt is not None and args.init_poses is None
        else "given poses",
        "views_relation": "fixed PA+LAT rig" if pair.fixed else "temporal",
        "config": asdict(reg_cfg),
        "preset": args.preset,
        "returned": reg_cfg.local.returned_iterate,
        "device": str(device),
        "engine": res.engine,
        "load_s": setup_s,
        **res.group_json(g, pair.names),
    }
    if init_dicom:
        doc["initialisation"] = "DICOM C-arm tags (mvreg.carm)"
    if pair.eps_hat is not None:
        for i, v in enumerate(doc["views"]):
            v["twist_regressor"] = pair.eps_hat[i].tolist()
    if getattr(pair, "hypotheses", None) is not None:
        for v, h in zip(doc["views"], pair.hypotheses):
            v["hypotheses"] = h
    if pair.truth is not None:
        before = _errors_json(pair.truth, res.T_initial[g], scene, pair.det)
        after = _errors_json(pair.truth, res.T_world_from_cam[g], scene, pair.det)
        for v, b, a in zip(doc["views"], before, after):
            v["errors_initial"], v["errors"] = b, a
    return doc


def _run_batch(args) -> dict[str, Any]:
    """``--pairs``: every pair folder registered in one batch (``G`` groups of one :func:`register` call);
    returns (and writes to ``args.out``) ``{"format", "pairs": [one result document per pair], "status", ...}``."""
    if args.images or args.projections:
        raise ValueError("give either --pairs or --images / --projections, not both")
    if args.figures:
        raise ValueError("--figures draws one pair: register that pair alone (--images) for its figures")
    folders = pair_folders(args.pairs)
    given = {k: getattr(args, k) for k in ("init_poses", "true_poses", "twists", "detector")}
    per_pair = [pair_args(args, f, given) for f in folders]
    for a, f in zip(per_pair, folders):
        if a.init_poses is None and a.checkpoint is None and not getattr(a, "init_from_dicom", False):
            raise ValueError(f"--pairs: {f} has no init.json (initial poses); give --checkpoint or --init-poses NAME")
    first = per_pair[0]
    device, reg_cfg, ckpt, cfg, scene, t0 = _setup(first)  # physics defaults from the first pair's files
    for a in per_pair:
        a.intensity, a.bone_multiplier = first.intensity, first.bone_multiplier
    volume = registration_volume(scene, reg_cfg)
    pairs = [_prepare(a, scene, ckpt, device, reg_cfg, cfg, volume) for a in per_pair]
    shapes = {(tuple(p.images.shape), tuple(sorted(detector_dict(p.det).items()))) for p in pairs}
    if len(shapes) != 1:
        raise ValueError(
            "--pairs: the pairs differ in view count, image size or detector after preprocessing; "
            "a batch shares one detector (register them in separate batches)"
        )
    targets = torch.stack([p.images[:, None] for p in pairs])
    model = PoseModel.batch([p.model for p in pairs])
    setup_s = time.perf_counter() - t0
    res = _register(first, scene, pairs[0].det, targets, model, reg_cfg, cfg, volume, device)
    docs = []
    for g, (p, f) in enumerate(zip(pairs, folders)):
        doc = _document(per_pair[g], scene, ckpt, p, res, g, reg_cfg, device, setup_s)
        doc["pair"] = str(f)
        docs.append(doc)
    batch = {
        "format": RESULT_FORMAT + "-batch",
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "command": "python -m mvreg.register " + " ".join(sys.argv[1:]) if sys.argv else "",
        "device": str(device),
        "engine": res.engine,
        "time_s": res.time_s,
        "status": next((st for st in ("failed", "warning") if any(d["status"] == st for d in docs)), "ok"),
        "pairs": docs,
    }
    write_json_atomic(args.out, batch)
    return batch


def _summary(doc: dict[str, Any]) -> str:
    if "pairs" in doc:
        head = (
            f"[mvreg.register] {len(doc['pairs'])} pairs in one batch in {doc['time_s']:.2f} s on {doc['device']} "
            f"({doc['engine']}) | status {doc['status']}"
        )
        return "\n".join([head] + [f"{d['pair']}:\n" + _summary(d) for d in doc["pairs"]])
    lines = [
        (
            f"[mvreg.register] {doc['ct']} | {len(doc['views'])} view(s) | {doc['iterations']} iterations in "
            f"{doc['time_s']:.2f} s on {doc['device']} | status {doc['status']}"
        )
    ]
    for v in doc["views"]:
        line = f"  {v['name']}: similarity {v['similarity_initial']:.4f} -> {v['similarity']:.4f} | {v['status']}"
        if v["reason"]:
            line += f" ({v['reason']})"
        if "errors" in v:
            b, a = v["errors_initial"], v["errors"]
            line += (
                f" | 3D mTRE {b['mtre_3d_mm']:.2f} -> {a['mtre_3d_mm']:.2f} mm, mean projection distance "
                f"{b['mrpe_mm']:.2f} -> {a['mrpe_mm']:.2f} mm, DiffPose evaluator (x0.194) "
                f"{b['diffpose_error']:.3f} -> {a['diffpose_error']:.3f}"
            )
        lines.append(line)
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Exit status (:data:`EXIT_STATUS`): 0 every view registered and ``"ok"``; 3 registered, but a view is
    flagged (``"warning"``: implausible or not verified — the result file says why; check it before use); 1 a
    view's registration failed (reported in the result file); 2 bad input."""
    args, doc = parse_and_run(build_parser(), argv, "register", run)
    if doc is None:
        return 2
    print(_summary(doc))
    print(f"[mvreg.register] wrote {args.out}")
    return EXIT_STATUS[doc["status"]]


#: ``mvreg.register``'s exit status by the result's status: a flagged view is never a plain success.
EXIT_STATUS = {"ok": 0, "failed": 1, "warning": 3}

