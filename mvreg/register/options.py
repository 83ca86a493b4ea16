"""Registration's command-line options and the :class:`RegisterConfig` they give (shared by the
``mvreg.register`` and ``mvreg.evaluate`` command lines)."""

from __future__ import annotations

import argparse

from .config import AUTO_PRESET, PRESET_FIELDS, REGISTER_PRESETS, RegisterConfig, register_preset


def add_register_options(p: argparse.ArgumentParser, *, simulated: bool = False) -> None:
    """The :class:`RegisterConfig` options (shared with ``mvreg.evaluate``; ``simulated=True`` leaves the DRR
    intensity and bone multiplier unset, for the caller to match them to its simulation)."""
    d = RegisterConfig()
    g = p.add_argument_group("fine registration (defaults: the --preset's; paper: the paper's)")
    g.add_argument(
        "--preset",
        choices=("auto", *REGISTER_PRESETS),
        default="auto",
        help="auto (default): rig for fixed PA + LAT views, paper otherwise; paper: the paper's refinement "
        "(reproducible); diffpose: DiffPose's (mncc, StepLR, 7.5e-3 / 7.5); robust: measured best on X-rays "
        "whose physics differ from the DRRs'; global: robust's local stage after a global search "
        "(--global-search 64) instead of restarts; rig: global's stages at the paper's learning rates, joint "
        "through the views' known relation, retrying the pairs that end at a low similarity (measured best "
        "from a regressor's estimates on a fixed rig). "
        "Options below override single settings",
    )
    g.add_argument(
        "--iterations", type=int, help=f"optimisation steps (over all scales; paper: {d.iterations})"
    )
    g.add_argument(
        "--lr-rot", type=float, help=f"Adam learning rate of the rotation, rad (paper: {d.lr_rot})"
    )
    g.add_argument(
        "--lr-trans", type=float, help=f"Adam learning rate of the translation, mm (paper: {d.lr_trans})"
    )
    g.add_argument(
        "--similarity",
        choices=("ncc", "mncc", "gc"),
        help="NCC (paper), DiffPose's multiscale NCC, or gradient correlation (NCC of the Sobel derivatives)",
    )
    g.add_argument("--patch-size", type=int, help=f"window of the mncc patch term, px ({d.patch_size})")
    g.add_argument(
        "--weighting",
        choices=("paper", "equal"),
        help="paper: per iteration the view with the lower similarity weighted --worst-weight, the other the rest",
    )
    g.add_argument("--worst-weight", type=float, help=f"the paper's {d.worst_weight}")
    g.add_argument(
        "--schedule",
        choices=("none", "step", "plateau"),
        help="learning-rate schedule: none (the paper), step (StepLR 25, 0.9: DiffPose), plateau (+ early stop)",
    )
    g.add_argument(
        "--border",
        type=float,
        default=None if simulated else d.border,
        help="outer fraction of each side the similarity ignores (collimator shutters)"
        + ("; default: the simulation's maximum --collimation" if simulated else ""),
    )
    g.add_argument(
        "--scales",
        help="coarse-to-fine downsampling factors, e.g. 4,2,1 (paper: 1); given alone, the iterations are "
        "split equally and the learning rates are the same at every scale",
    )
    g.add_argument(
        "--scale-shares",
        help="relative shares of --iterations per scale, e.g. 5,3,1 (one per scale; default: the preset's, "
        "else equal)",
    )
    g.add_argument(
        "--scale-lr",
        help="a factor of both learning rates per scale, e.g. 1,0.5,0.25 (one per scale; default: the "
        "preset's, else 1)",
    )
    g.add_argument(
        "--carry-moments",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="one Adam over all the scales: its moments carry over to the next scale instead of a fresh Adam "
        "per scale, whose first steps move a converged pose by about the learning rate (default: the "
        "preset's, else off)",
    )
    g.add_argument(
        "--mode",
        choices=("independent", "joint"),
        help="independent: one pose per view (the paper's; every preset's but rig's); joint: one shared pose "
        "tied through the views' known relation (the rig for fixed PA + LAT views; for temporal views "
        "--twists, oracle twists: the true twists between the views, which real pairs do not have)",
    )
    g.add_argument(
        "--drr-intensity",
        choices=("diffdrr", "mu"),
        default=None if simulated else d.intensity,
        help="what the DRRs integrate: DiffDRR's bone-weighted density or linear attenuation (mm^-1)"
        + (
            "; default: the simulation's model on simulated X-rays, diffdrr on DeepFluoro"
            if simulated
            else ""
        ),
    )
    g.add_argument(
        "--bone-multiplier",
        type=float,
        default=None if simulated else d.bone_multiplier,
        help="bone contrast of the DRRs"
        + ("; default: --sim-bone on simulated X-rays, 2.5 on DeepFluoro" if simulated else ""),
    )
    g.add_argument(
        "--return-iterate",
        choices=("last", "best"),
        help="the pose returned: the last iterate (the paper's method) or the one with the best similarity of "
        "the last scale",
    )
    g.add_argument(
        "--restarts",
        type=int,
        help="more runs after the first, from its result perturbed by --restart-noise; each view keeps the run "
        "of highest similarity (paper: 0)",
    )
    g.add_argument(
        "--restart-noise",
        metavar="DEG,MM",
        help=f"standard deviations of the restarts' perturbation per twist component (default "
        f"{d.restart_rot_deg:g},{d.restart_trans_mm:g})",
    )
    g.add_argument(
        "--fit-bone",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="fit the DRRs' bone contrast to each X-ray at every iteration (bone and the rest rendered as two "
        "channels, the bone factor by least squares, within 0.25-4x --bone-multiplier; paper: off, robust: on)",
    )
    g.add_argument("--restart-seed", type=int, default=d.restart_seed, help="random seed of the restarts")
    g.add_argument(
        "--global-search",
        dest="global_candidates",
        type=int,
        metavar="K",
        help="a global stage before the local one: K candidate poses per view and round around the start (the "
        "start and K-1 seeded offsets of --global-noise), all scored in one batched render at 1/--global-scale "
        "of the image size by the similarity; the best start(s) go on to the local stage (paper: 0, off)",
    )
    g.add_argument(
        "--global-noise",
        metavar="DEG,MM",
        help=f"spread of the global stage's first round per twist component: the coarse estimate's error "
        f"(default {d.global_rot_deg:g},{d.global_trans_mm:g})",
    )
    g.add_argument(
        "--global-rounds",
        type=int,
        help=f"rounds of the global stage, each after the first around the best so far at the spread x "
        f"--global-shrink (default {d.global_rounds})",
    )
    g.add_argument(
        "--global-keep",
        type=int,
        metavar="M",
        help=f"the M best candidates of the first round are searched on and each refined by the local stage; each "
        f"view keeps the one of highest similarity (default {d.global_keep})",
    )
    g.add_argument("--global-shrink", type=float, help=f"the spread's factor per round (default {d.global_shrink})")
    g.add_argument(
        "--global-scale", type=int, help=f"downsampling factor of the global stage's render (default {d.global_scale})"
    )
    g.add_argument("--global-seed", type=int, default=d.global_seed, help="seed of the global stage's offsets")
    g.add_argument(
        "--global-grid", type=int, metavar="N",
        help="before the global stage's rounds, score a grid of N x N x N translations around the start (N "
        "odd; --global-grid-mm apart, rendered at 1/--global-grid-scale): for estimates whose translation is "
        "far off (0: none, the default)",
    )  # fmt: skip
    g.add_argument(
        "--global-grid-mm", type=float, metavar="MM",
        help=f"the translation grid's spacing (default {d.global_grid_mm:g} mm)",
    )  # fmt: skip
    g.add_argument(
        "--global-grid-scale", type=int, metavar="F",
        help=f"downsampling factor of the translation grid's render (default {d.global_grid_scale})",
    )  # fmt: skip
    g.add_argument(
        "--global-grid-keep", type=int, metavar="M",
        help="the translation grid's M best local maxima are each searched on and refined; each pair keeps "
        f"the one of highest similarity (default {d.global_grid_keep}; rig: 4)",
    )  # fmt: skip
    g.add_argument(
        "--retry-grid", type=int, metavar="N",
        help="the retries' translation grid (as --global-grid) for the pairs still below --retry-below "
        "(0: --global-grid's; rig: 11)",
    )  # fmt: skip
    g.add_argument(
        "--retries",
        type=int,
        metavar="R",
        help="up to R more runs of the global and local stages for the pairs whose final similarity is "
        "below --retry-below, each from the starts with the global stage re-seeded and its spread x "
        "--retry-widen per retry; each keeps its best run by similarity (paper: 0; rig: 2)",
    )
    g.add_argument(
        "--retry-below", type=float, metavar="S",
        help=f"the similarity under which a pair is retried (default {d.retry_below:g})",
    )  # fmt: skip
    g.add_argument(
        "--retry-widen", type=float, metavar="F",
        help=f"the retries' spread factor per retry (default {d.retry_widen:g})",
    )  # fmt: skip
    g.add_argument(
        "--hypotheses",
        choices=("own", "cross"),
        help="where each view starts: own, its own regressor estimate (joint: the views' mean; paper); "
        "cross, the best-scoring of every view's estimate carried through the views' known relation (fixed "
        "rig, or temporal views' twists), scored at 1/--global-scale of the image size",
    )
    g.add_argument(
        "--max-move",
        type=float,
        default=d.max_move_mm,
        metavar="MM",
        help="a view whose pose moved the CT more than this from its initial pose is reported as a warning "
        "(mm; 0: no check)",
    )
    g.add_argument(
        "--min-field",
        type=float,
        default=d.min_field_fraction,
        metavar="F",
        help="a view whose CT share on the detector fell below F times its share at the start is reported as a "
        "warning (0: no check)",
    )
    g.add_argument(
        "--engine",
        choices=("auto", "loop", "static", "graph"),
        default=d.engine,
        help="what runs the iterations: graph (each iteration one CUDA graph replay), static (the same "
        "iteration called eagerly), loop (the host drives every step); auto: graph on CUDA, loop on CPU. "
        "Results agree to float32 rounding",
    )
    g.add_argument(
        "--trajectory-every", type=int, default=d.trajectory_every, help="record poses every N iterations"
    )


