"""warp_drr: exact, differentiable digitally reconstructed radiographs on NVIDIA Warp kernels.

Public API: ``project`` (line integrals along arbitrary segments), ``Detector`` (pinhole X-ray camera),
``DRR`` (nn.Module rendering batches of poses), HU conversions, and ``warp_drr.io``.
Conventions (frames, units, pixel origin, the voxel-centre rule): docs/conventions.md.
"""

import warp as _wp

if _wp.config.log_level == _wp.LOG_INFO:  # the default: keep Warp's banner and compile lines out of CLI output
    _wp.config.log_level = _wp.LOG_WARNING

from . import io  # noqa: E402
from .attenuation import MU_WATER_70KEV, beer_lambert, hu_to_diffdrr_density, hu_to_mu  # noqa: E402
from .camera import Detector  # noqa: E402
from .functional import METHODS, project  # noqa: E402
from .module import DRR  # noqa: E402

__version__ = "0.1.0"

__all__ = [
    "project",
    "METHODS",
    "Detector",
    "DRR",
    "hu_to_mu",
    "hu_to_diffdrr_density",
    "beer_lambert",
    "MU_WATER_70KEV",
    "io",
]
