"""Registration's command-line options and the :class:`RegisterConfig` they give (shared by the
``mvreg.register`` and ``mvreg.evaluate`` command lines)."""

from __future__ import annotations

import argparse

from .config import RegisterConfig
from .presets import AUTO_PRESET, REGISTER_PRESETS, register_preset


#: The hand-written flags and the settings they set (every other setting: ``--set PATH=VALUE``). A flag is named
#: as the field it sets (``--similarity``: the local stage's similarity measure; ``--levels``: its pyramid).
FLAG_PATHS = {
    "iterations": "local.iterations",
    "similarity": "local.similarity.measure",
    "levels": "local.levels",
    "border": "local.similarity.border",
    "engine": "local.engine",
    "restarts": "restarts.count",
    "retries": "retries.count",
    "mode": "mode",
    "hypotheses": "hypotheses",
    "intensity": "drr.intensity",
    "bone_multiplier": "drr.bone_multiplier",
}


def add_register_options(p: argparse.ArgumentParser, *, simulated: bool = False) -> None:
    """The registration options (shared with ``mvreg.evaluate``; ``simulated=True`` leaves the DRR intensity,
    bone multiplier and border unset, for the caller to match them to its simulation): ``--preset``,
    ``--set PATH=VALUE`` for any setting of :class:`RegisterConfig` (a ``--config`` file's tables of settings
    become ``--set`` too: :func:`mvreg._cli.argv_with_config`), and the flags of :data:`FLAG_PATHS`."""
    d = RegisterConfig()
    g = p.add_argument_group(
        "fine registration (precedence: --preset < --config file < the flags below < --set; "
        "docs/registration.md lists every setting)"
    )
    g.add_argument(
        "--preset",
        choices=("auto", *REGISTER_PRESETS),
        default="auto",
        help="auto (default): rig for fixed PA + LAT views, temporal otherwise; paper: the paper's refinement "
        "(reproducible); diffpose: DiffPose's (mncc, StepLR, 7.5e-3 / 7.5); robust: measured best on X-rays "
        "whose physics differ from the DRRs'; global: robust's local stage after a global search instead of "
        "restarts; rig: global's stages at the paper's learning rates, joint through the views' known "
        "relation, retrying the pairs that end at a low similarity (measured best from a regressor's "
        "estimates on a fixed rig); temporal: global's stages, retrying the pairs with a view whose gradient "
        "correlation at the final pose is below 0.9, searching such views again after a rotation grid, and "
        "flagging those still below it and those whose X-ray shows no structure (what auto gives temporal "
        "pairs; docs/results.md)",
    )
    g.add_argument(
        "--set", dest="register_set", action="append", default=[], metavar="PATH=VALUE",
        help="any registration setting by its path, e.g. --set register.local.optimizer.lr_rot=0.002 "
        "--set register.retries.grid.points=11 --set register.global_search=none (a path into an absent stage "
        "creates it; 'register.' may be left out; repeatable)",
    )  # fmt: skip
    # a --config file's tables of settings (mvreg._cli.argv_with_config): below the flags and --set
    g.add_argument("--file-set", dest="register_file_set", action="append", default=[], help=argparse.SUPPRESS)
    g.add_argument("--iterations", type=int, help=f"local.iterations: over all levels (paper: {d.local.iterations})")
    g.add_argument(
        "--similarity", choices=("ncc", "mncc", "gc"),
        help="local.similarity.measure: NCC (paper), DiffPose's multiscale NCC, or gradient correlation",
    )  # fmt: skip
    g.add_argument(
        "--levels", metavar="F,F,...",
        help="local.levels: coarse-to-fine downsampling factors, e.g. 4,2,1 (paper: 1), equal shares and rates; "
        "factor:share:lr triples (4:6:1,2:3:0.3,1:1:0.1) give each level its share and rate",
    )  # fmt: skip
    g.add_argument(
        "--border", type=float, default=None if simulated else d.local.similarity.border,
        help="local.similarity.border: outer fraction of each side the similarity ignores (collimator shutters)"
        + ("; default: the simulation's maximum --collimation" if simulated else ""),
    )  # fmt: skip
    g.add_argument(
        "--engine", choices=("auto", "loop", "static", "graph"),
        help="local.engine: graph (each iteration one CUDA graph replay), static (the same iteration called "
        "eagerly), loop (the host calls it and stops early); auto: graph on CUDA, loop on CPU",
    )  # fmt: skip
    g.add_argument(
        "--restarts", type=int, metavar="R",
        help="restarts.count: more local runs from the first result, perturbed; each view keeps its best (0: "
        "none, the paper's)",
    )  # fmt: skip
    g.add_argument(
        "--retries", type=int, metavar="R",
        help="retries.count: up to R more runs of the global and local stages for the pairs still below "
        "retries.below (0: none; rig: 2; needs a global search)",
    )  # fmt: skip
    g.add_argument(
        "--mode", choices=("independent", "joint"),
        help="independent: one pose per view (the paper's; every preset's but rig's); joint: one shared pose "
        "tied through the views' known relation (the rig for fixed PA + LAT views; for temporal views "
        "--twists, oracle twists: the true twists between the views, which real pairs do not have)",
    )  # fmt: skip
    g.add_argument(
        "--hypotheses", choices=("own", "cross"),
        help="where each view starts: own, its own regressor estimate (joint: the views' mean; paper); cross, "
        "the best-scoring of every view's estimate carried through the views' known relation",
    )  # fmt: skip
    g.add_argument(
        "--intensity", choices=("diffdrr", "mu"), default=None if simulated else d.drr.intensity,
        help="drr.intensity: what the DRRs integrate, DiffDRR's bone-weighted density or linear attenuation "
        "(mm^-1)" + ("; default: the simulation's model on simulated X-rays, diffdrr on DeepFluoro" if simulated
                     else ""),
    )  # fmt: skip
    g.add_argument(
        "--bone-multiplier", type=float, default=None if simulated else d.drr.bone_multiplier,
        help="drr.bone_multiplier: bone contrast of the DRRs"
        + ("; default: --sim-bone on simulated X-rays, 2.5 on DeepFluoro" if simulated else ""),
    )  # fmt: skip


