"""Figures: written whole or not at all, and never left open."""

from __future__ import annotations

import matplotlib.pyplot as plt
import pytest

from sfs_jax import viz


def _figure():
    fig, ax = plt.subplots(figsize=(2, 2))
    ax.plot([0, 1], [1, 0])
    return fig


def test_save_figure_writes_the_picture_and_closes_it(tmp_path):
    fig = _figure()
    out = viz.save_figure(fig, tmp_path / "sub" / "curve.png", dpi=50)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not plt.fignum_exists(fig.number)
    assert [p.name for p in out.parent.iterdir()] == ["curve.png"]


def test_a_failed_write_keeps_the_previous_picture(tmp_path, monkeypatch):
    out = viz.save_figure(_figure(), tmp_path / "curve.png", dpi=50)
    before = out.read_bytes()
    fig = _figure()

    def crash(path, **kwargs):
        with open(path, "wb") as f:  # half a file, then the crash
            f.write(b"\x89PNG")
        raise OSError("disk full")

    monkeypatch.setattr(fig, "savefig", crash)
    with pytest.raises(OSError, match="disk full"):
        viz.save_figure(fig, out, dpi=50)
    assert out.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["curve.png"]
    assert not plt.fignum_exists(fig.number)
