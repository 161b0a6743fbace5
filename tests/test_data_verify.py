"""The pre-flight reads every file of a split: a bad file anywhere is found before training."""

from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from sfs_jax import config as config_lib
from sfs_jax.classes import SFS_CLASSES
from sfs_jax.data import DatasetError, verify
from sfs_jax.data.sources import MaskDecoder


def _dataset(root: Path, n: int, ext: str = ".png") -> Path:
    rng = np.random.default_rng(0)
    for i in range(n):
        for sub in ("images", "masks"):
            (root / sub / "train").mkdir(parents=True, exist_ok=True)
        image = rng.integers(0, 255, (12, 16, 3), dtype=np.uint8)
        cv2.imwrite(str(root / "images" / "train" / f"{i}{ext}"), image)
        label = np.full((12, 16), i % 11, np.uint8)
        Image.fromarray(label).save(root / "masks" / "train" / f"{i}.png")
    return root


def _data(root: Path):
    config = config_lib.base_config()
    config.data.source, config.data.root = "folder", str(root)
    return config.data


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def test_preflight_finds_every_bad_file_anywhere_in_the_split(tmp_path):
    root = _dataset(tmp_path, 14)
    _truncate(root / "images/train/5.png")
    Image.fromarray(np.zeros((12, 15), np.uint8)).save(root / "masks/train/9.png")
    Image.fromarray(np.full((12, 16), 77, np.uint8)).save(root / "masks/train/10.png")
    with pytest.raises(DatasetError) as info:
        verify.preflight(_data(root), ["train"])
    text = str(info.value)
    assert "3 problem(s)" in text
    assert "5.png" in text and "9.png" in text and "15x12" in text
    assert "10.png" in text and "77" in text
    assert "python -m sfs_jax.data check --split train" in text


def test_truncated_jpeg_is_a_problem_and_a_good_split_passes(tmp_path):
    root = _dataset(tmp_path, 6, ext=".jpg")
    assert verify.preflight(_data(root), ["train"]) == {"train": 6}
    _truncate(root / "images/train/3.jpg")
    with pytest.raises(DatasetError, match=r"(?i)3\.jpg.*truncated"):
        verify.preflight(_data(root), ["train"])


def test_missing_split_is_named(tmp_path):
    root = _dataset(tmp_path, 2)
    with pytest.raises(DatasetError, match="split 'val'.*directory not found"):
        verify.preflight(_data(root), ["train", "val"])


def test_sampling_is_said_with_the_command_that_reads_all(tmp_path, capsys):
    root = _dataset(tmp_path, 10)
    Image.fromarray(np.full((12, 16), 77, np.uint8)).save(root / "masks/train/8.png")
    _truncate(root / "images/train/7.png")
    with pytest.raises(DatasetError) as info:
        verify.preflight(_data(root), ["train"], limit=3)  # masks 0, 4, 9
    err = capsys.readouterr().err
    assert "only 3 masks" in err and "python -m sfs_jax.data check --split train" in err
    assert "7.png" in str(info.value)  # every header is still read
    assert "8.png" not in str(info.value)


def test_header_size_follows_exif_rotation_like_the_loader(tmp_path):
    path = tmp_path / "rotated.jpg"
    image = Image.fromarray(np.zeros((10, 20, 3), np.uint8))
    exif = Image.Exif()
    exif[0x0112] = 6  # rotate 90°
    image.save(path, exif=exif)
    assert verify.image_size(path) == cv2.imread(str(path)).shape[:2] == (20, 10)


def test_threads_give_the_results_in_order(tmp_path):
    root = _dataset(tmp_path, 20)
    pairs, problems, _, _ = verify.split_pairs(_data(root), "train")
    decode = MaskDecoder(SFS_CLASSES)
    one = verify.inspect_pairs(pairs, decode, workers=1)
    many = verify.inspect_pairs(pairs, decode, workers=3)
    assert not problems and len(one) == 20
    assert [int(r.counts.argmax()) for r in many] == [int(r.counts.argmax()) for r in one]
    assert sorted({int(r.counts.argmax()) for r in one}) == list(range(11))


def test_synthetic_source_is_sampled(tmp_path):
    config = config_lib.base_config()
    config.data.synthetic_size, config.data.synthetic_count = (16, 24), 4
    assert verify.preflight(config.data, ["train", "val"]) == {"train": 4, "val": 1}
    config.data.source = "synthetic_stream"
    assert verify.preflight(config.data, ["train", "val"]) == {"train": None, "val": 4}


def test_the_run_layers_preflight_reads_every_file_before_training(tmp_path):
    """run.preflight (what training calls before compiling) finds a bad mask that a sample of
    a few files per split would miss."""
    from sfs_jax import run as run_lib

    root = _dataset(tmp_path, 14)
    config = config_lib.base_config()
    config.data.source, config.data.root = "folder", str(root)
    assert run_lib.preflight(config, ["train"]) == {"train": 14}
    Image.fromarray(np.full((12, 16), 77, np.uint8)).save(root / "masks/train/7.png")
    with pytest.raises(DatasetError, match=r"7\.png"):
        run_lib.preflight(config, ["train"])