def chosen_preset(args: argparse.Namespace, fixed: bool) -> str:
    """``--preset`` by name: as given, or for ``auto`` the users' default (:data:`AUTO_PRESET`): ``rig``
    where the views are a fixed PA + LAT rig (``fixed``), else ``temporal``."""
    preset = getattr(args, "preset", "paper")
    if preset != "auto":
        return preset
    return AUTO_PRESET["fixed" if fixed else "temporal"]


def _parse_set(items) -> dict:
    out = {}
    for item in items:
        path, sep, value = str(item).partition("=")
        if not sep or not path.strip():
            raise ValueError(f"--set expects PATH=VALUE (e.g. register.retries.count=2), got {item!r}")
        path = path.strip()
        out[path.removeprefix("register.")] = value.strip()
    return out


def given_settings(args: argparse.Namespace) -> dict:
    """The settings the command line gives over the preset, as dotted paths, in the order they apply: a
    ``--config`` file's tables, the flags' (:data:`FLAG_PATHS`; ``--restarts 0`` / ``--retries 0`` remove the
    stage), then ``--set``'s."""
    settings = _parse_set(getattr(args, "register_file_set", []))
    for flag, path in FLAG_PATHS.items():
        value = getattr(args, flag, None)
        if value is None:
            continue
        if flag in ("restarts", "retries"):
            if not isinstance(value, int) or value < 0:
                raise ValueError(f"--{flag} must be a non-negative integer, got {value!r}")
            path, value = (flag, None) if value == 0 else (path, value)
        settings[path] = value
    settings.update(_parse_set(getattr(args, "register_set", [])))
    return settings


def register_config_from_args(args: argparse.Namespace, *, fixed: bool = False) -> RegisterConfig:
    """The :class:`RegisterConfig` of ``--preset`` (:func:`chosen_preset`; ``fixed``: the views are a fixed
    PA + LAT rig), with the command line's settings (:func:`given_settings`) applied over it."""
    return register_preset(chosen_preset(args, fixed)).with_settings(given_settings(args), source="command line")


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
