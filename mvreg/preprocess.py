"""Reading X-ray images and preprocessing real ones the way the data set expects, each step optional.

DiffPose's DeepFluoro preprocessing, which the paper follows (``deepfluoro.md``), is :data:`DEEPFLUORO`:

1. centre-crop 1536 → 1436 px (50 px of collimator edge each side) — :func:`center_crop`;
2. Gaussian blur, 5 × 5, σ = 1 px — :func:`gaussian_blur`;
3. line integral ``log(I0) − log(I)`` with ``I0`` = 65487 (the data set's maximum) — :func:`log_transform`;
4. min-max to [0, 1] — :func:`minmax`;
5. resize to the working resolution (256 px → 1.0882 mm pixels) — :func:`resize`.

Every step that changes the pixel grid has a detector twin (:func:`crop_detector`, :func:`resize_detector`), so
the geometry follows the image: :meth:`Preprocess.apply` returns both. Images are ``(H, W)`` or ``(..., H, W)``
float tensors; pixel ``(0, 0)``'s centre is the origin of pixel coordinates (docs/conventions.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

__all__ = [
    "DEEPFLUORO",
    "DEEPFLUORO_I0",
    "NONE",
    "Preprocess",
    "border_mask",
    "center_crop",
    "check_image",
    "crop_detector",
    "gaussian_blur",
    "load_image",
    "log_transform",
    "minmax",
    "resize",
    "resize_detector",
    "structure_share",
]

#: The maximum intensity of the DeepFluoro images, DiffPose's ``I0`` of the log transform.
DEEPFLUORO_I0 = 65487.0


def check_image(image: torch.Tensor, name: str = "image") -> torch.Tensor:
    """Raise ``ValueError`` for a non-2-D-image tensor, NaN / Inf values or a constant image; return it as float."""
    if not isinstance(image, torch.Tensor):
        image = torch.as_tensor(np.asarray(image))
    if image.ndim < 2 or min(image.shape[-2:]) < 2:
        raise ValueError(
            f"{name} must be an image (..., H, W) with H, W >= 2, got shape {tuple(image.shape)}"
        )
    image = image.float() if not image.is_floating_point() else image
    bad = ~torch.isfinite(image)
    if bad.any():
        raise ValueError(f"{name} contains {int(bad.sum())} NaN or infinite pixel(s)")
    flat = image.flatten(-2)
    const = flat.amax(-1) == flat.amin(-1)
    if const.any():
        if const.ndim:  # a batch: name the image by its index (e.g. group and view of the targets)
            idx = tuple(int(i) for i in const.nonzero()[0])
            name, value = f"{name} {idx} of {tuple(const.shape)}", float(flat[idx][0])
        else:
            value = float(flat[0])
        raise ValueError(f"{name} is constant ({value:g}): there is nothing to register")
    return image


def structure_share(image: torch.Tensor, cells: int = 16) -> torch.Tensor:
    """How much an image shows: the share of its variance that its mean over square cells of ``1 / cells`` of
    its smaller side keeps (``(..., H, W)`` → ``(...)`` float64 in [0, 1]; 1 for images under ``cells`` px).

    Anatomy varies over many pixels and keeps nearly all of it; noise averages out over a cell of ``k²``
    pixels (white noise keeps about ``1 / k²``). On 300 simulated X-rays of the chest CT's temporal pairs (256²,
    2·10⁴ photons, 0.7 px blur) the views that missed the patient kept 0.02 (0.09 at 64²), every view with the
    body on 10 % of the detector or more 0.89 or more, and slivers of the body's edge (1.4-7.5 % of the
    detector) 0.43-0.98 (docs/results.md)."""
    H, W = image.shape[-2:]
    k = max(1, min(H, W) // cells)
    x = image.double().reshape(-1, 1, H, W)
    total = x.var((-2, -1))
    coarse = F.avg_pool2d(x, k).var((-2, -1))
    share = torch.where(total > 0, coarse / total.clamp_min(1e-300), torch.zeros_like(total)).clamp(0, 1)
    return share.reshape(image.shape[:-2])


def center_crop(image: torch.Tensor, size) -> tuple[torch.Tensor, tuple[int, int]]:
    """Crop the central ``size`` (int or ``(h, w)``) pixels of ``(..., H, W)``; returns the crop and its
    ``(top, left)`` offset in the input."""
    h, w = (size, size) if isinstance(size, int) else (int(size[0]), int(size[1]))
    H, W = image.shape[-2:]
    if not (0 < h <= H and 0 < w <= W):
        raise ValueError(f"crop {h}x{w} does not fit the {H}x{W} image")
    top, left = (H - h) // 2, (W - w) // 2
    return image[..., top : top + h, left : left + w], (top, left)


def crop_detector(detector, top: int, left: int, height: int, width: int):
    """The detector of a crop: same spacing and sdd, principal point moved by ``(−left, −top)`` pixels."""
    import warp_drr

    if top < 0 or left < 0 or top + height > detector.height or left + width > detector.width:
        raise ValueError(
            f"crop ({top}, {left}) + {height}x{width} exceeds the {detector.height}x{detector.width} detector"
        )
    return warp_drr.Detector(
        height,
        width,
        detector.sdd,
        detector.row_spacing,
        detector.col_spacing,
        detector.cx - left,
        detector.cy - top,
    )


def resize_detector(detector, height: int, width: int):
    """The detector of a resized image covering the same area: spacing × (old / new) size, and the principal
    point mapped with the pixel-centre rule ``c' = (c + ½)·new/old − ½`` (as ``align_corners=False``)."""
    import warp_drr

    sy, sx = height / detector.height, width / detector.width
    return warp_drr.Detector(
        int(height),
        int(width),
        detector.sdd,
        detector.row_spacing / sy,
        detector.col_spacing / sx,
        (detector.cx + 0.5) * sx - 0.5,
        (detector.cy + 0.5) * sy - 0.5,
    )


