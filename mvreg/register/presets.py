"""The named fine-registration recipes (:data:`REGISTER_PRESETS`), each a small literal of the parts of
:class:`~.config.RegisterConfig`, and what ``--preset auto`` means (:data:`AUTO_PRESET`)."""

from __future__ import annotations

import dataclasses
from typing import Any, Mapping

from .config import (
    Checks, DRRModel, GlobalSearch, Grid, LocalConfig, Optimizer, Recapture, RegisterConfig, Restarts, Retries, Similarity,
    levels,
)

#: Named fine-registration recipes (:func:`register_preset`); every part not named is the paper's default.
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
#: translation grid (``retries.grid``, its 4 best maxima refined): on the chest CT 0.10 mm, 100 % under 1 mm,
#: 0 % over 10 mm. The default for such views. ``temporal``: ``global``'s stages with up to two retries of the
#: pairs that end below a verification threshold, then each view still below it searched again on its own after a
#: rotation grid (the recapture stage), the views still below it flagged, the coarse renders from the shrunk
#: volume: on 100 views of the chest CT's temporal pairs (H200, 256²) 98 % of the 92 views that show the patient
#: under 1 mm and none over 10 mm, against the paper's 2 % and 3 %; the status by gradient correlation, which
#: flags a far view that mncc verified (below; docs/results.md).
#: The default for temporal views.
_ROBUST_LOCAL = LocalConfig(  # the local stage that ``robust`` and ``global`` share
    levels=levels(4, 2, 1),
    optimizer=Optimizer(lr_rot=1.75e-3, lr_trans=1.75, schedule="step"),
    similarity=Similarity("mncc", fit_bone=True),
    return_best=True,
)
_GLOBAL = GlobalSearch(candidates=64, keep=1, rot_deg=4.0, trans_mm=30.0, scale=2)
#: ``temporal``'s verification (the status; which views the retries and the recapture stage search again):
#: gradient correlation at the final pose, at the working size. mncc, the similarity the local stage ascends,
#: cannot tell a local optimum that matches the intensities from a capture: on 6 held-out pairs (CPU, 128², seed
#: 2027) a view 42 mm off verified at mncc 0.909, above 5 of the 10 views under 3 mm; its gradient correlation
#: was 0.54 against 0.958-0.985 for theirs. Read off that set and 100 views of a dev set (H200, 256², seed 2026:
#: captured views gc >= 0.927 but one, 0.755 with the body on 21 % of the detector; far views <= 0.793), 0.9 then
#: reported no view over 10 mm ok on 100 held-out views (seed 2028) nor on 100 X-rays rendered by DiffDRR, and
#: flagged 1 captured view of 94 and of 85, where mncc at 0.82 flagged 15 of the 94 (docs/results.md). Retrying
#: by gc (below) rather than by mncc below 0.82 captured the same views on those three sets in 1.00-1.43 s per pair
#: against 1.44-1.59 (H200); skipping the views that show no structure (``min_structure``), in 0.90-1.24 s.
TEMPORAL_VERIFY_MEASURE = "gc"
TEMPORAL_VERIFY_BELOW = 0.9
REGISTER_PRESETS: dict[str, RegisterConfig] = {
    "paper": RegisterConfig(),
    "diffpose": RegisterConfig(local=LocalConfig(
        optimizer=Optimizer(lr_rot=7.5e-3, lr_trans=7.5, schedule="step"), similarity=Similarity("mncc"),
        weighting="equal",
    )),  # fmt: skip
    "robust": RegisterConfig(local=_ROBUST_LOCAL, restarts=Restarts(count=3, rot_deg=5.0, trans_mm=25.0)),
    "global": RegisterConfig(local=_ROBUST_LOCAL, global_search=_GLOBAL),
    "rig": RegisterConfig(
        # the paper's rates: a tied pose travels far without being thrown off
        local=dataclasses.replace(_ROBUST_LOCAL, optimizer=Optimizer(schedule="step")),
        global_search=_GLOBAL,
        # a tied pair that ends below 0.85 runs again, from an 11³ translation grid (±250 mm) whose 4 best
        # maxima are each refined: on the chest CT it recovered the one gross failure left (an estimate
        # 200-280 mm off, its rotation 7°), +38 s per pair on a 2-core CPU (docs/results.md). Equal level
        # shares and one rate: on the chest CT shares 6,3,1 with rates 1,0.3,0.1 (116 s per pair against 179
        # s) and a short finest level (382 iterations, shares 166,166,50, rates 1,1,0.1: 104 s) met the CPU
        # wall but lost pairs the default recovers (two and one) (docs/results.md)
        retries=Retries(count=2, grid=Grid(points=11, keep=4)),
        # the status: a pair still below retries.below after them is a warning (on the chest CT every pair left
        # over 10 mm ended at or below 0.81); max_move is off: a regressor's estimate 100-200 mm off must move
        # that far to be corrected, and the check flagged 4 of 12 captured views (docs/results.md)
        checks=Checks(max_move_mm=0.0),
        mode="joint",
    ),
    "temporal": RegisterConfig(
        # global's stages: on 100 views of temporal pairs of the chest CT (H100, 256²) 85 % under 1 mm against
        # the paper's 0 %. A pair with a view whose gradient correlation at the final pose is below 0.9 runs
        # again, its global search widened (by mncc below 0.82 instead, captured partial views ran again: 15 of
        # 94 captured held-out views ended below it); then each view still below 0.9 is searched again on its
        # own after a rotation grid (±24°, 8° apart), kept only where its gc rises: the views left over 10 mm
        # inside the field had started 11-19° off in rotation. A view still below 0.9 is a warning, whatever its
        # mncc. The coarse renders read the shrunk volume (the pyramid): the same views captured, 1.75 against
        # 2.37 s per pair (H200). max_move is off: an estimate far off must move far to be corrected, and the
        # check flagged nearly every such view; so is the field check: a view recaptured from 42 mm to 0.5 mm
        # (held-out pair, CPU) was flagged because less of the CT projects onto the detector at the truth (2 %)
        # than at its start (6 %) (docs/results.md).
        local=_ROBUST_LOCAL,
        global_search=_GLOBAL,
        retries=Retries(count=2, below=TEMPORAL_VERIFY_BELOW, score="verification", flag=False),
        recapture=Recapture(below=TEMPORAL_VERIFY_BELOW),
        checks=Checks(verify_measure=TEMPORAL_VERIFY_MEASURE, verify_below=TEMPORAL_VERIFY_BELOW, max_move_mm=0.0,
                      min_field_fraction=0.0, min_structure=0.5),
        drr=DRRModel(pyramid=True),
    ),
}

#: What ``--preset auto`` (the command lines' default) means: ``rig`` where the views are a fixed PA + LAT
#: rig, whose relation the joint mode needs, else ``temporal``.
AUTO_PRESET = {"fixed": "rig", "temporal": "temporal"}


def register_preset(name: str, settings: Mapping[str, Any] | None = None) -> RegisterConfig:
    """The :class:`RegisterConfig` of a named preset (:data:`REGISTER_PRESETS`), then ``settings`` (dotted
    paths, :meth:`RegisterConfig.with_settings`)."""
    if name not in REGISTER_PRESETS:
        raise ValueError(f"unknown registration preset {name!r}; choose one of {sorted(REGISTER_PRESETS)}")
    cfg = REGISTER_PRESETS[name]
    return cfg.with_settings(settings, source=f"preset {name!r}") if settings else cfg
