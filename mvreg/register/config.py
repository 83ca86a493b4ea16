"""Fine registration's configuration: :class:`RegisterConfig` and its named presets."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

RESULT_FORMAT = "mvreg-registration-v1"


@dataclass
class RegisterConfig:
    """Fine-registration settings (defaults: the paper's §3B.3).

    Attributes:
        iterations: optimisation steps in total (split over ``scales``: equal shares, the remainder to the last).
        lr_rot, lr_trans: Adam learning rates of the rotation (rad) and translation (mm) parameters.
        similarity: ``"ncc"`` (global NCC, the paper's), ``"mncc"`` (DiffPose's multiscale NCC: global and the
            mean NCC of every ``patch_size²`` window, weighted ``1 − patch_weight`` and ``patch_weight``) or
            ``"gc"`` (gradient correlation: the mean of the NCCs of the two Sobel derivatives).
        patch_size, patch_weight: the patch term of ``"mncc"``.
        weighting: ``"paper"`` — per iteration the view with the lowest similarity of its group weighted
            ``worst_weight``, the others sharing the rest; ``"equal"`` — every view ``1/N``.
        worst_weight: the paper's 0.8.
        schedule: ``"none"`` (the paper's constant rates), ``"step"`` (× ``step_gamma`` every ``step_size``
            iterations, DiffPose's StepLR(25, 0.9)) or ``"plateau"`` (× ``plateau_factor`` after ``patience``
            iterations without a relative loss improvement of ``plateau_threshold``; a group stops after
            ``max_plateaus`` plateaus — early stopping, as xvr — and goes back to its best iterate of the scale).
        border: the outer fraction of each image side that the similarity ignores (e.g. where collimator
            shutters may lie; DiffPose crops 50 of 1536 px, 3.3 %); 0 counts every pixel.
        scales: coarse-to-fine downsampling factors, e.g. ``(4, 2, 1)``; ``(1,)`` registers at the image size.
        scale_shares: the relative shares of ``iterations`` per scale (e.g. ``(5, 3, 1)``: most of them where
            a step is cheapest); ``None``: equal shares.
        scale_lr: a factor of both learning rates per scale (e.g. ``(1, 0.5, 0.25)``); ``None``: 1 everywhere.
            Every scale starts a fresh Adam, whose first steps move each parameter by about its learning rate:
            at the paper's rates (7 mm) that throws a pose converged at the coarser scale several mm off, and
            the finer, costlier scale spends its first iterations coming back.
        carry_moments: one Adam over all the scales: its moments and step count carry over from one scale to
            the next (the schedule still restarts per scale). ``False`` (xvr's): a fresh Adam per scale, whose
            first steps, normalised by a second moment of one gradient, move every parameter by about its
            learning rate; carried over, that moment remembers the coarser scales' gradients and those steps
            are smaller (on the chest CT of docs/results.md this did not end the pairs closer: no preset uses
            it).
        mode: ``"independent"`` or ``"joint"`` (module docstring).
        intensity: what the DRRs integrate: ``"diffdrr"`` (DiffDRR's bone-weighted density, DiffPose's choice
            for real X-rays) or ``"mu"`` (linear attenuation, mm⁻¹) — see :func:`mvreg.scene.intensity_volume`.
        bone_multiplier: bone contrast of the DRRs (DiffPose's test-time 2.5).
        return_best: return each pose at its best similarity of the last scale; ``False`` (the paper's method)
            returns the last iterate.
        restarts: more runs after the first, each from the first run's poses perturbed by ``N(0,
            restart_rot_deg²)`` (degrees) and ``N(0, restart_trans_mm²)`` (mm) per twist component; every view
            keeps the run of highest full-resolution similarity (0: one run, the paper's).
        restart_rot_deg, restart_trans_mm, restart_seed: the restarts' perturbation and its random seed.
        fit_bone: render bone (HU > 350) and the rest as two channels and, at every iteration and for every
            view, give the bone channel the factor that best explains the X-ray (least squares of the X-ray on
            the two channels and a constant, over the similarity's pixels), clamped to ``fit_bone_range``: the
            similarity then no longer depends on the bone contrast the DRRs assumed.
        fit_bone_range: ``(lo, hi)`` bounds of that factor, relative to ``bone_multiplier``.
        global_candidates: the global stage before the local one (:mod:`mvreg.register.global_search`): ``K``
            candidate poses per view and round (the start and ``K − 1`` seeded offsets), all scored in one batched
            render by the similarity at the image size / ``global_scale``; 0 (the paper's): no global stage.
        global_rounds: rounds of the search; each round after the first samples around the best so far at the
            spread × ``global_shrink``.
        global_keep: ``M`` tracks: the ``M`` best candidates of the first round are searched on and each refined
            by the local stage (all ``M`` × groups in one batch); every view keeps the track of highest
            full-resolution similarity after refinement.
        global_rot_deg, global_trans_mm: the first round's spread, degrees and mm per twist component (the
            regressor's error distribution).
        global_shrink, global_scale, global_seed: the spread's factor per round, the downsampling factor of the
            scoring render and the seed of the offsets.
        global_grid: a translation grid before the global stage's rounds: ``n`` (odd, ≥ 3) points per
            translation component, ``n³`` candidates around the start at ``global_grid_mm`` apart, scored at
            the image size / ``global_grid_scale``; the rounds search around its ``global_grid_keep`` best
            maxima (0: no grid). Retries score the same grid, or ``retry_grid``'s (it does not widen).
        global_grid_mm, global_grid_scale: the grid's spacing (mm) and the downsampling factor of its render.
        global_grid_keep: the grid's best local maxima (per view; per group, tied) the rounds search around,
            each with its ``global_keep`` tracks; every track is refined and the full-resolution similarity
            chooses, not the grid's coarse score.
        retry_grid: the retries' translation grid (as ``global_grid``; 0: the first run's ``global_grid``):
            only the groups still below ``retry_below`` pay for it, and a retry replaces a run only where it
            ends at a higher similarity. Unused without ``retries`` (as ``retry_below``).
        retries: after the global and local stages, up to this many more runs of both for the groups whose
            final full-resolution similarity (per group, the mean over its views when tied, the lowest view
            otherwise) is below ``retry_below``: retry ``k`` starts again from the given starts, its global
            stage re-seeded (``global_seed + k``) at ``retry_widen ** k`` × the spread; every view (every
            group, when tied) keeps the run of highest similarity. Needs the global stage; 0 (the paper's).
        retry_below: the similarity under which a group is run again (on the simulated X-rays of
            docs/results.md, tied pairs that ended under 1 mm had a mean ``mncc`` of 0.81–0.99, those that
            ended over 10 mm 0.41–0.81).
        retry_widen: the factor of the retries' spread per retry.
        hypotheses: ``"own"`` (the paper's): each view starts from its own estimate (joint: their mean);
            ``"cross"``: each view (joint: each group) starts from the best-scoring of the cross-view
            hypotheses — every view's estimate carried through the views' known relation, scored like the
            global stage at the image size / ``global_scale`` (:mod:`mvreg.register.hypotheses`). Applies
            where a regressor gives the estimates and the views' relation is known (a fixed rig, or the
            temporal views' twists); the command lines of ``mvreg.register`` and ``mvreg.evaluate`` choose the
            starts before :func:`register`, which itself starts from the pose model it is given (in Python:
            ``hypotheses.choose_twists``, then the model).
        fail_drop: a view fails when its final similarity is below its initial one by more than this.
        max_move_mm: a view that did not fail is a ``"warning"`` when its pose moved the CT (the mean
            displacement of the corners of its central half) more than this from the initial pose (mm; 0: off).
            Fine registration corrects a coarse pose; a larger move usually means it latched onto something
            else.
        min_field_fraction: a view is a ``"warning"`` when the share of the CT projecting onto the detector fell
            below this fraction of its share at the start (0: off).
        check_every: iterations between the (host-synchronising) early-stopping and NaN checks.
        trajectory_every: record the poses every this many iterations (similarities are kept every iteration).
        engine: what runs the iterations — ``"loop"`` (the host drives every operation), ``"static"`` (one
            whole iteration as one function on tensors allocated once, called eagerly), ``"graph"`` (that
            iteration captured as a CUDA graph and replayed; CUDA only; falls back to ``"static"`` with a logged
            warning when capture fails) or ``"auto"`` (``"graph"`` on CUDA, ``"loop"`` on CPU). The results
            agree to float32 rounding.
    """

    iterations: int = 500
    lr_rot: float = 7e-3
    lr_trans: float = 7.0
    similarity: str = "ncc"
    patch_size: int = 13
    patch_weight: float = 0.5
    weighting: str = "paper"
    worst_weight: float = 0.8
    schedule: str = "none"
    step_size: int = 25
    step_gamma: float = 0.9
    plateau_patience: int = 20
    plateau_factor: float = 0.5
    plateau_threshold: float = 1e-4
    max_plateaus: int = 3
    scales: tuple[int, ...] = (1,)
    scale_shares: tuple[float, ...] | None = None
    scale_lr: tuple[float, ...] | None = None
    carry_moments: bool = False
    border: float = 0.0
    mode: str = "independent"
    intensity: str = "diffdrr"
    bone_multiplier: float = 2.5
    return_best: bool = False
    restarts: int = 0
    restart_rot_deg: float = 3.0
    restart_trans_mm: float = 15.0
    restart_seed: int = 0
    fit_bone: bool = False
    fit_bone_range: tuple[float, float] = (0.25, 4.0)
    global_candidates: int = 0
    global_rounds: int = 3
    global_keep: int = 1
    global_rot_deg: float = 5.0
    global_trans_mm: float = 30.0
    global_shrink: float = 0.5
    global_scale: int = 4
    global_seed: int = 0
    global_grid: int = 0
    global_grid_mm: float = 50.0
    global_grid_scale: int = 4
    global_grid_keep: int = 1
    retry_grid: int = 0
    retries: int = 0
    retry_below: float = 0.85
    retry_widen: float = 2.0
    hypotheses: str = "own"
    fail_drop: float = 0.0
    max_move_mm: float = 100.0
    min_field_fraction: float = 0.5
    check_every: int = 50
    trajectory_every: int = 1
    engine: str = "auto"

    def __post_init__(self):
        self.scales = tuple(int(s) for s in self.scales)
        if not (isinstance(self.iterations, int) and self.iterations >= 1):
            raise ValueError(f"iterations must be a positive integer, got {self.iterations!r}")
        for name in ("lr_rot", "lr_trans", "bone_multiplier"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive, got {v}")
        choices = {
            "similarity": ("ncc", "mncc", "gc"),
            "weighting": ("paper", "equal"),
            "schedule": ("none", "step", "plateau"),
            "mode": ("independent", "joint"),
            "intensity": ("diffdrr", "mu"),
            "hypotheses": ("own", "cross"),
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, got {getattr(self, name)!r}")
        if not (isinstance(self.restarts, int) and self.restarts >= 0):
            raise ValueError(f"restarts must be a non-negative integer, got {self.restarts!r}")
        for name in ("restart_rot_deg", "restart_trans_mm"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {v}")
        if self.restarts and self.restart_rot_deg == 0 and self.restart_trans_mm == 0:
            raise ValueError("restarts with no perturbation would repeat the first run: give a restart noise")
        for name in ("global_candidates", "global_rounds", "global_keep", "global_scale"):
            v = getattr(self, name)
            least = 0 if name == "global_candidates" else 1
            if not (isinstance(v, int) and v >= least):
                raise ValueError(f"{name} must be an integer >= {least}, got {v!r}")
        if self.global_candidates and self.global_keep > self.global_candidates:
            raise ValueError(
                f"global_keep ({self.global_keep}) cannot exceed global_candidates ({self.global_candidates})"
            )
        for name in ("global_rot_deg", "global_trans_mm"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {v}")
        if self.global_candidates > 1 and self.global_rot_deg == 0 and self.global_trans_mm == 0:
            raise ValueError("a global search with no spread would score the start only: give a global noise")
        for name in ("global_grid", "retry_grid"):
            v = getattr(self, name)
            if not (isinstance(v, int) and (v == 0 or (v >= 3 and v % 2 == 1))):
                raise ValueError(
                    f"{name} must be 0 (no grid) or an odd integer >= 3 (points per translation axis, the "
                    f"start at the centre), got {v!r}"
                )
        if self.global_grid and not self.global_candidates:
            raise ValueError(
                "the translation grid is the global stage's first round: it needs global_candidates > 0 "
                "(--global-search K, or --preset global / rig)"
            )
        if not (isinstance(self.global_grid_keep, int) and self.global_grid_keep >= 1):
            raise ValueError(f"global_grid_keep must be an integer >= 1, got {self.global_grid_keep!r}")
        grids = [n for n in (self.global_grid, self.retry_grid) if n]
        if grids and self.global_grid_keep > min(grids) ** 3:
            raise ValueError(
                f"global_grid_keep ({self.global_grid_keep}) exceeds the translation grid's "
                f"{min(grids) ** 3} points"
            )
        if not (math.isfinite(self.global_grid_mm) and self.global_grid_mm > 0):
            raise ValueError(f"global_grid_mm must be a positive spacing in mm, got {self.global_grid_mm}")
        if not (isinstance(self.global_grid_scale, int) and self.global_grid_scale >= 1):
            raise ValueError(f"global_grid_scale must be an integer >= 1, got {self.global_grid_scale!r}")
        if not (isinstance(self.retries, int) and self.retries >= 0):
            raise ValueError(f"retries must be a non-negative integer, got {self.retries!r}")
        if self.retries and not self.global_candidates:
            raise ValueError(
                "retries run the global stage again, re-seeded: they need global_candidates > 0 "
                "(--global-search K, or --preset global / rig)"
            )
        if not (math.isfinite(self.retry_below) and -1 <= self.retry_below <= 1):
            raise ValueError(f"retry_below must be a similarity in [-1, 1], got {self.retry_below}")
        if not (math.isfinite(self.retry_widen) and self.retry_widen >= 1):
            raise ValueError(f"retry_widen must be >= 1, got {self.retry_widen}")
        if not 0 < self.global_shrink <= 1:
            raise ValueError(f"global_shrink must be in (0, 1], got {self.global_shrink}")
        lo, hi = (float(v) for v in self.fit_bone_range)
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= 1 <= hi):
            raise ValueError(
                f"fit_bone_range must be (lo, hi) with 0 < lo <= 1 <= hi, got {self.fit_bone_range}"
            )
        self.fit_bone_range = (lo, hi)
        if not (math.isfinite(self.max_move_mm) and self.max_move_mm >= 0):
            raise ValueError(f"max_move_mm must be finite and >= 0 (0: no check), got {self.max_move_mm}")
        if not 0 <= self.min_field_fraction <= 1:
            raise ValueError(f"min_field_fraction must be in [0, 1] (0: no check), got {self.min_field_fraction}")
        if not 0 <= self.worst_weight <= 1:
            raise ValueError(f"worst_weight must be in [0, 1], got {self.worst_weight}")
        if not 0 <= self.patch_weight <= 1:
            raise ValueError(f"patch_weight must be in [0, 1], got {self.patch_weight}")
        if self.patch_size < 2:
            raise ValueError(f"patch_size must be >= 2, got {self.patch_size}")
        if not 0 <= self.border < 0.5:
            raise ValueError(f"border must be a fraction in [0, 0.5), got {self.border}")
        if not self.scales or any(s < 1 for s in self.scales):
            raise ValueError(f"scales must be downsampling factors >= 1, got {self.scales}")
        if len(self.scales) > self.iterations:
            raise ValueError(
                f"{len(self.scales)} scales need at least as many iterations, got {self.iterations}"
            )
        for name in ("scale_shares", "scale_lr"):
            v = getattr(self, name)
            if v is None:
                continue
            v = tuple(float(x) for x in v)
            if len(v) != len(self.scales):
                raise ValueError(
                    f"{name} has {len(v)} entries but there are {len(self.scales)} scales {self.scales}: "
                    f"give one per scale (or none)"
                )
            if not all(math.isfinite(x) and x > 0 for x in v):
                raise ValueError(f"{name} must be positive numbers, got {v}")
            setattr(self, name, v)
        for name in ("step_size", "plateau_patience", "max_plateaus", "check_every", "trajectory_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.engine not in ("auto", "loop", "static", "graph"):
            raise ValueError(f"engine must be one of auto, loop, static, graph; got {self.engine!r}")
        if not (0 < self.step_gamma <= 1 and 0 < self.plateau_factor < 1):
            raise ValueError("step_gamma must be in (0, 1] and plateau_factor in (0, 1)")

    @property
    def returned_iterate(self) -> str:
        """``"last iterate"`` or ``"best-similarity iterate"``: which pose a registration returns."""
        return "best-similarity iterate" if self.return_best else "last iterate"

    def iterations_per_scale(self) -> list[int]:
        """``iterations`` split over ``scales`` by ``scale_shares`` (rounded down, at least 1 each, the
        remainder to the last scale); equal shares without them."""
        n = len(self.scales)
        if self.scale_shares is None:
            base = self.iterations // n
            return [base] * (n - 1) + [self.iterations - base * (n - 1)]
        total = sum(self.scale_shares)
        counts = [max(1, int(self.iterations * w / total)) for w in self.scale_shares[:-1]]
        while sum(counts) > self.iterations - 1:  # tiny budgets: leave the last scale at least one
            k = max(range(n - 1), key=lambda i: counts[i])
            counts[k] -= 1
        return counts + [self.iterations - sum(counts)]

    def lr_per_scale(self) -> list[float]:
        """The factor of the learning rates at each scale (``scale_lr``, or 1)."""
        return list(self.scale_lr or (1.0,) * len(self.scales))


#: Named fine-registration recipes (:func:`register_preset`); every field not named is the paper's default.
#: ``paper``: the paper's §3B.3. ``diffpose``: DiffPose's test-time optimisation — multiscale NCC (global + 13 × 13
#: patches), Adam 7.5e-3 rad / 7.5 mm, StepLR(25, 0.9), 500 iterations (its single view needs no weighting).
#: ``robust``: the best of the configurations measured on simulated X-rays with another physics than the DRRs'
#: (docs/results.md): multiscale NCC, coarse-to-fine (4, 2, 1), StepLR, a quarter of the paper's learning rates
#: (the larger ones threw outlier views off), the best-similarity iterate, the bone contrast fitted per view and
#: three restarts (5°, 25 mm); on 50 views at 128² (H100) median 0.77 mm, 56 % under 1 mm, against the paper's
#: 7.16 mm and 0 %: short of the 0.3 mm / 98 % goal. ``global``: ``robust``'s local stage without its restarts,
#: after a global stage of 64 candidates × 3 rounds (4°, 30 mm, scored at half the image size): on 12 views at 64²
#: (2-core CPU) views over 10 mm 17 % against ``robust``'s 25 %, worst view 54 against 336 mm, a median of 1.94
#: against 2.13 mm, at a fifth of ``robust``'s time (docs/results.md). ``rig``: ``global``'s stages at
#: the paper's learning rates, in the joint mode (one pose tied through the views' known relation): on 32
#: views of a fixed PA + LAT rig from a regressor's estimates 107 mm off (128², 2-core CPU) median 0.57 mm,
#: 62 % under 1 mm, 25 % over 10 mm, against the paper's 7.61 mm, 3 % and 44 %; with up to two retries of the
#: pairs that end below a similarity of 0.85 (``retries``): 0.31 mm, 81 % and 6 % (DiffDRR's chest CT, 40
#: views: 0.21 mm, 70 %, 30 % without, 0.10 mm, 95 %, 5 % with them); the retries starting with an 11³
#: translation grid (``retry_grid``, its 4 best maxima refined): on the chest CT 0.10 mm, 100 % under 1 mm,
#: 0 % over 10 mm. The default for such views.
_ROBUST_LOCAL: dict[str, Any] = {  # the local stage that ``robust`` and ``global`` share
    "similarity": "mncc",
    "scales": (4, 2, 1),
    "schedule": "step",
    "lr_rot": 1.75e-3,
    "lr_trans": 1.75,
    "return_best": True,
    "fit_bone": True,
}
REGISTER_PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "diffpose": {
        "similarity": "mncc",
        "schedule": "step",
        "lr_rot": 7.5e-3,
        "lr_trans": 7.5,
        "weighting": "equal",
    },
    "robust": {
        **_ROBUST_LOCAL,
        "restarts": 3,
        "restart_rot_deg": 5.0,
        "restart_trans_mm": 25.0,
    },
    "global": {
        **_ROBUST_LOCAL,
        "global_candidates": 64,
        "global_keep": 1,
        "global_rot_deg": 4.0,
        "global_trans_mm": 30.0,
        "global_scale": 2,
    },
}
REGISTER_PRESETS["rig"] = {
    **REGISTER_PRESETS["global"],
    "lr_rot": RegisterConfig.lr_rot,  # the paper's rates: a tied pose travels far without being thrown off
    "lr_trans": RegisterConfig.lr_trans,
    "mode": "joint",
    "retries": 2,  # a tied pair that ends below 0.85 runs again: most of the gross failures end there
    # the retries start with an 11³ translation grid (±250 mm) whose 4 best maxima are each refined: on
    # the chest CT it recovered the one gross failure left (an estimate 200-280 mm off, its rotation 7°),
    # +38 s per pair on a 2-core CPU (docs/results.md)
    "retry_grid": 11,
    "global_grid_keep": 4,
    # equal shares and one rate per scale: on the chest CT --scale-shares 6,3,1 --scale-lr 1,0.3,0.1 (116 s
    # per pair against 179 s) and a short finest scale (--iterations 382 --scale-shares 166,166,50 --scale-lr
    # 1,1,0.1: 104 s) met the CPU wall but lost pairs the default recovers (two and one) (docs/results.md)
}

#: What ``--preset auto`` (the command lines' default) means: ``rig`` where the views are a fixed PA + LAT
#: rig, whose relation the joint mode needs, else the paper's refinement.
AUTO_PRESET = {"fixed": "rig", "temporal": "paper"}


#: The :class:`RegisterConfig` fields a preset may set (the command-line options that default to the preset's).
PRESET_FIELDS = (
    "iterations", "lr_rot", "lr_trans", "similarity", "patch_size", "weighting", "worst_weight", "schedule",
    "scales", "scale_shares", "scale_lr", "carry_moments", "return_best", "restarts", "restart_rot_deg",
    "restart_trans_mm",
    "fit_bone", "global_candidates", "global_rounds", "global_keep", "global_rot_deg", "global_trans_mm",
    "global_shrink", "global_scale", "global_grid", "global_grid_mm", "global_grid_scale", "global_grid_keep",
    "retry_grid",
    "retries", "retry_below", "retry_widen", "hypotheses", "mode",
)  # fmt: skip


def register_preset(name: str, **overrides) -> RegisterConfig:
    """The :class:`RegisterConfig` of a named preset (:data:`REGISTER_PRESETS`), then ``overrides``."""
    if name not in REGISTER_PRESETS:
        raise ValueError(f"unknown registration preset {name!r}; choose one of {sorted(REGISTER_PRESETS)}")
    return RegisterConfig(**{**REGISTER_PRESETS[name], **overrides})
