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

The package, by concern: :mod:`.cases` (one CT's perturbed starts, coarse and fine stages, measured),
:mod:`.deepfluoro` (DeepFluoro's real X-rays, paired per specimen), :mod:`.tables` (metrics, summaries, tables) and the command line (:mod:`.cli`), which loads
only when asked for.
"""

from .._lazy import lazy_attributes
from .cases import ABLATION_METHOD, DIFFPOSE_METHOD, method_register_config, perturb_poses
from .deepfluoro import deepfluoro_pairs
from .tables import METRICS, aggregate, markdown_tables, view_metrics

__all__ = [
    "ABLATION_METHOD",
    "DIFFPOSE_METHOD",
    "METRICS",
    "aggregate",
    "build_parser",
    "deepfluoro_pairs",
    "main",
    "markdown_tables",
    "method_register_config",
    "perturb_poses",
    "view_metrics",
]

# The command line (argparse) loads on first use: the engine imports and runs without it.
__getattr__ = lazy_attributes(__name__, {name: "cli" for name in ("RESULTS_FORMAT", "build_parser", "main", "run")})
