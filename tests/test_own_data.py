"""Training on one's own folder dataset the way docs/DATA.md says: suffixed masks, a YAML class
table, ``configs/folder_cpu.py``; the errors that tell what to set; ``data check`` over every
split; class order in ``eval.json``; ``report.json`` counting every input given."""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from sfs_jax import data, evaluation, run, viz
from sfs_jax.classes import load_class_table
from sfs_jax.config import apply_overrides, base_config, load_config_file
from sfs_jax.data.__main__ import main as data_main
from sfs_jax.data.sources import DatasetError, pairs_from_stems

REPO = Path(__file__).resolve().parents[1]
CLASSES = REPO / "configs" / "classes_example.yaml"
SIZE = (32, 48)
TINY = ["--config.model.dcrm.hidden=(8,)", f"--config.data.crop={SIZE}",
        "--config.data.scale_range=(1.0,1.0)", "--config.data.batch_size=2",
        "--config.train.steps=2", "--config.train.warmup=1", "--config.train.log_every=1",
        "--config.train.eval_every=2", "--config.train.checkpoint_every=2",
        "--config.train.progress=False", "--config.eval.num_vis=2"]


def _make_dataset(root: Path, counts: dict[str, int]) -> Path:
    """The docs' example dataset (N.png / N_l.png, an RGBA PNG, a JPEG), tiny."""
    spec = importlib.util.spec_from_file_location("make_example_dataset",
                                                  REPO / "docs" / "make_example_dataset.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    module.write_dataset(root, counts, SIZE)
    shutil.copy(CLASSES, root / "classes.yaml")
    return root


def _own(root: Path) -> list[str]:
    return ["--config", str(REPO / "configs" / "folder_cpu.py"), f"--config.data.root={root}",
            f"--config.data.classes={root / 'classes.yaml'}", "--config.data.mask_suffix=_l"]


def _cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO), "JAX_PLATFORMS": "cpu"}
    return subprocess.run([sys.executable, "-m", *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=600)


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> tuple[Path, Path]:
    """``data check`` then ``train`` as the docs write them, on a fresh folder dataset."""
    tmp = tmp_path_factory.mktemp("own")
    root = _make_dataset(tmp / "ground", {"train": 5, "val": 3})
    check = _cli("sfs_jax.data", "check", *_own(root), cwd=tmp)
    assert check.returncode == 0, check.stdout + check.stderr
    assert "no problems found in splits train, val" in check.stdout
    result = _cli("sfs_jax.train", *_own(root), *TINY, "--workdir", "run", cwd=tmp)
    assert result.returncode == 0, result.stderr[-3000:]
    return root, tmp / "run"


def test_folder_dataset_trains_with_class_order_and_pictures(trained):
    root, workdir = trained
    table = load_class_table(CLASSES)
    text = (workdir / "eval.json").read_text()
    result = json.loads(text)
    assert list(result["iou"]) == table.names != sorted(table.names)  # table order, not a-z
    assert result["num_images"] == 3 and result["split"] == "val"
    for name in ("predictions.png", "class_iou.png", "training_curves.png"):
        assert (workdir / "plots" / name).stat().st_size > 1000
    assert evaluation.format_table(result).splitlines()[1].startswith("Obstacle")


def test_report_counts_every_input(trained, tmp_path, capsys):
    from sfs_jax.deploy import predict

    root, workdir = trained
    broken = tmp_path / "broken.png"
    broken.write_bytes(b"\x89PNG\r\n\x1a\n corrupt")
    good = root / "images" / "val" / "0.png"
    code = predict.main(["--workdir", str(workdir), str(good), str(tmp_path / "missing.png"),
                         str(broken), "--out", str(tmp_path / "out"), "--quiet"])
    assert code == 1
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert (report["inputs"], report["succeeded"], report["failed"]) == (3, 1, 2)
    assert {Path(f["input"]).name for f in report["failures"]} == {"missing.png", "broken.png"}
    over = np.asarray(Image.open(tmp_path / "out" / "overlays" / "0.png"))  # PNG by default
    assert over.shape[1] == SIZE[1] and over.shape[0] > SIZE[0]  # the legend strip below
    capsys.readouterr()


def test_root_with_synthetic_and_empty_root(tmp_path, monkeypatch, capsys):
    assert data_main(["check", "--config.data.root=/does/not/exist"]) == 2
    err = capsys.readouterr().err
    assert "data.source=folder" in err and len(err.strip().splitlines()) == 1
    config = apply_overrides(base_config(), {"data.root": "/x"})
    with pytest.raises(ValueError, match="data.source=folder"):
        data.build_source(config.data, "train")
    # An empty root never falls back to the current folder, even when it holds a dataset.
    _make_dataset(tmp_path, {"train": 1})
    monkeypatch.chdir(tmp_path)
    empty = apply_overrides(base_config(), {"data.source": "folder", "data.mask_suffix": "_l",
                                            "data.classes": str(CLASSES)})
    with pytest.raises(DatasetError, match=r"set data.root"):
        data.build_source(empty.data, "train")
    camvid = apply_overrides(empty, {"data.source": "camvid", "data.classes": "camvid"})
    with pytest.raises(DatasetError, match=r"set data.root"):
        data.build_source(camvid.data, "train")


def test_check_every_split_one_line_per_problem(tmp_path, capsys):
    root = _make_dataset(tmp_path / "ds", {"train": 3, "val": 2})
    args = ["check", "--config", str(REPO / "configs" / "folder_cpu.py"),
            f"--config.data.root={root}", f"--config.data.classes={root / 'classes.yaml'}"]
    # Without the suffix: one hint per split instead of a line per file.
    assert data_main(args) == 1
    out = capsys.readouterr().out
    hints = [line for line in out.splitlines() if "data.mask_suffix=_l" in line]
    assert len(hints) == 2 and "image without mask" not in out
    # With it: train and val are read, the absent test split is a note; a bad val mask is named.
    Image.fromarray(np.full(SIZE, 9, np.uint8)).save(root / "masks" / "val" / "1_l.png")
    assert data_main([*args, "--config.data.mask_suffix=_l"]) == 1
    out = capsys.readouterr().out
    assert "split 'train'" in out and "split 'val'" in out and "1_l.png: label value(s) 9" in out
    assert "split 'test': not present" in out and "1 problem(s) in splits train, val" in out
    # A final evaluation on test needs it: then its absence is a problem.
    assert data_main([*args, "--config.data.mask_suffix=_l", "--split", "test",
                      "--config.eval.split=test"]) == 1
    assert "PROBLEM: not present" in capsys.readouterr().out
    # An invalid class table is one line, no traceback.
    (root / "bad.yaml").write_text("classes:\n  - {id: 0, name: a, color: [0, 0, 0]}\n")
    assert data_main([*args, f"--config.data.classes={root / 'bad.yaml'}"]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "traversable" in err


def test_suffix_in_one_folder_and_reverse_hint(tmp_path):
    for name in ("0", "0_l", "1", "1_l"):
        Image.fromarray(np.zeros((4, 4), np.uint8)).save(tmp_path / f"{name}.png")
    pairs, problems = pairs_from_stems(tmp_path, tmp_path, "_l")
    assert [(p.image.name, p.mask.name) for p in pairs] == [("0.png", "0_l.png"),
                                                           ("1.png", "1_l.png")] and not problems
    assert "set data.mask_suffix=_l" in pairs_from_stems(tmp_path, tmp_path)[1][0]
    images, masks = tmp_path / "im", tmp_path / "ma"
    images.mkdir(), masks.mkdir()
    for d in (images, masks):
        Image.fromarray(np.zeros((4, 4), np.uint8)).save(d / "7.png")
    _, problems = pairs_from_stems(images, masks, "_l")  # the suffix set, the masks without it
    assert len(problems) == 1 and "leave data.mask_suffix empty" in problems[0]


def test_spread_legend_and_paper_warning(capsys):
    assert evaluation.spread(10, 4) == [0, 3, 6, 9] and evaluation.spread(2, 4) == [0, 1]
    table = load_class_table(CLASSES)
    ids = np.zeros((20, 300), np.uint8)
    ids[:, :100] = 3
    strip = viz.legend_strip(ids, table.names, table.colors, 300)
    assert strip.shape[1] == 300 and (strip == table.colors[3]).all(-1).any()
    config = load_config_file(REPO / "configs" / "sfs_paper.py")
    run.warn_scratch(config.model)
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "ImageNet ResNet-18" in err
    run.warn_scratch(apply_overrides(config, {"model.pretrained": "/w.pth"}).model)
    assert capsys.readouterr().err == ""