def chosen_preset(args: argparse.Namespace, fixed: bool) -> str:
    """``--preset`` by name: as given, or for ``auto`` the users' default (:data:`AUTO_PRESET`): ``rig``
    where the views are a fixed PA + LAT rig (``fixed``), else ``paper``."""
    preset = getattr(args, "preset", "paper")
    if preset != "auto":
        return preset
    return AUTO_PRESET["fixed" if fixed else "temporal"]


def _comma_list(value, name: str, kind) -> tuple:
    """``"4,2,1"`` → ``(4, 2, 1)`` of ``kind`` (``int`` or ``float``) for the option ``--name``; an error
    names it."""
    try:
        return tuple(kind(s) for s in str(value).split(",") if s.strip())
    except ValueError:
        what = "integers" if kind is int else "numbers"
        flag = "--" + name.replace("_", "-")
        raise ValueError(f"{flag} must be comma-separated {what}, got {value!r}") from None


def register_config_from_args(args: argparse.Namespace, *, fixed: bool = False) -> RegisterConfig:
    """The :class:`RegisterConfig` of ``--preset`` (:func:`chosen_preset`; ``fixed``: the views are a fixed
    PA + LAT rig), with every option given on the command line applied over it."""
    given = {}
    if args.scales is not None:
        given["scales"] = _comma_list(args.scales, "scales", int)
        # the preset's per-scale shares and rates belong to its own scales
        given["scale_shares"] = given["scale_lr"] = None
    for opt in ("scale_shares", "scale_lr"):
        if getattr(args, opt, None) is not None:
            given[opt] = _comma_list(getattr(args, opt), opt, float)
    if getattr(args, "restart_noise", None) is not None:
        try:
            rot, trans = (float(x) for x in str(args.restart_noise).split(","))
        except ValueError:
            raise ValueError(f"--restart-noise must be DEG,MM, got {args.restart_noise!r}") from None
        given["restart_rot_deg"], given["restart_trans_mm"] = rot, trans
    if getattr(args, "global_noise", None) is not None:
        try:
            rot, trans = (float(x) for x in str(args.global_noise).split(","))
        except ValueError:
            raise ValueError(f"--global-noise must be DEG,MM, got {args.global_noise!r}") from None
        given["global_rot_deg"], given["global_trans_mm"] = rot, trans
    if args.return_iterate is not None:
        given["return_best"] = args.return_iterate == "best"
    for name in PRESET_FIELDS:
        if name not in given and getattr(args, name, None) is not None:
            given[name] = getattr(args, name)
    return register_preset(
        chosen_preset(args, fixed),
        **given,
        border=args.border,
        # unset (no option, no simulation physics record): the paper's DRRs
        intensity=RegisterConfig.intensity if args.drr_intensity is None else args.drr_intensity,
        bone_multiplier=RegisterConfig.bone_multiplier
        if args.bone_multiplier is None
        else args.bone_multiplier,
        trajectory_every=args.trajectory_every,
        restart_seed=getattr(args, "restart_seed", RegisterConfig.restart_seed),
        global_seed=getattr(args, "global_seed", RegisterConfig.global_seed),
        max_move_mm=getattr(args, "max_move", RegisterConfig.max_move_mm),
        min_field_fraction=getattr(args, "min_field", RegisterConfig.min_field_fraction),
        engine=getattr(args, "engine", RegisterConfig.engine),
    )


def check_register_options(args: argparse.Namespace) -> RegisterConfig:
    """The registration options' errors before any file is read. Under ``--preset auto`` the views' kind (a
    fixed rig or not) is not known yet: an option is an error here only if it is one for both kinds (e.g.
    ``--retries`` needs the global stage of ``rig``, which ``paper`` has not). Returns the config that passed."""
    try:
        return register_config_from_args(args, fixed=False)
    except ValueError:
        if getattr(args, "preset", "paper") != "auto":
            raise
        return register_config_from_args(args, fixed=True)


def apply_structure_options(cfg, args) -> None:
    """``--mask SEG [--labels K,...]`` onto ``cfg.data``: the structures the DRRs render. Without ``--mask`` the
    config's own (a checkpoint's training structures) stay; ``--labels`` alone changes the labels of that mask."""
    from .. import training_config as C

    mask, labels = getattr(args, "mask", None), getattr(args, "labels", None)
    if mask is not None:
        cfg.data.mask, cfg.data.labels = mask, None
    if labels is not None:
        C.apply_overrides(cfg, {"data": {"labels": labels}}, source="--labels")
