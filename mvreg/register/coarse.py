"""The coarse (regressor) stage: the checks that a checkpoint fits the CT and the images, and its predicted
twists."""

from __future__ import annotations

from typing import Any

import torch

from ..preprocess import resize


def check_geometry(trained, detector, *, what: str = "the images", tol_mm: float = 0.05) -> None:
    """Raise ``ValueError`` unless ``detector`` covers the same field as the ``trained`` one (any resolution):
    the same source-to-detector distance, detector extent and principal point, in mm."""

    def field_mm(det):
        return (
            det.sdd,
            det.height * det.row_spacing,
            det.width * det.col_spacing,
            (det.cx + 0.5) * det.col_spacing - det.width * det.col_spacing / 2,
            (det.cy + 0.5) * det.row_spacing - det.height * det.row_spacing / 2,
        )

    a, b = field_mm(trained), field_mm(detector)
    labels = (
        "sdd",
        "detector height",
        "detector width",
        "principal point x offset",
        "principal point y offset",
    )
    bad = [
        f"{n}: trained {x:.3f} mm, {what} {y:.3f} mm" for n, x, y in zip(labels, a, b) if abs(x - y) > tol_mm
    ]
    if bad:
        raise ValueError(
            f"the checkpoint was trained on another geometry than {what}: "
            + "; ".join(bad)
            + " (crop / resize the images to the trained field, or train on this geometry)"
        )


def check_ct(reference: dict[str, Any], scene, path: str = "checkpoint") -> None:
    """Raise ``ValueError`` if the scene's CT is not the one the checkpoint was trained on (shape and affine)."""
    shape = reference.get("volume_shape")
    if shape is not None and list(shape) != list(scene.hu.shape):
        raise ValueError(
            f"{path} was trained on a CT of shape {tuple(shape)} ({reference.get('source')}), but the CT given is "
            f"{tuple(scene.hu.shape)} ({scene.source}): a pose regressor is patient-specific"
        )
    affine = reference.get("affine")
    if affine is not None and not torch.allclose(
        torch.as_tensor(affine).double(), scene.affine.cpu(), atol=1e-4
    ):
        raise ValueError(
            f"{path} was trained on a CT with another affine ({reference.get('source')}) than the one given "
            f"({scene.source})"
        )


@torch.no_grad()
def predict_twists(model: torch.nn.Module, images: torch.Tensor, size: int) -> torch.Tensor:
    """The regressor's twists ``ε̂ (M, 6)`` (float64) for images ``(M, 1, H, W)``, resized to ``size``² first."""
    x = resize(images.float(), (size, size)) if tuple(images.shape[-2:]) != (size, size) else images.float()
    return model(x).double()
