"""Figure helpers: the array parts always; the matplotlib figures only where matplotlib is installed."""

import numpy as np
import pytest
import torch

from mvreg import viz


def test_edge_map_and_overlay():
    img = torch.zeros(64, 64)
    img[24:40, 24:40] = 1.0  # a square: its outline is ~4 % of the pixels, under the 10 % kept
    edges = viz.edge_map(img)
    assert edges.dtype == bool and edges.any()
    rows, cols = np.nonzero(edges)
    assert rows.min() >= 22 and rows.max() <= 41 and cols.min() >= 22 and cols.max() <= 41  # on the outline
    assert not edges[32, 32] and not edges[0, 0]
    assert not viz.edge_map(torch.ones(8, 8)).any()
    shifted = torch.roll(img, 6, dims=1)
    rgb = viz.edge_overlay(img, shifted, img)
    assert rgb.shape == (64, 64, 3) and rgb.min() >= 0 and rgb.max() <= 1
    shown = rgb[edges | viz.edge_map(shifted)].reshape(-1, 3)
    for colour in (viz.CYAN, viz.ORANGE, viz.AQUAMARINE):  # true only, estimated only, both
        assert np.isclose(shown, colour, atol=1e-6).all(1).any(), colour
    assert not np.allclose(rgb[32, 10], viz.ORANGE)  # away from the edges: grey


def test_figures_need_matplotlib(tmp_path):
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        with pytest.raises(ImportError, match="matplotlib"):
            viz.require_matplotlib()
        return
    assert viz.require_matplotlib() is not None
