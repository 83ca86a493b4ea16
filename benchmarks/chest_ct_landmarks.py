"""Landmarks for DiffDRR's bundled chest CT, chosen from its own segmentation: the centroid of each named bone.

DiffDRR's wheel ships a chest CT (``diffdrr/data/cxr.nii.gz``, 512 x 512 x 133, 0.703 x 0.703 x 2.5 mm) with a
TotalSegmentator label map of it (``mask.nii.gz``, names in ``structures.csv``) but no landmarks. To report 3D mTRE
on a patient CT we place our own: the centroid (world mm, the mask's NIfTI RAS frame, which is the CT's) of twelve
bones spread over the field of view — five vertebrae along the spine, the sternum, both clavicles, both scapulae and
the sixth rib of each side. Every one is a point fixed in the CT, which is all a rigid-pose error needs; none is cut
by the edge of the scan (C5-C7 and the humeri are, so they are left out).

The names are the segmentation's. Note that the file's affine mirrors its anatomy left to right: it puts the liver
and the segmentation's "right" bones at positive x (RAS left), its "left" ones at negative x. The points keep
the file's frame as it is (every renderer reads the same affine), so the mirror changes no error.

The result is committed as ``benchmarks/data/diffdrr_chest_landmarks.csv``; this script re-derives it:

    pip install diffdrr==0.6.1
    python benchmarks/chest_ct_landmarks.py                       # prints the table, checks the committed file
    python benchmarks/chest_ct_landmarks.py --write benchmarks/data/diffdrr_chest_landmarks.csv
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
COMMITTED = HERE / "data" / "diffdrr_chest_landmarks.csv"

# (landmark name, structure name in DiffDRR's structures.csv)
LANDMARKS = (
    ("T1", "vertebrae_T1"),
    ("T4", "vertebrae_T4"),
    ("T8", "vertebrae_T8"),
    ("T12", "vertebrae_T12"),
    ("L2", "vertebrae_L2"),
    ("sternum", "sternum"),
    ("clavicle_left", "clavicula_left"),
    ("clavicle_right", "clavicula_right"),
    ("scapula_left", "scapula_left"),
    ("scapula_right", "scapula_right"),
    ("rib6_left", "rib_left_6"),
    ("rib6_right", "rib_right_6"),
)


def diffdrr_data_dir() -> Path:
    try:
        import diffdrr
    except ImportError:
        raise SystemExit("diffdrr is not installed: pip install diffdrr==0.6.1 (or pass --data DIR)") from None
    return Path(diffdrr.__file__).resolve().parent / "data"


def centroids(data_dir: Path) -> dict[str, np.ndarray]:
    """name -> (3,) world mm (RAS, the NIfTI affine of ``mask.nii.gz``) of each landmark's structure centroid."""
    import nibabel as nib

    mask_path, names_path = data_dir / "mask.nii.gz", data_dir / "structures.csv"
    for p in (mask_path, names_path):
        if not p.is_file():
            raise SystemExit(f"{p} not found: the landmarks are made from DiffDRR's segmentation of its chest CT")
    with names_path.open(newline="") as f:
        label_of = {row["structure"]: int(row["id"]) for row in csv.DictReader(f)}
    img = nib.load(str(mask_path))
    labels = np.asarray(img.dataobj).astype(np.int32)
    out = {}
    for name, structure in LANDMARKS:
        ijk = np.argwhere(labels == label_of[structure])
        if len(ijk) == 0:
            raise SystemExit(f"{structure} (label {label_of[structure]}) is empty in {mask_path}")
        centre = ijk.mean(axis=0)
        out[name] = (img.affine @ np.append(centre, 1.0))[:3]
    return out


def to_csv(points: dict[str, np.ndarray]) -> str:
    lines = ["# DiffDRR 0.6.1 chest CT (cxr.nii.gz): centroids of its own segmentation's bones (mask.nii.gz)",
             "# made by benchmarks/chest_ct_landmarks.py", "# coordinate system = RAS", "name,x,y,z"]
    lines += [f"{n},{p[0]:.2f},{p[1]:.2f},{p[2]:.2f}" for n, p in points.items()]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, default=None, help="DiffDRR's data folder (default: the installed wheel's)")
    p.add_argument("--write", type=Path, default=None, help="write the CSV here")
    args = p.parse_args(argv)
    text = to_csv(centroids(args.data or diffdrr_data_dir()))
    print(text, end="")
    if args.write:
        args.write.parent.mkdir(parents=True, exist_ok=True)
        args.write.write_text(text)
        print(f"wrote {args.write}")
    elif COMMITTED.is_file():
        same = COMMITTED.read_text() == text
        print(f"{COMMITTED.relative_to(HERE.parent)}: {'identical' if same else 'DIFFERS'}")
        return 0 if same else 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