def _gaussian_kernel(sigma: float, size: int | None, dtype, device) -> torch.Tensor:
    if size is None:
        size = 2 * math.ceil(3 * sigma) + 1
    if size < 1 or size % 2 == 0:
        raise ValueError(f"blur kernel size must be a positive odd integer, got {size}")
    x = torch.arange(size, dtype=dtype, device=device) - (size - 1) / 2
    k = torch.exp(-0.5 * (x / sigma) ** 2)
    return k / k.sum()


def gaussian_blur(image: torch.Tensor, sigma: float, kernel_size: int | None = None) -> torch.Tensor:
    """Separable Gaussian blur of ``(..., H, W)`` (σ in pixels; kernel ``2⌈3σ⌉ + 1`` unless given; borders
    reflected, as torchvision's ``gaussian_blur``). ``sigma <= 0`` returns the image unchanged."""
    if sigma <= 0:
        return image
    k = _gaussian_kernel(float(sigma), kernel_size, image.dtype, image.device)
    shape = image.shape
    x = image.reshape(-1, 1, *shape[-2:])
    r = k.numel() // 2
    if r >= min(shape[-2:]):
        raise ValueError(f"blur kernel ({k.numel()} px) is too large for a {shape[-2]}x{shape[-1]} image")
    x = F.conv2d(F.pad(x, (r, r, 0, 0), mode="reflect"), k.view(1, 1, 1, -1))
    x = F.conv2d(F.pad(x, (0, 0, r, r), mode="reflect"), k.view(1, 1, -1, 1))
    return x.reshape(shape)


def log_transform(image: torch.Tensor, i0: float = DEEPFLUORO_I0) -> torch.Tensor:
    """Line integral ``log(I0) − log(I)`` of raw intensities (Beer–Lambert inverted); intensities must be > 0."""
    if not i0 > 0:
        raise ValueError(f"I0 must be positive, got {i0}")
    if (image <= 0).any():
        raise ValueError(
            f"the log transform needs positive intensities, but {int((image <= 0).sum())} pixel(s) are <= 0 "
            "(is the image already log-transformed? then drop the log step)"
        )
    return math.log(i0) - torch.log(image)


def minmax(image: torch.Tensor) -> torch.Tensor:
    """Per-image min-max to [0, 1] over the last two axes."""
    flat = image.flatten(-2)
    lo = flat.amin(-1)[..., None, None]
    hi = flat.amax(-1)[..., None, None]
    return (image - lo) / (hi - lo).clamp_min(torch.finfo(image.dtype).tiny)


