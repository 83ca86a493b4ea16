"""warp_drr: exact, differentiable digitally reconstructed radiographs on NVIDIA Warp kernels.

Public API: ``project`` (line integrals along arbitrary segments), ``Detector`` (pinhole X-ray camera),
``DRR`` (nn.Module rendering batches of poses), HU conversions, ``warp_drr.pose`` (poses from look-at points,
C-arm angles, se(3) twists and Euler angles, and back), ``warp_drr.io`` (NIfTI loading) and
``warp_drr.interop`` (DiffDRR 0.6 geometry and poses). Conventions (frames, units, pixel origin, the voxel-centre
rule): docs/conventions.md.

Importing the package leaves Warp's global settings (``wp.config``) alone: Warp's informational lines for the
renderer's own kernels are silenced only around the renderer's Warp initialisation and module loads (the
``quiet_warp`` knob of ``warp_drr.settings``, which holds the renderer's tuning knobs). ``init_warp()``
initialises Warp ahead of the first render; ``init_warp(quiet_missing_driver=True)`` also drops Warp's
missing-CUDA-driver line (for command lines run on the CPU).
"""

from . import interop, io, pose, settings
from .attenuation import MU_WATER_70KEV, beer_lambert, hu_to_diffdrr_density, hu_to_mu
from .camera import Detector
from .functional import APPROXIMATE_METHODS, METHODS, project
from .drr import DRR
from ._runtime import init_warp

__version__ = "0.1.0"

__all__ = [
    "project",
    "METHODS",
    "APPROXIMATE_METHODS",
    "Detector",
    "DRR",
    "hu_to_mu",
    "hu_to_diffdrr_density",
    "beer_lambert",
    "MU_WATER_70KEV",
    "io",
    "interop",
    "settings",
    "init_warp",
    "pose",
]
