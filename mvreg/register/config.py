"""Fine registration's configuration, shaped like its stages: :class:`RegisterConfig` holds the local
optimisation (:class:`LocalConfig`: its :class:`Optimizer`, :class:`Similarity` and pyramid of
:class:`Level`\\ s), an optional global search (:class:`GlobalSearch`, with an optional translation
:class:`Grid`), optional :class:`Restarts` and :class:`Retries`, the :class:`Checks` and the DRR model
(:class:`DRRModel`). An absent stage is ``None``. Each part checks its own fields when it is made and
describes itself (:meth:`describe`); the rules between parts live in :class:`RegisterConfig`.

Settings are addressed by dotted paths, the same from Python, a config file and the command line
(:meth:`RegisterConfig.with_settings`, ``--set local.optimizer.lr_rot=0.002``; :mod:`.paths`): a path into
an absent stage creates it with its defaults, a stage set to ``none`` removes it. The named presets
(:mod:`.presets`) are small literals of these parts.

Adding a setting is one field of the part it belongs to (its default, its check in that part's
``__post_init__``); the paths, the config files and ``--set`` know it from the field itself.

Over 500 lines: it is registration's one schema — every part with its defaults, checks and description, read
top to bottom as the list of every setting; split, a setting's part and the rule between parts would sit in
different files.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Mapping

from .paths import apply_settings
from .paths import check as _check
from .paths import check_choice as _choice
from .paths import check_finite as _finite
from .paths import check_int as _positive_int

RESULT_FORMAT = "mvreg-registration-v1"


@dataclass(frozen=True)
class Optimizer:
    """Adam on the pose parameters and its learning-rate schedule.

    Attributes:
        lr_rot, lr_trans: learning rates of the rotation (rad) and translation (mm) parameters (the paper's 7e-3
            and 7).
        schedule: ``"none"`` (the paper's constant rates), ``"step"`` (× ``step_gamma`` every ``step_size``
            iterations, DiffPose's StepLR(25, 0.9)) or ``"plateau"`` (× ``plateau_factor`` after
            ``plateau_patience`` iterations without a relative loss improvement of ``plateau_threshold``; a group
            stops after ``max_plateaus`` plateaus — early stopping, as xvr — and goes back to its best iterate
            of the level).
        carry_moments: one Adam over all the levels, its moments and step count carried from one level to the
            next (the schedule still restarts per level); ``False`` (xvr's): a fresh Adam per level. On the
            chest CT of docs/results.md carrying did not end the pairs closer: no preset uses it.
    """

    lr_rot: float = 7e-3
    lr_trans: float = 7.0
    schedule: str = "none"
    step_size: int = 25
    step_gamma: float = 0.9
    plateau_patience: int = 20
    plateau_factor: float = 0.5
    plateau_threshold: float = 1e-4
    max_plateaus: int = 3
    carry_moments: bool = False

    def __post_init__(self):
        for name in ("lr_rot", "lr_trans"):
            v = getattr(self, name)
            _check(isinstance(v, (int, float)) and math.isfinite(v) and v > 0, f"{name} must be positive, got {v}")
        _choice("schedule", self.schedule, ("none", "step", "plateau"))
        for name in ("step_size", "plateau_patience", "max_plateaus"):
            _check(getattr(self, name) >= 1, f"{name} must be >= 1, got {getattr(self, name)}")
        _check(0 < self.step_gamma <= 1 and 0 < self.plateau_factor < 1,
               "step_gamma must be in (0, 1] and plateau_factor in (0, 1)")  # fmt: skip

    def describe(self) -> str:
        return f"schedule {self.schedule}"


@dataclass(frozen=True)
class Similarity:
    """What the local stage ascends (and the global stage scores).

    Attributes:
        measure: ``"ncc"`` (global NCC, the paper's), ``"mncc"`` (DiffPose's multiscale NCC: global and the
            mean NCC of every ``patch_size²`` window, weighted ``1 − patch_weight`` and ``patch_weight``),
            ``"mncc_fg"`` (``"mncc"`` whose window term counts only the windows where the DRR has contrast: for
            the verification, :class:`Checks`) or ``"gc"`` (gradient correlation: the mean of the NCCs of the
            two Sobel derivatives).
        patch_size, patch_weight: the patch term of ``"mncc"`` (px at the image size; it scales with a level).
        border: the outer fraction of each image side that the similarity ignores (e.g. where collimator
            shutters may lie; DiffPose crops 50 of 1536 px, 3.3 %); 0 counts every pixel.
        fit_bone: render bone (HU > 350) and the rest as two channels and, at every iteration and for every
            view, give the bone channel the factor that best explains the X-ray (least squares of the X-ray on
            the two channels and a constant, over the similarity's pixels), clamped to ``fit_bone_range``: the
            similarity then no longer depends on the bone contrast the DRRs assumed.
        fit_bone_range: ``(lo, hi)`` bounds of that factor, relative to the DRR model's ``bone_multiplier``.
    """

    measure: str = "ncc"
    patch_size: int = 13
    patch_weight: float = 0.5
    border: float = 0.0
    fit_bone: bool = False
    fit_bone_range: tuple[float, float] = (0.25, 4.0)

    def __post_init__(self):
        _choice("similarity", self.measure, ("ncc", "mncc", "mncc_fg", "gc"))
        _check(self.patch_size >= 2, f"patch_size must be >= 2, got {self.patch_size}")
        _check(0 <= self.patch_weight <= 1, f"patch_weight must be in [0, 1], got {self.patch_weight}")
        _check(0 <= self.border < 0.5, f"border must be a fraction in [0, 0.5), got {self.border}")
        lo, hi = (float(v) for v in self.fit_bone_range)
        _check(math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= 1 <= hi,
               f"fit_bone_range must be (lo, hi) with 0 < lo <= 1 <= hi, got {self.fit_bone_range}")  # fmt: skip
        object.__setattr__(self, "fit_bone_range", (lo, hi))


@dataclass(frozen=True)
class Level:
    """One level of the coarse-to-fine pyramid: the images downsampled by ``factor``, ``share`` the relative
    share of the local stage's iterations spent there, ``lr`` a factor of both learning rates there. Every level
    starts a fresh Adam (unless :attr:`Optimizer.carry_moments`), whose first steps move each parameter by about
    its learning rate: at the paper's rates (7 mm) that throws a pose converged at the coarser level several mm
    off, which a smaller ``lr`` at the finer levels avoids."""

    factor: int = 1
    share: float = 1.0
    lr: float = 1.0

    def __post_init__(self):
        object.__setattr__(self, "factor", int(self.factor))
        _check(self.factor >= 1, f"a level's factor must be a downsampling factor >= 1, got {self.factor}")
        for name in ("share", "lr"):
            v = float(getattr(self, name))
            _check(math.isfinite(v) and v > 0, f"a level's {name} must be a positive number, got {v}")
            object.__setattr__(self, name, v)


def levels(*factors: int) -> tuple[Level, ...]:
    """Levels of the given downsampling factors, equal shares and rates: ``levels(4, 2, 1)``."""
    return tuple(Level(f) for f in factors)


@dataclass(frozen=True)
class LocalConfig:
    """The local stage: gradient ascent of the similarity from a start, coarse to fine (the paper's §3B.3).

    Attributes:
        iterations: optimisation steps in total, split over ``levels`` by their shares (rounded down, at least 1
            each, the remainder to the last level).
        levels: the coarse-to-fine pyramid, e.g. ``levels(4, 2, 1)``; ``(Level(1),)`` registers at the image
            size.
        optimizer, similarity: :class:`Optimizer`, :class:`Similarity`.
        weighting: ``"paper"`` — per iteration the view with the lowest similarity of its group weighted
            ``worst_weight``, the others sharing the rest; ``"equal"`` — every view ``1/N``.
        worst_weight: the paper's 0.8.
        return_best: return each pose at its best similarity of the last level; ``False`` (the paper's method)
            returns the last iterate.
        check_every: iterations between the (host-synchronising) early-stopping and NaN checks.
        trajectory_every: record the poses every this many iterations (similarities are kept every iteration).
        engine: what runs the iterations — ``"loop"`` (the host calls the iteration and stops a level early),
            ``"static"`` (the same iteration on tensors allocated once, every iteration called eagerly),
            ``"graph"`` (that iteration captured as a CUDA graph and replayed; CUDA only; falls back to
            ``"static"`` with a logged warning when capture fails) or ``"auto"`` (``"graph"`` on CUDA,
            ``"loop"`` on CPU). The results agree to float32 rounding.
    """

    iterations: int = 500
    levels: tuple[Level, ...] = (Level(),)
    optimizer: Optimizer = field(default_factory=Optimizer)
    similarity: Similarity = field(default_factory=Similarity)
    weighting: str = "paper"
    worst_weight: float = 0.8
    return_best: bool = False
    check_every: int = 50
    trajectory_every: int = 1
    engine: str = "auto"

    def __post_init__(self):
        _check(isinstance(self.iterations, int) and not isinstance(self.iterations, bool) and self.iterations >= 1,
               f"iterations must be a positive integer, got {self.iterations!r}")  # fmt: skip
        object.__setattr__(self, "levels", tuple(self.levels))
        _check(len(self.levels) > 0 and all(isinstance(lv, Level) for lv in self.levels),
               f"levels must be one or more Level, got {self.levels!r}")  # fmt: skip
        _check(len(self.levels) <= self.iterations,
               f"{len(self.levels)} levels need at least as many iterations, got {self.iterations}")  # fmt: skip
        _choice("weighting", self.weighting, ("paper", "equal"))
        _check(0 <= self.worst_weight <= 1, f"worst_weight must be in [0, 1], got {self.worst_weight}")
        for name in ("check_every", "trajectory_every"):
            _check(getattr(self, name) >= 1, f"{name} must be >= 1, got {getattr(self, name)}")
        _choice("engine", self.engine, ("auto", "loop", "static", "graph"))

    @property
    def factors(self) -> tuple[int, ...]:
        """The levels' downsampling factors, coarse to fine."""
        return tuple(lv.factor for lv in self.levels)

    @property
    def returned_iterate(self) -> str:
        """``"last iterate"`` or ``"best-similarity iterate"``: which pose a registration returns."""
        return "best-similarity iterate" if self.return_best else "last iterate"

    def iterations_per_level(self) -> list[int]:
        """``iterations`` split over the levels by their shares (rounded down, at least 1 each, the remainder
        to the last level)."""
        n = len(self.levels)
        shares = [lv.share for lv in self.levels]
        if len(set(shares)) == 1:  # equal shares: the integer split (no float rounding)
            base = self.iterations // n
            return [base] * (n - 1) + [self.iterations - base * (n - 1)]
        total = sum(shares)
        counts = [max(1, int(self.iterations * w / total)) for w in shares[:-1]]
        while sum(counts) > self.iterations - 1:  # tiny budgets: leave the last level at least one
            k = max(range(n - 1), key=lambda i: counts[i])
            counts[k] -= 1
        return counts + [self.iterations - sum(counts)]

    def lr_per_level(self) -> list[float]:
        """The factor of the learning rates at each level."""
        return [lv.lr for lv in self.levels]

    def describe(self) -> str:
        opt = self.optimizer
        scales = ",".join(str(f) for f in self.factors)
        if any(lv.share != self.levels[0].share for lv in self.levels) or any(lv.lr != 1 for lv in self.levels):
            its = ",".join(str(n) for n in self.iterations_per_level())
            scales += f" ({its} iterations, lr x{','.join(f'{x:g}' for x in self.lr_per_level())})"
        if opt.carry_moments and len(self.levels) > 1:
            scales += " (Adam carried over)"
        return (
            f"{self.similarity.measure}, {opt.describe()}, scales {scales}, lr {opt.lr_rot:g} / {opt.lr_trans:g}, "
            f"{self.iterations} iterations"
        )


@dataclass(frozen=True)
class Grid:
    """A grid scored before a global search's rounds: ``points`` (odd, ≥ 3) per component, ``points³``
    candidates around the start, scored at the image size / ``scale``; the rounds search around its ``keep``
    best local maxima, each refined, and the full-resolution similarity chooses, not the grid's coarse score.

    ``axes``: ``"translation"`` — the three translation components ``spacing_mm`` apart (no rotation), for a
    start whose translation is far off; ``"rotation"`` — the three rotation components (about the CT centre, in
    the camera's axes) ``spacing_deg`` apart (no translation), for a start whose rotation is far off: rotating
    about the CT centre keeps the centre's projection in place, so the image stays roughly aligned while the
    grid turns the view."""

    points: int = 11
    spacing_mm: float = 50.0
    scale: int = 4
    keep: int = 1
    axes: str = "translation"
    spacing_deg: float = 8.0

    def __post_init__(self):
        v = self.points
        _check(isinstance(v, int) and v >= 3 and v % 2 == 1,
               f"a grid needs an odd number >= 3 of points per axis (the start at the centre), "
               f"got {v!r}")  # fmt: skip
        _choice("the grid's axes", self.axes, ("translation", "rotation"))
        _check(isinstance(self.spacing_mm, (int, float)) and math.isfinite(self.spacing_mm) and self.spacing_mm > 0,
               f"the grid's spacing_mm must be a positive spacing in mm, got {self.spacing_mm}")  # fmt: skip
        _check(self.axes != "rotation" or (isinstance(self.spacing_deg, (int, float))
               and math.isfinite(self.spacing_deg) and 0 < self.spacing_deg * (self.points - 1) / 2 <= 90),
               f"the grid's spacing_deg must be a positive spacing in degrees whose half-width (points - 1) / 2 "
               f"x spacing_deg is at most 90, got {self.spacing_deg} with {self.points} points")  # fmt: skip
        _positive_int("the grid's scale", self.scale)
        _positive_int("the grid's keep", self.keep)
        _check(self.keep <= self.points**3,
               f"the grid's keep ({self.keep}) exceeds the grid's {self.points ** 3} points")

    def describe(self) -> str:
        step = f"{self.spacing_deg:g}°" if self.axes == "rotation" else f"{self.spacing_mm:g} mm"
        return f"a {self.axes} grid of {self.points}³ ({step}, 1/{self.scale}, {self.keep} maxima)"


@dataclass(frozen=True)
class GlobalSearch:
    """The global stage before the local one (:mod:`mvreg.register.global_search`): ``candidates`` poses per
    view and round (the start and ``candidates − 1`` seeded offsets), all scored in one batched render by the
    similarity at the image size / ``scale``.

    Attributes:
        candidates, rounds: per round; each round after the first samples around the best so far at the spread
            × ``shrink``.
        keep: ``M`` tracks: the ``M`` best candidates of the first round are searched on and each refined by
            the local stage (all ``M`` × groups in one batch); every view keeps the track of highest
            full-resolution similarity after refinement.
        rot_deg, trans_mm: the first round's spread, degrees and mm per twist component (the regressor's error
            distribution).
        shrink, scale, seed: the spread's factor per round, the downsampling factor of the scoring render and
            the seed of the offsets.
        grid: a translation :class:`Grid` before the rounds (``None``: none).
    """

    candidates: int = 64
    rounds: int = 3
    keep: int = 1
    rot_deg: float = 5.0
    trans_mm: float = 30.0
    shrink: float = 0.5
    scale: int = 4
    seed: int = 0
    grid: Grid | None = None

    def __post_init__(self):
        for name in ("candidates", "rounds", "keep", "scale"):
            _positive_int(f"global_search.{name}", getattr(self, name))
        _check(self.keep <= self.candidates,
               f"global_search.keep ({self.keep}) cannot exceed global_search.candidates ({self.candidates})")
        for name in ("rot_deg", "trans_mm"):
            _finite(f"global_search.{name}", getattr(self, name), 0)
        _check(not (self.candidates > 1 and self.rot_deg == 0 and self.trans_mm == 0),
               "a global search with no spread would score the start only: give it a spread (rot_deg, trans_mm)")
        _check(0 < self.shrink <= 1, f"global_search.shrink must be in (0, 1], got {self.shrink}")

    def widened(self, k: int, widen: float, grid: Grid | None) -> GlobalSearch:
        """The search of retry ``k``: seeded ``seed + k``, its spread × ``widen``, with translation ``grid``."""
        return dataclasses.replace(
            self, seed=self.seed + k, rot_deg=self.rot_deg * widen, trans_mm=self.trans_mm * widen, grid=grid
        )

    def describe(self) -> str:
        return (
            f"global stage {self.candidates} x {self.rounds} rounds ({self.rot_deg:g}°, {self.trans_mm:g} mm, "
            f"1/{self.scale}, keep {self.keep})" + (f" after {self.grid.describe()}" if self.grid else "")
        )


@dataclass(frozen=True)
class Restarts:
    """``count`` more local runs after the first, each from the first run's poses perturbed by ``N(0,
    rot_deg²)`` (degrees) and ``N(0, trans_mm²)`` (mm) per twist component, the perturbations seeded by
    ``seed``; every view keeps the run of highest full-resolution similarity."""

    count: int = 3
    rot_deg: float = 3.0
    trans_mm: float = 15.0
    seed: int = 0

    def __post_init__(self):
        _positive_int("restarts.count", self.count)
        for name in ("rot_deg", "trans_mm"):
            _finite(f"restarts.{name}", getattr(self, name), 0)
        _check(not (self.rot_deg == 0 and self.trans_mm == 0),
               "restarts with no perturbation would repeat the first run: give a restart noise")  # fmt: skip

    def describe(self) -> str:
        return f"{self.count} restarts ({self.rot_deg:g}°, {self.trans_mm:g} mm)"


@dataclass(frozen=True)
class Retries:
    """After the global and local stages, up to ``count`` more runs of both for the groups whose final
    full-resolution similarity (per group, the mean over its views when tied, the lowest view otherwise) is
    below ``below``: retry ``k`` starts again from the given starts, its global search re-seeded (``seed + k``)
    at ``widen ** k`` × the spread, after ``grid`` (``None``: the global search's own grid, if any); every view
    (every group, when tied) keeps the run of highest similarity. Only the groups still below the threshold pay
    for it, and a retry replaces a run only where it ends higher.

    ``below``: on the simulated X-rays of docs/results.md, tied pairs that ended under 1 mm had a mean
    ``mncc`` of 0.81–0.99, those that ended over 10 mm 0.41–0.81. ``score``: what is held to ``below`` —
    ``"similarity"``, the local stage's final similarity, or ``"verification"``, the verification score at the
    final pose (:class:`Checks` ``verify_measure``): partial views of a captured pose have a low similarity, not
    a low gradient correlation. ``flag``: the views still below it after the retries are warnings (the status of a
    registration without a verification of its own)."""

    count: int = 2
    below: float = 0.85
    widen: float = 2.0
    grid: Grid | None = None
    flag: bool = True
    score: str = "similarity"

    def __post_init__(self):
        _positive_int("retries.count", self.count)
        _check(isinstance(self.below, (int, float)) and math.isfinite(self.below) and -1 <= self.below <= 1,
               f"retries.below must be a similarity in [-1, 1], got {self.below}")  # fmt: skip
        _check(math.isfinite(self.widen) and self.widen >= 1, f"retries.widen must be >= 1, got {self.widen}")
        _check(isinstance(self.flag, bool), f"retries.flag must be true or false, got {self.flag!r}")
        _choice("retries.score", self.score, ("similarity", "verification"))

    def describe(self) -> str:
        return (
            f"up to {self.count} retries below {self.score} {self.below:g} (spread x{self.widen:g} each"
            + (f", {self.grid.describe()}" if self.grid else "")
            + ")"
            + ("" if self.flag else ", the views still below it not flagged")
        )


@dataclass(frozen=True)
class Partner:
    """Temporal pairs (two frames near one view, independent poses): a view left below
    ``checks.verify_below`` starts again from its partner view's registered pose when the partner scores above
    it — both frames show one patient from nearly one view, so the partner's pose lies within their small
    relative motion of the view's own — and runs the global stage (or the local stage alone, without a global
    search) from there; the view keeps the new run only where its verification score is higher. ``rounds``:
    how many times (each from the partners' latest poses)."""

    rounds: int = 1

    def __post_init__(self):
        _positive_int("partner.rounds", self.rounds)

    def describe(self) -> str:
        return f"views below the verification threshold restarted from their partner's pose (x{self.rounds})"


@dataclass(frozen=True)
class Recapture:
    """Views whose verification score (:class:`Checks`) is left below ``below`` searched again, each on its own: from the view's own start, a
    global search around it after ``grid`` (by default a 7³ grid of rotations 8° apart, ±24°, its 4 best maxima),
    each maximum refined by the local stage; the view keeps the new pose only where its verification score is
    higher — never a pose the verification likes less, and its partner view is left as it is. A regressor's
    estimate of a temporal view can be 11-19° off in rotation (docs/results.md), outside the global search's
    spread and the translation grid's reach."""

    below: float = 0.82
    grid: Grid = field(default_factory=lambda: Grid(axes="rotation", points=7, spacing_deg=8.0, keep=4))

    def __post_init__(self):
        _check(isinstance(self.below, (int, float)) and math.isfinite(self.below) and -1 <= self.below <= 1,
               f"recapture.below must be a verification score in [-1, 1], got {self.below}")  # fmt: skip

    def describe(self) -> str:
        return f"views verified below {self.below:g} searched again after {self.grid.describe()}"


@dataclass(frozen=True)
class Checks:
    """What flags a registered view.

    Attributes:
        fail_drop: a view fails when its final similarity is below its initial one by more than this.
        max_move_mm: a view that did not fail is a ``"warning"`` when its pose moved the CT (the mean
            displacement of the corners of its central half) more than this from the initial pose (mm; 0: off).
            Fine registration corrects a coarse pose; a larger move usually means it latched onto something
            else.
        min_field_fraction: a view is a ``"warning"`` when the share of the CT projecting onto the detector fell
            below this fraction of its share at the start (0: off).
        verify_measure, verify_below: every registered view is scored once more at its final pose, at full
            resolution, by ``verify_measure`` (the local stage's similarity settings, its border and fitted bone
            contrast, with this measure) — a verdict independent of what the optimisation ascended; a view
            scoring below ``verify_below`` is a ``"warning"`` ("not verified"), never ``"ok"`` (-1: no check;
            the score is recorded either way). The partner stage (:class:`Partner`) starts such views again.
        verify_size: the image size (pixels per side) the verification scores at: the working size divided by
            the nearest whole factor (0: the working size itself), so that one threshold means one thing at
            every working size (on the chest CT's temporal pairs the scores moved by under 0.02 between 256²,
            128² and 64², docs/results.md).
            With ``DRRModel.pyramid`` a verification at a smaller size renders the shrunk volume, as every render
            at a downsampling factor does.
        min_structure: a view whose X-ray shows no structure — it keeps less than this share of its variance
            averaged over cells of 1/16 of its side (:func:`mvreg.preprocess.structure_share`; noise keeps
            little, anatomy nearly all) — is a ``"warning"`` ("no structure"), and no later stage (retries,
            partner, recapture) searches it again: nothing in it can be registered (0: off).
    """

    fail_drop: float = 0.0
    max_move_mm: float = 100.0
    min_field_fraction: float = 0.5
    verify_measure: str = "mncc"
    verify_below: float = -1.0
    verify_size: int = 0
    min_structure: float = 0.0

    def __post_init__(self):
        _finite("max_move_mm", self.max_move_mm, 0, " (0: no check)")
        _choice("verify_measure", self.verify_measure, ("ncc", "mncc", "mncc_fg", "gc"))
        _check(isinstance(self.verify_size, int) and self.verify_size >= 0,
               f"verify_size must be a size in pixels (0: the working size), got {self.verify_size!r}")
        _check(isinstance(self.verify_below, (int, float)) and -1 <= self.verify_below <= 1,
               f"verify_below must be a similarity in [-1, 1] (-1: no check), got {self.verify_below}")  # fmt: skip
        _check(0 <= self.min_field_fraction <= 1,
               f"min_field_fraction must be in [0, 1] (0: no check), got {self.min_field_fraction}")  # fmt: skip
        _check(isinstance(self.min_structure, (int, float)) and 0 <= self.min_structure < 1,
               f"min_structure must be in [0, 1) (0: no check), got {self.min_structure!r}")  # fmt: skip


@dataclass(frozen=True)
class DRRModel:
    """What the registration's DRRs integrate: ``intensity`` ``"diffdrr"`` (DiffDRR's bone-weighted density,
    DiffPose's choice for real X-rays) or ``"mu"`` (linear attenuation, mm⁻¹) — see
    :func:`mvreg.scene.intensity_volume` — with bone contrast ``bone_multiplier`` (DiffPose's test-time 2.5).
    ``pyramid``: every render at a downsampling factor ``f > 1`` (the coarse levels, the global search, its
    grids, the cross-view hypotheses) integrates the volume averaged over ``f³`` voxels
    (:func:`mvreg.register.problem.shrink_volume`), as ITK's multi-resolution registration shrinks both
    images per level; the full-resolution levels and the verdicts use the volume as it is."""

    intensity: str = "diffdrr"
    bone_multiplier: float = 2.5
    pyramid: bool = False

    def __post_init__(self):
        _choice("intensity", self.intensity, ("diffdrr", "mu"))
        v = self.bone_multiplier
        ok = isinstance(v, (int, float)) and math.isfinite(v) and v > 0
        _check(ok, f"bone_multiplier must be positive, got {v}")


@dataclass(frozen=True)
class RegisterConfig:
    """Fine-registration settings, one part per stage (defaults: the paper's §3B.3).

    Attributes:
        local: :class:`LocalConfig`, the local optimisation every registration runs.
        global_search: :class:`GlobalSearch` before the local stage, or ``None`` (the paper's).
        restarts: :class:`Restarts` after it, or ``None`` (the paper's).
        retries: :class:`Retries` of both stages for the groups that end low, or ``None``; needs the global
            search.
        partner: :class:`Partner`, temporal views below the verification threshold restarted from their
            partner's pose, or ``None``; needs ``checks.verify_below`` and independent views.
        recapture: :class:`Recapture`, views with a low verification score searched again from their own
            start after a grid, or ``None``; needs a global search and independent views.
        checks: :class:`Checks`, what flags a view.
        drr: :class:`DRRModel`, what the DRRs integrate.
        mode: ``"independent"`` (one pose per view, the paper's) or ``"joint"`` (one pose per group, tied
            through the views' known relation: :mod:`mvreg.register`).
        hypotheses: ``"own"`` (the paper's): each view starts from its own estimate (joint: their mean);
            ``"cross"``: each view (joint: each group) starts from the best-scoring of the cross-view
            hypotheses — every view's estimate carried through the views' known relation, scored like the
            global stage at the image size / ``global_search.scale`` (4 without a global search)
            (:mod:`mvreg.register.hypotheses`).
    """

    local: LocalConfig = field(default_factory=LocalConfig)
    global_search: GlobalSearch | None = None
    restarts: Restarts | None = None
    retries: Retries | None = None
    partner: Partner | None = None
    recapture: Recapture | None = None
    checks: Checks = field(default_factory=Checks)
    drr: DRRModel = field(default_factory=DRRModel)
    mode: str = "independent"
    hypotheses: str = "own"

    def __post_init__(self):
        _choice("mode", self.mode, ("independent", "joint"))
        _choice("hypotheses", self.hypotheses, ("own", "cross"))
        _check(self.retries is None or self.global_search is not None,
               "retries run the global stage again, re-seeded: they need a global search (--set "
               "global_search.candidates=64, or --preset global / rig)")  # fmt: skip
        _check(self.partner is None or (self.checks.verify_below > -1 and self.mode == "independent"),
               "the partner stage restarts views below checks.verify_below from their partner's pose: it needs "
               "a verification threshold (--set checks.verify_below=S) and independent views")  # fmt: skip
        _check(self.recapture is None or (self.mode == "independent" and self.global_search is not None),
               "the recapture stage searches views with a low verification score again through the global stage: "
               "it needs a global search (--set global_search.candidates=64, or --preset global) and independent "
               "views")  # fmt: skip

    @property
    def score_scale(self) -> int:
        """The downsampling factor at which the cross-view hypotheses are scored: the global search's."""
        return GlobalSearch.scale if self.global_search is None else self.global_search.scale

    def describe(self, fixed: bool) -> str:
        """One line naming the setting; the joint mode of temporal views is marked "oracle twists" (it is
        given the true twists between the views, which real pairs do not have)."""
        mode = self.mode
        if mode == "joint":
            mode = "joint through the fixed rig" if fixed else "joint, oracle twists"
        parts = [mode, self.local.describe()]
        parts += [stage.describe() for stage in (self.restarts, self.global_search, self.retries, self.partner, self.recapture)
                  if stage]  # fmt: skip
        if self.drr.pyramid:
            parts.append("coarse renders from the shrunk volume (pyramid)")
        if self.checks.verify_below > -1:
            parts.append(f"verified by {self.checks.verify_measure} >= {self.checks.verify_below:g}")
        if self.local.similarity.fit_bone:
            parts.append("bone contrast fitted")
        if self.hypotheses == "cross":
            parts.append("starts chosen among the cross-view hypotheses" + ("" if fixed else " (oracle twists)"))
        return ", ".join(parts) + f", returns the {self.local.returned_iterate}"

    def with_settings(self, settings: Mapping[str, Any], source: str = "settings") -> RegisterConfig:
        """A copy with ``settings`` applied: ``{"local.optimizer.lr_rot": 2e-3, "retries.count": 2, ...}``
        (dotted paths, values of the field's type or strings as a command line gives them; the rules between
        parts checked once, after all of them). A path into an absent stage creates it with its defaults; a
        stage set to ``None`` or ``"none"`` removes it. ``local.levels`` takes factors (``"4,2,1"``) or
        ``factor:share:lr`` triples (``"4:6:1,2:3:0.3,1:1:0.1"``, or a list of such tables in a file).

        Raises:
            ValueError: an unknown path (naming the valid keys there), a value of the wrong type, or a value a
                part refuses.
        """
        return apply_settings(self, settings, source, special={"levels": _parse_levels})


def _parse_levels(value, where: str) -> tuple[Level, ...]:
    """``"4,2,1"``, ``"4:6:1,2:3:0.3,1:1:0.1"``, ``[4, 2, 1]`` or ``[{factor, share, lr}, ...]`` → levels."""
    if isinstance(value, str):
        items = value.split(",")
    else:
        items = list(value) if isinstance(value, (list, tuple)) else [value]
    out = []
    try:
        for item in items:
            if isinstance(item, Level):
                out.append(item)
            elif isinstance(item, Mapping):
                out.append(Level(**item))
            else:
                parts = [p for p in str(item).strip().split(":")]
                if not 1 <= len(parts) <= 3 or not parts[0]:
                    raise ValueError(item)
                out.append(Level(int(parts[0]), *(float(p) for p in parts[1:])))
    except (TypeError, ValueError) as exc:
        raise ValueError(
            f"{where}: levels are downsampling factors (4,2,1) or factor:share:lr triples "
            f"(4:6:1,2:3:0.3,1:1:0.1), got {value!r} ({exc})"
        ) from None
    return tuple(out)
