"""Legends show the ignore swatch only when ignored pixels are drawn, in a colour no class has."""

import numpy as np
from matplotlib import pyplot as plt

from sfs_jax import viz
from sfs_jax.classes import CAMVID_CLASSES, SFS_CLASSES


def _labels(fig) -> list[str]:
    return [t.get_text() for legend in fig.legends for t in legend.get_texts()]


def test_ignore_colour_differs_from_every_class_colour():
    sfs = viz.ignore_color(SFS_CLASSES.colors)
    assert sfs != (0, 0, 0)  # class 0 (Non-traversable) is black
    gaps = np.linalg.norm(SFS_CLASSES.colors.astype(float) - np.array(sfs), axis=1)
    assert gaps.min() >= 60
    assert viz.ignore_color(CAMVID_CLASSES.colors, CAMVID_CLASSES.ignore_color) == (0, 0, 0)
    label = np.array([[0, 255]], np.uint8)
    rgb = viz.colorize(label, SFS_CLASSES.colors)
    assert tuple(rgb[0, 0]) == (0, 0, 0) and tuple(rgb[0, 1]) == sfs


def test_ignore_swatch_only_when_ignored_pixels_are_drawn(tmp_path, monkeypatch):
    image = np.zeros((4, 6, 3), np.uint8)
    clean = np.zeros((4, 6), np.uint8)
    fig = plt.figure()
    viz.class_legend(fig, SFS_CLASSES.names, SFS_CLASSES.colors)
    assert "ignore (255)" not in _labels(fig)
    viz.class_legend(fig, SFS_CLASSES.names, SFS_CLASSES.colors, ignore_present=True)
    assert "ignore (255)" in _labels(fig)
    plt.close(fig)
    holed = clean.copy()
    holed[0, 0] = 255
    seen = []
    real = viz.class_legend
    monkeypatch.setattr(viz, "class_legend",
                        lambda *a, **k: seen.append(k.get("ignore_present")) or real(*a, **k))
    for label in (clean, holed):
        viz.plot_prediction_grid([image], [label], [clean], SFS_CLASSES.colors,
                                 tmp_path / "grid.png", class_names=SFS_CLASSES.names)
    assert seen == [False, True]


def test_legend_strip_lists_every_level_or_the_present_ones():
    names, colors = ["a", "b", "c"], np.array([(200, 0, 0), (0, 200, 0), (0, 0, 200)], np.uint8)
    ids = np.zeros((10, 300), np.uint8)
    present = viz.legend_strip(ids, names, colors, 300)
    every = viz.legend_strip(ids, names, colors, 300, every=True)
    assert (present == colors[0]).all(-1).any() and not (present == colors[2]).all(-1).any()
    assert all((every == c).all(-1).any() for c in colors)
    ids[0, 0] = 255
    marked = viz.legend_strip(ids, names, colors, 300, ignore_name="unknown",
                              ignore_rgb=(64, 64, 64))
    assert (marked == (64, 64, 64)).all(-1).any()
