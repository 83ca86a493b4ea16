"""DeepFluoro's real X-rays for evaluation: every X-ray of a specimen, preprocessed as DiffPose does and paired
with other X-rays of the same specimen."""

from __future__ import annotations

import dataclasses

import torch


def deepfluoro_pairs(path, specimen, detector_size: int, seed: int, pairs_per_image: int = 1):
    """All X-rays of a DeepFluoro specimen, preprocessed as DiffPose does (crop 1436, blur, log, min-max,
    resize to ``detector_size``), paired at random with other X-rays of the same specimen.

    ``pairs_per_image = K ≥ 1`` (the paper's count, ``K = 1``: 366 pairs for DeepFluoro's 366 X-rays): every X-ray
    is the first view of ``K`` pairs with distinct random partners and is counted in those pairs only (the
    partner, registered with it, counts in its own pairs). ``K = 0``: disjoint random pairs, each X-ray in one
    pair and counted there (with an odd count the last one is paired with a random other and counted once).

    Returns:
        ``(images (P, 2, 1, h, w), T (P, 2, 4, 4), detector, names (P, 2), counted (P, 2) bool)``.
    """
    from ..data.deepfluoro import DeepFluoroFile
    from ..preprocess import DEEPFLUORO

    recipe = dataclasses.replace(DEEPFLUORO, size=detector_size)
    with DeepFluoroFile(path) as f:
        spec_name = f.specimen(specimen).name
        ids = f.specimen(specimen).projections
        imgs, poses, names, det = [], [], [], None
        for i in ids:
            p = f.projection(specimen, i)
            im, d = recipe.apply(torch.from_numpy(p.image), p.detector)
            if det is not None and (d.cx, d.cy) != (det.cx, det.cy):
                raise ValueError(
                    f"{spec_name}: projections with different principal points cannot share a batch"
                )
            det = d
            imgs.append(im)
            poses.append(p.T_world_from_cam)
            names.append(f"{spec_name}/{i:03d}")
    if len(ids) < 2:
        raise ValueError(f"{spec_name}: pairs need at least 2 projections, the file has {len(ids)}")
    n = len(ids)
    if not (isinstance(pairs_per_image, int) and 0 <= pairs_per_image <= n - 1):
        raise ValueError(f"{spec_name}: --pairs-per-image must be in 0..{n - 1} for {n} X-rays, got {pairs_per_image}")
    gen = torch.Generator().manual_seed(seed)
    pairs, counted = [], []
    if pairs_per_image == 0:
        order = torch.randperm(n, generator=gen).tolist()
        for a in range(0, n - 1, 2):
            pairs.append((order[a], order[a + 1]))
            counted.append((True, True))
        if n % 2:
            last = order[-1]
            other = order[int(torch.randint(0, n - 1, (1,), generator=gen))]
            pairs.append((last, other))
            counted.append((True, False))
    else:
        for a in range(n):
            others = [b for b in range(n) if b != a]
            pick = torch.randperm(n - 1, generator=gen)[:pairs_per_image].tolist()
            for k in pick:
                pairs.append((a, others[k]))
                counted.append((True, False))
    images = torch.stack([torch.stack([imgs[a], imgs[b]]) for a, b in pairs])[:, :, None]
    T = torch.stack([torch.stack([poses[a], poses[b]]) for a, b in pairs])
    return images, T, det, [[names[a], names[b]] for a, b in pairs], torch.tensor(counted)
