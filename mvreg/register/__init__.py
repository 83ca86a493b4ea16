"""``python -m mvreg.register``: multi-view fine registration of X-rays to a CT (the paper's §3B.3 and §3C).

Start from the regressor's prediction for each view (or from given poses), then optimise the poses by gradient
ascent on the image similarity between each X-ray and the DRR at its pose, all views of all groups rendered in
**one** ``warp_drr.DRR`` call per iteration.

The paper's method (:class:`RegisterConfig` defaults): every view's pose in se(3), Adam with learning rate
7e-3 for the rotation (rad) and 7 for the translation (mm), NCC, and per iteration the view with the lower NCC
weighted 0.8, the other 0.2; 500 iterations. Options, to measure which is best: DiffPose's multiscale NCC
(global + 13 × 13 patches, 0.5 / 0.5), coarse-to-fine resolutions, StepLR(25, 0.9) or a plateau schedule with
early stopping, and joint modes that tie the views of a group through their known relation.

Pose parametrisations (:class:`PoseModel`), each ``T[g, i] = A[g, i] · Exp(x[g, k] + d[g, i]) · B[g, i]``:

- ``independent`` (the paper's): one twist per view, ``k = i``, around its initial pose ``T0`` in a frame at the
  rotation centre ``c`` (the CT centre) with the initial camera's axes: ``A = [R0, c]``, ``B = A⁻¹ T0``, ``d = 0``,
  ``x0 = 0`` — the rotation turns the camera about the CT centre (rad about its column / row / depth axes), the
  translation moves it along them (mm).
- ``joint``: one twist per group, ``k = 0``: for temporal views ``A = T_world_from_iso``, ``B = T_iso_from_cam_ref``
  and ``d_i`` the known twist of view ``i`` relative to view 1 (``ε_i = ε_1 + d_i``, as training samples them);
  for a fixed PA + LAT rig ``B_i`` the rig's per-view references and ``d = 0`` (one shared patient pose,
  :mod:`mvreg.fixed_views`).

Note on the 0.8 / 0.2 weighting: with independent poses each view's parameters see only their own loss term, and
Adam divides by the running gradient scale, so a constant per-view weight would change nothing; the weighting
acts through the switches between views and, in the joint modes, on the shared parameters.

A registration whose similarity falls below its start, whose pose is not finite, or whose pose leaves the
volume (the CT centre projects outside the detector, the source lies inside the CT, or the DRR is empty) is
reported with ``status = "failed"`` and the reason; the pose is still written, flagged.

The package, by concern: :mod:`.config` (:class:`RegisterConfig`, presets), :mod:`.problem`
(:class:`RegistrationProblem`: the volume, affine, detector and targets, and the one place a DRR is built),
:mod:`.pipeline` (:func:`register`: the stages in order, then the checks), :mod:`.stages` (the local and global
stages, restarts, retries), :mod:`.selection` (which run each view keeps), :mod:`.local` (one coarse-to-fine
optimisation) and :mod:`.static_level` (its iteration as a static-state program, capturable as a CUDA graph),
:mod:`.global_search`, :mod:`.result` (:class:`RegistrationResult`, the failure checks), :mod:`.checks` (the
plausibility warnings), :mod:`.similarity` (NCC, multiscale NCC, view weights), :mod:`.optim` (Adam, the
tangent-space steps), :mod:`.poses` (:class:`PoseModel`), :mod:`.coarse` (the regressor stage and its checks)
and the command line (:mod:`.options`, :mod:`.cli`), which loads only when asked for.
"""

from .._lazy import lazy_attributes
from .coarse import check_ct, check_geometry, predict_twists
from .config import (
    RESULT_FORMAT,
    Checks,
    DRRModel,
    GlobalSearch,
    Grid,
    Level,
    LocalConfig,
    Optimizer,
    Partner,
    Recapture,
    RegisterConfig,
    Restarts,
    Retries,
    Similarity,
    levels,
)
from .presets import REGISTER_PRESETS, register_preset
from .optim import adam_update, exp_step
from .pipeline import register
from .poses import PoseModel
from .problem import RegistrationProblem, registration_bone, registration_volume
from .result import RegistrationResult
from .similarity import bone_fit, similarity_target, view_weights

__all__ = [
    "Checks",
    "DRRModel",
    "GlobalSearch",
    "Grid",
    "Level",
    "LocalConfig",
    "Optimizer",
    "Partner",
    "Recapture",
    "PoseModel",
    "RegisterConfig",
    "REGISTER_PRESETS",
    "RESULT_FORMAT",
    "RegistrationProblem",
    "RegistrationResult",
    "Restarts",
    "Retries",
    "Similarity",
    "adam_update",
    "bone_fit",
    "build_parser",
    "check_ct",
    "check_geometry",
    "chosen_preset",
    "exp_step",
    "levels",
    "main",
    "predict_twists",
    "register",
    "register_preset",
    "registration_bone",
    "registration_volume",
    "similarity_target",
    "view_weights",
]

# The command line (argparse) loads on first use: the engine imports and runs without it.
__getattr__ = lazy_attributes(
    __name__,
    {
        "register_config_from_args": "options",
        "chosen_preset": "options",
        "build_parser": "cli",
        "main": "cli",
        "read_poses": "cli",
        "run": "cli",
        "simulation_physics": "cli",
    },
)