def resize(image: torch.Tensor, size) -> torch.Tensor:
    """Resize ``(..., H, W)`` to ``size`` (int or ``(h, w)``) by antialiased bilinear interpolation with the
    pixel-centre rule (``align_corners=False``), the same mapping as :func:`resize_detector`."""
    h, w = (size, size) if isinstance(size, int) else (int(size[0]), int(size[1]))
    shape = image.shape
    if (h, w) == tuple(shape[-2:]):
        return image
    x = image.reshape(-1, 1, *shape[-2:])
    x = F.interpolate(x, size=(h, w), mode="bilinear", align_corners=False, antialias=True)
    return x.reshape(*shape[:-2], h, w)


@dataclass
class Preprocess:
    """A preprocessing recipe for real X-rays; every step is optional (``None`` / ``False`` skips it).

    Attributes:
        crop: centre-crop to this many pixels (int: square) before anything else.
        blur_sigma: Gaussian blur σ (pixels of the cropped image); ``blur_kernel`` its odd size (``None``:
            ``2⌈3σ⌉ + 1``).
        log_i0: ``log(I0) − log(I)`` with this ``I0`` (raw intensities → line integrals).
        normalize: min-max the result to [0, 1].
        size: resize to this (int: square) working resolution, last.
    """

    crop: int | None = None
    blur_sigma: float | None = None
    blur_kernel: int | None = None
    log_i0: float | None = None
    normalize: bool = True
    size: int | None = None

    def apply(self, image: torch.Tensor, detector=None):
        """Preprocess ``(..., H, W)`` raw images and, if given, their ``warp_drr.Detector``.

        Returns:
            ``(image, detector)``: float32 images and the detector of the result (``None`` if none was given).

        Raises:
            ValueError: NaN / Inf or constant images, an image whose size disagrees with the detector, a crop
                larger than the image, non-positive intensities under the log transform.
        """
        image = check_image(torch.as_tensor(image)).float()
        if detector is not None and tuple(image.shape[-2:]) != (detector.height, detector.width):
            raise ValueError(
                f"image is {image.shape[-2]}x{image.shape[-1]} pixels but its detector is "
                f"{detector.height}x{detector.width}"
            )
        if self.crop is not None:
            image, (top, left) = center_crop(image, self.crop)
            if detector is not None:
                detector = crop_detector(detector, top, left, *image.shape[-2:])
        if self.blur_sigma:
            image = gaussian_blur(image, self.blur_sigma, self.blur_kernel)
        if self.log_i0 is not None:
            image = log_transform(image, self.log_i0)
        if self.normalize:
            image = minmax(image)
        if self.size is not None:
            image = resize(image, self.size)
            if detector is not None:
                detector = resize_detector(detector, *image.shape[-2:])
        return image, detector

    def describe(self) -> str:
        """One line naming the steps, e.g. for logs and result files."""
        steps = []
        if self.crop is not None:
            steps.append(f"centre crop {self.crop}")
        if self.blur_sigma:
            steps.append(
                f"Gaussian blur sigma {self.blur_sigma} px"
                + (f" ({self.blur_kernel}x{self.blur_kernel})" if self.blur_kernel else "")
            )
        if self.log_i0 is not None:
            steps.append(f"log({self.log_i0:g}) - log(I)")
        if self.normalize:
            steps.append("min-max [0, 1]")
        if self.size is not None:
            steps.append(f"resize {self.size}")
        return ", ".join(steps) or "none"


def border_mask(height: int, width: int, fraction: float, device=None) -> torch.Tensor:
    """``(H, W)`` bool, False on the outer ``fraction`` of each side (e.g. where collimator shutters may lie),
    True inside. ``fraction = 0`` keeps every pixel."""
    if not 0 <= fraction < 0.5:
        raise ValueError(f"the border fraction must be in [0, 0.5), got {fraction}")
    mask = torch.ones(height, width, dtype=torch.bool, device=device)
    dy, dx = math.ceil(fraction * height), math.ceil(fraction * width)
    if dy:
        mask[:dy] = mask[height - dy :] = False
    if dx:
        mask[:, :dx] = mask[:, width - dx :] = False
    return mask


