"""The DeepFluoro data set (Grupp et al. 2020, ``ipcai_2020_full_res_data.h5``) in this project's conventions.

Layout read (documented in docs/registration.md, "DeepFluoro"): ``proj-params/{intrinsic, extrinsic, num-rows, num-cols,
pixel-row-spacing, pixel-col-spacing}``; per specimen ``vol/{pixels, spacing, origin, dir-mat}``,
``vol-landmarks/<name>``, ``vol-seg/image/pixels`` (optional) and ``projections/<NNN>/{image/pixels,
gt-landmarks/<name>, gt-poses/cam-to-pelvis-vol, rot-180-for-up}``. Names are read, never positions, so the
downsampled files (other landmark order) load the same way. A missing group or dataset raises
:class:`DeepFluoroError` naming it.

Volume
------
``vol/pixels`` is stored row-major in ITK order, so numpy sees ``(z, y, x)``; the returned ``hu`` is ``(X, Y, Z)``
(``pixels.transpose(2, 1, 0)``) and ``affine = [[D · diag(spacing), origin], [0, 1]]`` maps voxel ``(i, j, k)``
(``i`` the fastest, ITK's x) to the LPS world (mm), ITK's ``origin + D · (spacing ⊙ index)``. World = the file's
LPS frame, never re-centred.

Camera (the handedness trap)
----------------------------
DeepFluoro's camera frame ``D`` has its origin at the source, ``+x`` along columns, ``+y`` along rows and ``+z``
toward the *source* (the detector at ``z = −f``), with ``K`` holding negative focal lengths; a landmark ``L``
projects as ``K · E · G⁻¹ · L`` with ``E`` = ``proj-params/extrinsic`` and ``G`` = ``cam-to-pelvis-vol``. This
project's camera (docs/conventions.md) has ``+z`` toward the detector; mapping ``D`` onto it with the same pixel
indices would need ``z → −z`` alone, a reflection. So the loader **flips the image columns**, ``u' = W − 1 − u``,
and maps ``D`` to the flipped image's camera by ``diag(−1, 1, −1)`` (a half-turn about ``y``, proper)::

    T_world_from_cam = G · E⁻¹ · diag(−1, 1, −1, 1),     cx' = W − 1 − cx,   fx' = −fx > 0

With ``rot-180-for-up = 1`` (and ``rot180=True``, the default) the image is also turned by 180° for display
(``u → W − 1 − u``, ``v → H − 1 − v``) and the camera by a half-turn about its principal axis
(``diag(−1, −1, 1)``); together with the column flip the image is then only flipped along its rows. Every
image operation has its pixel twin (:func:`transform_pixels`), applied to ``gt-landmarks``, so
``warp_drr.DRR.project_points`` of ``vol-landmarks`` under the returned pose and detector reproduces the
returned ``gt-landmarks`` (the correctness contract, tested). ``det T_world_from_cam = +1`` is checked.

Grupp's half-voxel shift
------------------------
Grupp's own loader shifts ``cam-to-pelvis-vol`` by −0.5 mm on each axis (a half-voxel indexing correction);
DiffPose does not. **By default no shift is applied**: poses, landmarks and the volume are exactly the
file's. ``half_voxel_shift=True`` moves the *volume* by +0.5 mm along each world axis instead (its affine's
origin) — for rendering the same as Grupp's pose shift — while poses and landmarks stay the file's, so the
landmark contract above holds either way.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from .landmarks import DEEPFLUORO_LANDMARKS

__all__ = [
    "PELVIS_LABELS",
    "SPECIMENS",
    "DeepFluoroError",
    "DeepFluoroFile",
    "Geometry",
    "Projection",
    "Specimen",
    "camera_from_deepfluoro",
    "load_specimen",
    "specimen_name",
    "transform_image",
    "transform_pixels",
]

#: The six specimens (HDF5 group names) in the paper's order: specimen 1 is ``17-1882``, … 6 is ``17-1905``.
SPECIMENS = ("17-1882", "18-1109", "18-0725", "18-2799", "18-2800", "17-1905")

#: ``vol-seg`` labels of the pelvis (hemipelves, vertebrae, upper and lower sacrum): the femurs (5, 6) move
#: independently of ``cam-to-pelvis-vol``.
PELVIS_LABELS = (1, 2, 3, 4, 7)


class DeepFluoroError(ValueError):
    """A DeepFluoro file that lacks a group or dataset, or holds values of the wrong shape."""


def specimen_name(spec, available=SPECIMENS) -> str:
    """Resolve a specimen given by paper number (1–6, int or digit string) or group name to its group name."""
    text = str(spec).strip()
    if text.isdigit():
        n = int(text)
        if not 1 <= n <= len(SPECIMENS):
            raise DeepFluoroError(f"DeepFluoro specimen numbers are 1-{len(SPECIMENS)}, got {n}")
        name = SPECIMENS[n - 1]
    else:
        name = text
    if name not in available:
        raise DeepFluoroError(
            f"specimen {spec!r} is not in the file; available: "
            + ", ".join(f"{s} ({SPECIMENS.index(s) + 1})" if s in SPECIMENS else s for s in available)
        )
    return name


def _dataset(group, key: str, where: str):
    """The dataset ``group[key]`` as a numpy array, or a :class:`DeepFluoroError` naming what is missing."""
    try:
        node = group[key]
    except KeyError:
        raise DeepFluoroError(f"{where}: missing dataset '{group.name.rstrip('/')}/{key}'") from None
    import h5py

    if not isinstance(node, h5py.Dataset):
        raise DeepFluoroError(f"{where}: '{node.name}' is a group, expected a dataset")
    return node[()]


def _group(parent, key: str, where: str):
    import h5py

    try:
        node = parent[key]
    except KeyError:
        raise DeepFluoroError(f"{where}: missing group '{parent.name.rstrip('/')}/{key}'") from None
    if not isinstance(node, h5py.Group):
        raise DeepFluoroError(f"{where}: '{node.name}' is a dataset, expected a group")
    return node


def _scalar(value, name: str, where: str) -> float:
    a = np.asarray(value, dtype=np.float64).reshape(-1)
    if a.size != 1 or not np.isfinite(a[0]):
        raise DeepFluoroError(f"{where}: '{name}' must be one finite number, got shape {np.shape(value)}")
    return float(a[0])


def _matrix(value, shape, name: str, where: str) -> np.ndarray:
    a = np.asarray(value, dtype=np.float64)
    if a.size != int(np.prod(shape)):
        raise DeepFluoroError(f"{where}: '{name}' must hold {shape} values, got shape {a.shape}")
    a = a.reshape(shape)
    if not np.isfinite(a).all():
        raise DeepFluoroError(f"{where}: '{name}' contains NaN or Inf")
    return a


@dataclass(frozen=True)
class Geometry:
    """``proj-params``: the one C-arm geometry shared by every image.

    Attributes:
        K: ``(3, 3)`` intrinsics as stored (negative focal lengths, pixels).
        E: ``(4, 4)`` extrinsic, world → DeepFluoro camera frame.
        height, width: image rows and columns (1536).
        row_spacing, col_spacing: pixel pitch, mm (0.194).
    """

    K: np.ndarray
    E: np.ndarray
    height: int
    width: int
    row_spacing: float
    col_spacing: float


def camera_from_deepfluoro(geometry: Geometry, G, *, rot180: bool = False):
    """This project's camera for one DeepFluoro projection.

    Args:
        geometry: the file's :class:`Geometry`.
        G: ``(4, 4)`` ``cam-to-pelvis-vol`` (mm).
        rot180: also turn the image (and camera) by 180° (the file's ``rot-180-for-up``).

    Returns:
        ``(T_world_from_cam (4, 4) float64 tensor, warp_drr.Detector, (col_flip, row_flip))``: the pose in the
        LPS world, the detector of the transformed image, and the image flips that go with them
        (:func:`transform_image`, :func:`transform_pixels`).

    Raises:
        DeepFluoroError: focal lengths of mixed sign, skew, or a pose that is not a proper rigid transform.
    """
    import warp_drr

    from .. import se3

    K = np.asarray(geometry.K, dtype=np.float64)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if abs(K[0, 1]) > 1e-9 * abs(fx) or np.any(K[2] != [0.0, 0.0, 1.0]) or K[1, 0] != 0:
        raise DeepFluoroError(f"proj-params/intrinsic must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], got {K}")
    if fx < 0 and fy < 0:
        mirrored = True  # DeepFluoro: z toward the source, detector at z = -f
    elif fx > 0 and fy > 0:
        mirrored = False  # already a pinhole camera with z toward the detector
    else:
        raise DeepFluoroError(f"proj-params/intrinsic has focal lengths of mixed sign ({fx}, {fy})")
    W, H = geometry.width, geometry.height
    G = np.asarray(G, dtype=np.float64)
    T = G @ np.linalg.inv(geometry.E)  # T_world_from_D
    flip = np.eye(4)
    col_flip, row_flip = False, False
    if mirrored:
        flip = flip @ np.diag([-1.0, 1.0, -1.0, 1.0])
        cx = W - 1 - cx
        col_flip = True
    if rot180:
        flip = flip @ np.diag([-1.0, -1.0, 1.0, 1.0])
        cx, cy = W - 1 - cx, H - 1 - cy
        col_flip, row_flip = not col_flip, True
    T = torch.from_numpy(T @ flip)
    try:
        se3.check_transform(T, "T_world_from_cam (cam-to-pelvis-vol · extrinsic⁻¹)", atol=1e-4)
    except ValueError as exc:
        raise DeepFluoroError(
            f"{exc}; the file's extrinsic and pose do not describe a proper camera in this convention"
        ) from None
    sdd = abs(fx) * geometry.col_spacing  # f = 5257.732 px × 0.194 mm = 1020 mm
    if abs(abs(fy) * geometry.row_spacing - sdd) > 1e-3 * sdd:
        raise DeepFluoroError(
            f"focal lengths disagree with the pixel spacings: |fx|·col = {sdd} mm, |fy|·row = "
            f"{abs(fy) * geometry.row_spacing} mm"
        )
    det = warp_drr.Detector(H, W, sdd, geometry.row_spacing, geometry.col_spacing, float(cx), float(cy))
    return T, det, (col_flip, row_flip)


def transform_image(image, col_flip: bool, row_flip: bool):
    """Flip an image ``(..., H, W)`` (numpy or torch) along its columns and / or rows."""
    if isinstance(image, torch.Tensor):
        dims = [d for d, f in ((-1, col_flip), (-2, row_flip)) if f]
        return image.flip(dims) if dims else image
    out = image
    if col_flip:
        out = out[..., ::-1]
    if row_flip:
        out = out[..., ::-1, :]
    return np.ascontiguousarray(out)


def transform_pixels(uv, height: int, width: int, col_flip: bool, row_flip: bool):
    """The pixel twin of :func:`transform_image`: ``(..., 2)`` ``(u, v)`` = (column, row) coordinates."""
    uv = np.array(uv, dtype=np.float64, copy=True)
    if col_flip:
        uv[..., 0] = width - 1 - uv[..., 0]
    if row_flip:
        uv[..., 1] = height - 1 - uv[..., 1]
    return uv


@dataclass
class Projection:
    """One X-ray of a specimen, in this project's conventions.

    Attributes:
        specimen, index: group name and projection number.
        image: ``(H, W)`` float32 raw intensities (the file's), flipped as described in the module docstring.
        T_world_from_cam: ``(4, 4)`` float64 true pose (LPS mm; ``cam-to-pelvis-vol`` converted).
        detector: the ``warp_drr.Detector`` of ``image``.
        landmarks: name → ``(2,)`` float64 ``gt-landmarks`` ``(u, v)`` pixels in ``image`` (may lie outside it).
        rot180: the file's ``rot-180-for-up`` flag; ``rotated`` whether it was applied.
        flips: ``(col_flip, row_flip)`` applied to the file's image.
    """

    specimen: str
    index: int
    image: np.ndarray
    T_world_from_cam: torch.Tensor
    detector: object
    landmarks: dict[str, np.ndarray]
    rot180: bool
    rotated: bool
    flips: tuple[bool, bool]


@dataclass
class Specimen:
    """One specimen's CT and landmarks.

    Attributes:
        name, number: group name and paper number (1–6; 0 for a group not among the six).
        hu: ``(X, Y, Z)`` float32 HU tensor.
        affine: ``(4, 4)`` float64 voxel → LPS world (mm).
        landmarks: name → ``(3,)`` float64 LPS mm (``vol-landmarks``), in DeepFluoro's alphabetical order.
        projections: the projection numbers in the file.
        seg: ``(X, Y, Z)`` uint8 labels (``vol-seg``) or ``None`` when the file has none.
    """

    name: str
    number: int
    hu: torch.Tensor
    affine: torch.Tensor
    landmarks: dict[str, torch.Tensor]
    projections: list[int]
    seg: torch.Tensor | None = field(default=None, repr=False)

    def masked_hu(self, labels=PELVIS_LABELS, fill: float = -1000.0) -> torch.Tensor:
        """The CT with every voxel outside the given ``vol-seg`` labels set to ``fill`` HU (DiffPose-style
        pelvis-only rendering; not used by default)."""
        if self.seg is None:
            raise DeepFluoroError(f"specimen {self.name} has no vol-seg labels")
        keep = torch.zeros_like(self.seg, dtype=torch.bool)
        for label in labels:
            keep |= self.seg == int(label)
        return torch.where(keep, self.hu, torch.full_like(self.hu, fill))


class DeepFluoroFile:
    """An open DeepFluoro HDF5 file (read-only; use as a context manager or call :meth:`close`).

    Args:
        path: ``ipcai_2020_full_res_data.h5`` (or a file with the same layout).
    """

    def __init__(self, path):
        import h5py

        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"DeepFluoro file not found: {self.path}")
        try:
            self._f = h5py.File(self.path, "r")
        except OSError as exc:
            raise DeepFluoroError(f"could not open {self.path} as HDF5: {exc}") from exc
        self.geometry = self._read_geometry()

    def close(self) -> None:
        self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    @property
    def specimens(self) -> list[str]:
        """Specimen groups in the file: the known six in the paper's order, then any others."""
        names = [k for k in self._f if k != "proj-params"]
        return [s for s in SPECIMENS if s in names] + sorted(n for n in names if n not in SPECIMENS)

    def _read_geometry(self) -> Geometry:
        where = str(self.path)
        pp = _group(self._f, "proj-params", where)
        K = _matrix(_dataset(pp, "intrinsic", where), (3, 3), "proj-params/intrinsic", where)
        E = _matrix(_dataset(pp, "extrinsic", where), (4, 4), "proj-params/extrinsic", where)
        H = _scalar(_dataset(pp, "num-rows", where), "proj-params/num-rows", where)
        W = _scalar(_dataset(pp, "num-cols", where), "proj-params/num-cols", where)
        rs = _scalar(_dataset(pp, "pixel-row-spacing", where), "proj-params/pixel-row-spacing", where)
        cs = _scalar(_dataset(pp, "pixel-col-spacing", where), "proj-params/pixel-col-spacing", where)
        if not (H.is_integer() and W.is_integer() and H > 0 and W > 0 and rs > 0 and cs > 0):
            raise DeepFluoroError(
                f"{where}: proj-params has invalid image size {H}x{W} or spacing {rs}, {cs}"
            )
        return Geometry(K=K, E=E, height=int(H), width=int(W), row_spacing=rs, col_spacing=cs)

    def specimen(self, spec, *, half_voxel_shift: bool = False, segmentation: bool = False) -> Specimen:
        """Load a specimen's CT (HU, ``(X, Y, Z)``), affine (LPS mm), landmarks and projection list.

        Args:
            spec: paper number 1–6 or group name.
            half_voxel_shift: move the volume by +0.5 mm per world axis (Grupp's correction; module docstring).
            segmentation: also read ``vol-seg/image/pixels``.
        """
        name = specimen_name(spec, self.specimens)
        where = f"{self.path} [{name}]"
        g = self._f[name]
        vol = _group(g, "vol", where)
        pixels = np.asarray(_dataset(vol, "pixels", where))
        if pixels.ndim != 3 or min(pixels.shape) < 2:
            raise DeepFluoroError(
                f"{where}: vol/pixels must be a 3-D (z, y, x) array, got shape {pixels.shape}"
            )
        spacing = _matrix(_dataset(vol, "spacing", where), (3,), "vol/spacing", where)
        origin = _matrix(_dataset(vol, "origin", where), (3,), "vol/origin", where)
        D = _matrix(_dataset(vol, "dir-mat", where), (3, 3), "vol/dir-mat", where)
        if (spacing <= 0).any() or abs(np.linalg.det(D)) < 1e-6:
            raise DeepFluoroError(f"{where}: vol/spacing must be positive and vol/dir-mat invertible")
        hu = torch.from_numpy(np.ascontiguousarray(pixels.transpose(2, 1, 0)).astype(np.float32))
        if not torch.isfinite(hu).all():
            raise DeepFluoroError(f"{where}: vol/pixels contains NaN or Inf")
        affine = np.eye(4)
        affine[:3, :3] = D @ np.diag(spacing)
        affine[:3, 3] = origin + (0.5 if half_voxel_shift else 0.0)
        lm_group = _group(g, "vol-landmarks", where)
        marks = {}
        for key in list(lm_group):
            marks[key] = torch.from_numpy(
                _matrix(_dataset(lm_group, key, where), (3,), f"vol-landmarks/{key}", where)
            )
        if not marks:
            raise DeepFluoroError(f"{where}: vol-landmarks is empty")
        order = [n for n in DEEPFLUORO_LANDMARKS if n in marks] + sorted(
            n for n in marks if n not in DEEPFLUORO_LANDMARKS
        )
        proj = _group(g, "projections", where)
        ids = sorted(int(k) for k in proj if k.isdigit())
        seg = None
        if segmentation:
            seg_px = np.asarray(
                _dataset(_group(_group(g, "vol-seg", where), "image", where), "pixels", where)
            )
            if seg_px.shape != pixels.shape:
                raise DeepFluoroError(
                    f"{where}: vol-seg shape {seg_px.shape} differs from vol {pixels.shape}"
                )
            seg = torch.from_numpy(np.ascontiguousarray(seg_px.transpose(2, 1, 0)))
        return Specimen(
            name=name,
            number=SPECIMENS.index(name) + 1 if name in SPECIMENS else 0,
            hu=hu,
            affine=torch.from_numpy(affine),
            landmarks={n: marks[n] for n in order},
            projections=ids,
            seg=seg,
        )

    def projection(self, spec, index: int, *, rot180: bool = True) -> Projection:
        """Load one projection: image (flipped into this project's camera), true pose, detector, gt-landmarks.

        Args:
            spec: paper number 1–6 or group name.
            index: projection number (``projections/<NNN>``).
            rot180: apply the file's ``rot-180-for-up`` (the displayed orientation; DiffPose does).
        """
        name = specimen_name(spec, self.specimens)
        where = f"{self.path} [{name}]"
        proj = _group(self._f[name], "projections", where)
        key = f"{int(index):03d}"
        if key not in proj:
            raise DeepFluoroError(
                f"{where}: no projection {key}; the specimen has {len(proj)} (projections/000 ...)"
            )
        p = proj[key]
        where = f"{where} projections/{key}"
        image = np.asarray(_dataset(_group(p, "image", where), "pixels", where), dtype=np.float32)
        geo = self.geometry
        if image.shape != (geo.height, geo.width):
            raise DeepFluoroError(
                f"{where}: image is {image.shape}, but proj-params says {geo.height}x{geo.width}"
            )
        G = _matrix(
            _dataset(_group(p, "gt-poses", where), "cam-to-pelvis-vol", where),
            (4, 4),
            "gt-poses/cam-to-pelvis-vol",
            where,
        )
        flag = bool(_scalar(_dataset(p, "rot-180-for-up", where), "rot-180-for-up", where))
        T, det, flips = camera_from_deepfluoro(geo, G, rot180=rot180 and flag)
        marks = {}
        if "gt-landmarks" in p:
            lm = p["gt-landmarks"]
            for k in lm:
                uv = _matrix(lm[k][()], (2,), f"gt-landmarks/{k}", where)
                marks[k] = transform_pixels(uv, geo.height, geo.width, *flips)
        return Projection(
            specimen=name,
            index=int(index),
            image=transform_image(image, *flips),
            T_world_from_cam=T,
            detector=det,
            landmarks=marks,
            rot180=flag,
            rotated=rot180 and flag,
            flips=flips,
        )


def load_specimen(path, spec, **kwargs) -> Specimen:
    """Open ``path``, load one :class:`Specimen` (see :meth:`DeepFluoroFile.specimen`) and close the file."""
    with DeepFluoroFile(path) as f:
        return f.specimen(spec, **kwargs)
