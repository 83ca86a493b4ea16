"""mvreg: multi-view 2D/3D rigid X-ray/CT registration (pose regression and refinement) on top of warp_drr.

Sub-modules are imported on demand so that ``import mvreg`` stays cheap and never pulls in warp:

- :mod:`mvreg.se3` — batched SE(3) Exp/Log, composition, inverse, geodesic distances
- :mod:`mvreg.sampling` — paired-view pose sampling around a reference (PA) pose
- :mod:`mvreg.data` — the built-in CT phantom, NIfTI CT and landmark loading
- :mod:`mvreg.model` — the ResNet18 + MLP pose regressor
- :mod:`mvreg.losses` — NCC and the local / cross-view training losses
- :mod:`mvreg.metrics` — 3D mTRE, rotation / translation errors
- :mod:`mvreg.scene` — one CT, its landmarks, the detector, the reference view and the renderer
- :mod:`mvreg.config` — dataclass configuration, TOML / YAML loading
- :mod:`mvreg.train` — ``python -m mvreg.train``
- :mod:`mvreg.report` — ``python -m mvreg.report``: validation curves of runs as Markdown
- :mod:`mvreg.fixed_views` — ``T_trans`` and the fixed PA + LAT rig (§3C)
- :mod:`mvreg.register` — ``python -m mvreg.register``: multi-view fine registration (§3B.3)
- :mod:`mvreg.evaluate` — ``python -m mvreg.evaluate``: the paper's Tables I and II on simulated or real X-rays
- :mod:`mvreg.simulate` — X-ray degradations; ``python -m mvreg.simulate`` writes simulated views
- :mod:`mvreg.preprocess` — image reading and DeepFluoro-style preprocessing, with the detector geometry
- :mod:`mvreg.data.deepfluoro` — the DeepFluoro HDF5 loader in this project's conventions
- :mod:`mvreg.viz` — optional figures (matplotlib)
"""

__version__ = "0.1.0"

__all__ = ["__version__"]
