import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from sfs_jax.classes import SFS_CLASSES
from sfs_jax.data.__main__ import main


def _write(root: Path, name: str, image: np.ndarray | None, mask: np.ndarray | None,
           split: str = "train") -> None:
    for sub, arr in (("images", image), ("masks", mask)):
        if arr is None:
            continue
        path = root / sub / split / f"{name}.png"
        path.parent.mkdir(parents=True, exist_ok=True)
        if sub == "images":
            cv2.imwrite(str(path), arr)
        else:
            Image.fromarray(arr).save(path)


def _args(root, *extra):
    split = [] if "--split" in extra else ["--split", "train"]
    return ["check", "--config.data.source=folder", f"--config.data.root={root}", *split, *extra]


def test_check_good_dataset(tmp_path, capsys):
    rng = np.random.default_rng(0)
    for i in range(3):
        label = np.zeros((6, 8), np.uint8)
        label[:, 4:] = 3
        _write(tmp_path, f"ok{i}", rng.integers(0, 255, (6, 8, 3), dtype=np.uint8), label)
    assert main(_args(tmp_path)) == 0
    out = capsys.readouterr().out
    assert "items: 3 readable" in out and "8x6: 3" in out and "no problems found" in out
    share = {line.split("  ")[1].strip(): line for line in out.splitlines()
             if line.startswith("  ") and "%" in line}
    assert "50.000 %" in share["Non-traversable"] and "50.000 %" in share["Sidewalk"]


def test_check_reports_every_problem(tmp_path, capsys):
    img = np.zeros((6, 8, 3), np.uint8)
    ok = np.zeros((6, 8), np.uint8)
    _write(tmp_path, "fine", img, ok)
    _write(tmp_path, "no_mask_here", img, None)
    _write(tmp_path, "no_image_here", None, ok)
    _write(tmp_path, "wrong_size", np.zeros((7, 8, 3), np.uint8), ok)
    bad = ok.copy()
    bad[0, 0] = 77
    _write(tmp_path, "bad_value", img, bad)
    _write(tmp_path, "broken", None, ok)
    (tmp_path / "images" / "train" / "broken.png").write_bytes(b"garbage")
    assert main(_args(tmp_path)) == 1
    out = capsys.readouterr().out
    for needle in ("no_mask_here.png", "no_image_here.png", "wrong_size.png", "bad_value.png",
                   "77", "broken.png", "PROBLEMS (5)"):
        assert needle in out, needle
    assert "items: 1 readable" in out


def test_check_colour_masks_and_synthetic(tmp_path, capsys):
    colour = SFS_CLASSES.colors[np.zeros((6, 8), np.uint8)].copy()
    colour[1, 1] = (9, 9, 9)
    _write(tmp_path, "tinted", np.zeros((6, 8, 3), np.uint8), colour)
    assert main(_args(tmp_path, "--config.data.mask_format=color")) == 1
    out = capsys.readouterr().out
    assert "tinted.png" in out and "(9, 9, 9)" in out
    assert main(["check", "--config.data.source=synthetic", "--config.data.synthetic_count=4",
                 "--config.data.synthetic_size=[24,32]", "--split", "val"]) == 0
    assert "items: 1 readable" in capsys.readouterr().out  # a quarter of the 4 scenes


def test_check_missing_root_and_bad_key(tmp_path, capsys):
    assert main(_args(tmp_path / "nowhere")) == 1
    assert "nowhere" in capsys.readouterr().out
    assert main(["check", "--config.data.no_such_key=1"]) == 2
    assert "data.no_such_key" in capsys.readouterr().err


def test_preview_and_bench(tmp_path, capsys):
    out = tmp_path / "scenes.png"
    assert main(["preview", "--out", str(out), "--num", "2", "--size", "24,32"]) == 0
    picture = np.asarray(Image.open(out))
    assert picture.ndim == 3 and picture.shape[0] > 100 and picture.std() > 10
    capsys.readouterr()
    for source in ("synthetic_stream", "synthetic"):  # unbounded (the default run's) and fixed
        assert main(["bench", "--workers", "0", "--steps", "1", "--warmup", "1",
                     f"--config.data.source={source}", "--config.data.synthetic_size=[24,32]",
                     "--config.data.crop=[16,16]", "--config.data.batch_size=2"]) == 0
        rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
        assert [r["loader"] for r in rows] == ["plain", "grain"]
        assert all(r["images_per_s"] > 0 for r in rows) and rows[1]["crop"] == [16, 16]


def test_check_help_lists_the_config_flags_in_effect(capsys):
    with pytest.raises(SystemExit) as done:
        main(["check", "--help", "--config.data.root=/data/mine"])
    out = capsys.readouterr().out
    assert done.value.code == 0
    assert "--config.data.root='/data/mine'" in out and "folder datasets and CamVid" in out
    for key in ("data.mask_suffix", "data.list_file", "data.val_list", "data.classes",
                "eval.split", "--config FILE"):
        assert key in out, key
