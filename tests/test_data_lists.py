"""List files as real ones come: CRLF endings, names with extensions, and a val list whose
complement is the training split."""

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from sfs_jax import config as config_lib
from sfs_jax import data
from sfs_jax.data import DatasetError, verify
from sfs_jax.data.pairing import folder_pairs, pairs_from_list


def _flat(root: Path, n: int, split: str = "") -> Path:
    """``n`` pairs ``images/[split/]i.png`` ↔ ``masks/[split/]i_l.png``, mask value = i % 11."""
    for i in range(n):
        for sub, value in (("images", None), ("masks", i % 11)):
            folder = root / sub / split
            folder.mkdir(parents=True, exist_ok=True)
            array = np.full((4, 6, 3), 9, np.uint8) if value is None else \
                np.full((4, 6), value, np.uint8)
            Image.fromarray(array).save(folder / (f"{i}.png" if value is None else f"{i}_l.png"))
    return root


def test_crlf_pair_list_and_awk_output_of_one(tmp_path):
    root = _flat(tmp_path, 3)
    # awk '{print "images/" $1 ".png masks/" $1 "_l.png"}' over a CRLF names file keeps the \r
    (root / "awk.txt").write_bytes(b"".join(f"images/{i}\r.png masks/{i}\r_l.png\n".encode()
                                            for i in range(3)))
    # ... and over ids that carried their extension ('0.png'): 0.png.png and 0.png_l.png
    (root / "ids.txt").write_bytes(b"".join(
        f"images/{i}.png\r.png masks/{i}.png\r_l.png\n".encode() for i in range(3)))
    pairs, problems = pairs_from_list(root, "ids.txt")
    assert [p.mask.name for p in pairs] == ["0_l.png", "1_l.png", "2_l.png"] and problems == []
    (root / "crlf.txt").write_bytes(b"# pairs\r\n" + b"".join(
        f"images/{i}.png masks/{i}_l.png\r\n".encode() for i in range(3)) + b"bad line x\r\n")
    pairs, problems = pairs_from_list(root, "awk.txt")
    assert [p.name for p in pairs] == ["0", "1", "2"] and problems == []
    pairs, problems = pairs_from_list(root, "crlf.txt")
    assert len(pairs) == 3
    assert problems == [f"{root / 'crlf.txt'}:5: expected 'image_path mask_path', got "
                        f"'bad line x'"]  # line 5: '\r' is not counted as a line break


def test_names_with_extensions_and_doubled_extensions(tmp_path):
    root = _flat(tmp_path, 4, split="train")
    (root / "doubled.txt").write_text("images/train/0.png.png masks/train/0_l.png.png\n"
                                      "images/train/1.jpg masks/train/1_l.png\n")
    pairs, problems = pairs_from_list(root, "doubled.txt")
    assert problems == [] and [p.image.name for p in pairs] == ["0.png", "1.png"]
    (root / "train.txt").write_bytes(b"\xef\xbb\xbf0.png\r\n2\r\n3.jpg\r\n7\r\n")
    pairs, problems = folder_pairs(root, "train", list_file="{split}.txt", mask_suffix="_l")
    assert [p.name for p in pairs] == ["0", "2", "3"]
    assert [p.mask.name for p in pairs] == ["0_l.png", "2_l.png", "3_l.png"]
    assert len(problems) == 1 and "train.txt:4" in problems[0] and "'7'" in problems[0]


def _config(root: Path, **data_keys):
    config = config_lib.base_config()
    config.data.source, config.data.root, config.data.mask_suffix = "folder", str(root), "_l"
    for key, value in data_keys.items():
        config.data[key] = value
    return config


def test_val_list_takes_the_listed_images_and_train_the_rest(tmp_path):
    root = _flat(tmp_path, 10)
    (root / "valid.txt").write_bytes(b"1.png\r\n4\r\n\r\n8.png\r\n")
    config = _config(root, val_list="valid.txt")
    val, train = data.build_source(config.data, "val"), data.build_source(config.data, "train")
    val_names = sorted(val[i]["name"] for i in range(len(val)))
    train_names = sorted(train[i]["name"] for i in range(len(train)))
    assert val_names == ["1", "4", "8"]
    assert train_names == sorted(set(map(str, range(10))) - set(val_names))
    assert verify.preflight(config.data, ["train", "val"]) == {"train": 7, "val": 3}


def test_val_list_in_a_train_folder_keeps_the_test_split_apart(tmp_path):
    root = _flat(tmp_path, 6, split="train")
    _flat(root, 2, split="test")
    (root / "valid.txt").write_text("5\n")
    config = _config(root, val_list="valid.txt")
    assert len(data.build_source(config.data, "train")) == 5
    assert len(data.build_source(config.data, "test")) == 2
    flat = _flat(tmp_path / "flat", 4)
    _flat(flat, 2, split="test")  # a test/ folder inside the flat pool is not training data
    (flat / "valid.txt").write_text("0\n")
    assert len(data.build_source(_config(flat, val_list="valid.txt").data, "train")) == 3


def test_val_list_problems_name_the_line(tmp_path):
    root = _flat(tmp_path, 3)
    (root / "valid.txt").write_text("0\n17\n")
    with pytest.raises(DatasetError, match=r"valid\.txt:2: '17' names no image"):
        data.build_source(_config(root, val_list="valid.txt").data, "val")
    with pytest.raises(DatasetError, match="data.val_list and data.list_file"):
        data.build_source(_config(root, val_list="valid.txt", list_file="x.txt").data, "train")
