"""Where a class's pixels go (studies.confusion): row shares by hand, the CLI's files and errors."""

import json

import numpy as np
import pytest

from sfs_jax.studies import confusion

NAMES = ["Sidewalk", "Traversable curb", "Non-traversable curb"]
EV = {"miou": 0.5, "iou": dict.fromkeys(NAMES, 0.5),
      "confusion": [[5, 0, 0], [1, 6, 3], [0, 0, 0]]}


def test_row_shares_and_where_pixels_go_by_hand():
    names, shares = confusion.row_shares(EV)
    assert names == NAMES
    np.testing.assert_allclose(shares[1], [0.1, 0.6, 0.3])
    np.testing.assert_allclose(shares[2], [0, 0, 0])  # no true pixel: zeros, not NaN
    goes = confusion.where_pixels_go(EV, "Traversable curb", min_share=0.2)
    assert list(goes) == ["Traversable curb", "Non-traversable curb"]  # largest first, >= 20 %
    assert goes["Non-traversable curb"] == pytest.approx(0.3)
    with pytest.raises(ValueError, match="Grass"):
        confusion.where_pixels_go(EV, "Grass")
    with pytest.raises(ValueError, match="confusion"):
        confusion.row_shares({"iou": EV["iou"]})


def test_cli_writes_table_and_heatmaps(tmp_path, capsys):
    path = tmp_path / "run" / "eval.json"
    path.parent.mkdir()
    path.write_text(json.dumps(EV))
    out = tmp_path / "out"
    assert confusion.main([str(path), "--classes", "Traversable curb", "--out", str(out)]) == 0
    assert "| run | Traversable curb | Traversable curb 60.0 %, Non-traversable curb 30.0 %, " \
           "Sidewalk 10.0 % |" in capsys.readouterr().out
    assert (out / "confusion.md").is_file() and (out / "confusion_run.png").stat().st_size > 0
    assert confusion.main([str(path), "--labels", "vanilla 3200/test", "--out", str(out)]) == 0
    assert (out / "confusion_vanilla_3200_test.png").is_file()  # a file-safe name
    assert confusion.main([str(tmp_path / "missing.json")]) == 1
    assert "missing.json" in capsys.readouterr().err