#: DiffPose's DeepFluoro preprocessing (resize added by the caller: ``dataclasses.replace(DEEPFLUORO, size=256)``).
DEEPFLUORO = Preprocess(crop=1436, blur_sigma=1.0, blur_kernel=5, log_i0=DEEPFLUORO_I0, normalize=True)

#: Images already in the line-integral domain (e.g. :mod:`mvreg.simulate`'s): min-max only.
NONE = Preprocess()


def load_image(path) -> tuple[np.ndarray, dict]:
    """Read one X-ray image.

    Formats: NumPy ``.npy`` (``(H, W)`` or ``(1, H, W)``); 16-bit (or 8-bit / float) PNG and TIFF through Pillow;
    DICOM (``.dcm``) through pydicom, whose geometry tags are returned in the metadata: ``sdd`` (mm, Distance
    Source to Detector), ``row_spacing`` / ``col_spacing`` (mm, Imager Pixel Spacing, else Pixel Spacing).

    Returns:
        ``(image (H, W) float32, metadata dict)``.

    Raises:
        FileNotFoundError: no such file. ValueError: unreadable, not 2-D, NaN / Inf values. ImportError: a PNG /
        TIFF without Pillow or a DICOM without pydicom, with the package to install.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"image not found: {path}")
    suffix = path.suffix.lower()
    meta: dict = {"path": str(path)}
    if suffix == ".npy":
        try:
            arr = np.load(path, allow_pickle=False)
        except Exception as exc:
            # numpy's own message for a corrupt file suggests allow_pickle, which would be wrong advice here
            raise ValueError(
                f"{path} is not a valid NumPy array file (.npy): corrupt, truncated, or holding Python objects "
                f"({type(exc).__name__})"
            ) from exc
    elif suffix in (".png", ".tif", ".tiff"):
        try:
            from PIL import Image
        except ImportError:
            raise ImportError(f"reading {suffix} images needs Pillow (pip install pillow)") from None
        try:
            # only these decoders: by content Pillow would also open e.g. EPS, which it renders by running
            # Ghostscript on the file's PostScript
            with Image.open(path, formats=("PNG", "TIFF")) as im:
                meta["mode"] = im.mode
                if im.mode in ("RGB", "RGBA", "P", "LA"):
                    raise ValueError(f"{path} is a colour image ({im.mode}); X-rays must be single-channel")
                arr = np.array(im)
        except ValueError:
            raise
        except Exception as exc:
            raise ValueError(f"could not read image {path}: {exc}") from exc
    elif suffix in (".dcm", ".dicom"):
        try:
            import pydicom
        except ImportError:
            raise ImportError("reading DICOM needs pydicom (pip install pydicom)") from None
        try:
            ds = pydicom.dcmread(str(path))
            arr = ds.pixel_array.astype(np.float32)
        except Exception as exc:
            raise ValueError(f"could not read DICOM {path}: {exc}") from exc
        slope, intercept = (
            float(getattr(ds, "RescaleSlope", 1.0)),
            float(getattr(ds, "RescaleIntercept", 0.0)),
        )
        arr = arr * slope + intercept
        if "DistanceSourceToDetector" in ds:
            meta["sdd"] = float(ds.DistanceSourceToDetector)
        spacing = getattr(ds, "ImagerPixelSpacing", None) or getattr(ds, "PixelSpacing", None)
        if spacing is not None:
            meta["row_spacing"], meta["col_spacing"] = float(spacing[0]), float(spacing[1])
    else:
        raise ValueError(f"{path}: unsupported image format {suffix!r} (use .npy, .png, .tif/.tiff or .dcm)")
    arr = np.asarray(arr)
    if arr.ndim == 3 and arr.shape[0] == 1:
        arr = arr[0]
    if arr.ndim != 2:
        raise ValueError(f"{path}: an X-ray must be a 2-D image, got shape {arr.shape}")
    arr = arr.astype(np.float32)
    if not np.isfinite(arr).all():
        raise ValueError(f"{path} contains {int((~np.isfinite(arr)).sum())} NaN or infinite pixel(s)")
    if arr.max() == arr.min():
        raise ValueError(f"image {path} is constant ({float(arr.flat[0]):g}): there is nothing to register")
    meta["height"], meta["width"] = arr.shape
    return arr, meta
