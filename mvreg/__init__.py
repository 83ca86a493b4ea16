"""mvreg: multi-view 2D/3D rigid X-ray/CT registration (pose regression and refinement) on top of warp_drr.

Sub-modules are imported on demand so that ``import mvreg`` stays cheap and never pulls in warp. The layout
follows the floors of docs/design.md:

- the method's pieces: :mod:`mvreg.se3`, :mod:`mvreg.sampling`, :mod:`mvreg.fixed_views`, :mod:`mvreg.losses`,
  :mod:`mvreg.metrics`, :mod:`mvreg.model`, :mod:`mvreg.carm`
- data and images: :mod:`mvreg.data` (phantom, CTs, landmarks, DeepFluoro), :mod:`mvreg.preprocess`,
  :mod:`mvreg.degrade` (simulated X-ray degradations)
- :mod:`mvreg.scene` (one CT and its renderer), :mod:`mvreg.training_config`, :mod:`mvreg.files` (atomic writes,
  checkpoints, detector / pose files)
- one package per command, engine apart from its command line: :mod:`mvreg.train`, :mod:`mvreg.register`,
  :mod:`mvreg.simulate`, :mod:`mvreg.evaluate` (``python -m mvreg.<command>``)
- :mod:`mvreg.report` (``python -m mvreg.report``) and :mod:`mvreg.viz` (optional figures)
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
