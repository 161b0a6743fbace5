import json
from pathlib import Path

import cv2
import ml_collections
import numpy as np
import pytest
from PIL import Image

from sfs_jax import data
from sfs_jax.classes import CAMVID_CLASSES, IGNORE, SFS_CLASSES, ClassTable
from sfs_jax.config import base_config
from sfs_jax.data.sources import DatasetError, camvid_source, folder_source

H, W = 6, 8


def _image(rng):
    return rng.integers(0, 256, (H, W, 3), dtype=np.uint8)


def _write_image(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def _write_mask(path: Path, mask: np.ndarray, mode: str | None = None) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(mask, mode=mode).save(path)


def _stem_dataset(root: Path, split="train", n=3, seed=0, mask_fn=None):
    rng = np.random.default_rng(seed)
    items = {}
    for i in range(n):
        img = _image(rng)
        label = rng.integers(0, len(SFS_CLASSES), (H, W), dtype=np.uint8)
        label[0, 0] = IGNORE
        _write_image(root / "images" / split / f"f{i}.png", img)
        (mask_fn or _write_mask)(root / "masks" / split / f"f{i}.png", label)
        items[f"f{i}"] = (img, label)
    return items


def _cfg(root: Path, **kw) -> ml_collections.ConfigDict:
    cfg = base_config().data
    with cfg.unlocked():
        cfg.source, cfg.root = "folder", str(root)
        for k, v in kw.items():
            cfg[k] = v
    return cfg


def test_pair_by_stem_index_masks(tmp_path):
    items = _stem_dataset(tmp_path)
    src = data.build_source(_cfg(tmp_path), "train")
    assert len(src) == 3
    for i in range(3):
        ex = src[i]
        img, label = items[ex["name"]]
        assert ex["image"].dtype == np.uint8 and ex["image"].shape == (H, W, 3)
        np.testing.assert_array_equal(ex["image"], img)  # PNG is lossless, RGB order kept
        np.testing.assert_array_equal(ex["label"], label)
        assert ex["label"].dtype == np.uint8


def test_pair_by_list_file_and_palette_masks(tmp_path):
    rng = np.random.default_rng(1)
    lines = []
    expected = []
    for i in range(2):
        img, label = _image(rng), rng.integers(0, 11, (H, W), dtype=np.uint8)
        _write_image(tmp_path / "pics" / f"a{i}.jpg", img)
        pal = Image.fromarray(label, mode="P")
        pal.putpalette(SFS_CLASSES.colors.ravel().tolist())
        (tmp_path / "ann").mkdir(exist_ok=True)
        pal.save(tmp_path / "ann" / f"a{i}.png")
        lines.append(f"pics/a{i}.jpg ann/a{i}.png")
        expected.append(label)
    (tmp_path / "val.txt").write_text("\n".join(["# comment", *lines, ""]))
    src = data.build_source(_cfg(tmp_path, list_file="{split}.txt", val_split="val"), "val")
    assert len(src) == 2
    for i in range(2):
        ex = src[i]
        assert ex["name"] == f"a{i}" and ex["image"].shape == (H, W, 3)
        np.testing.assert_array_equal(ex["label"], expected[i])  # palette indices, not colours


def test_colour_masks_through_table(tmp_path):
    table = SFS_CLASSES
    rng = np.random.default_rng(2)
    ids = rng.integers(0, len(table), (H, W), dtype=np.uint8)

    def write_colour(path, label):
        _write_mask(path, table.colors[label])

    _write_image(tmp_path / "images" / "train" / "c.png", _image(rng))
    write_colour(tmp_path / "masks" / "train" / "c.png", ids)
    ex = data.build_source(_cfg(tmp_path, mask_format="color"), "train")[0]
    np.testing.assert_array_equal(ex["label"], ids)


def test_unknown_colour_names_file_and_colour(tmp_path):
    rng = np.random.default_rng(3)
    mask = SFS_CLASSES.colors[np.zeros((H, W), np.uint8)].copy()
    mask[2, 3] = (1, 2, 3)
    _write_image(tmp_path / "images" / "train" / "odd.png", _image(rng))
    _write_mask(tmp_path / "masks" / "train" / "odd.png", mask)
    src = data.build_source(_cfg(tmp_path, mask_format="color"), "train")
    with pytest.raises(DatasetError) as err:
        src[0]
    assert "odd.png" in str(err.value) and "(1, 2, 3)" in str(err.value)


def test_camvid_style_ignore_colour(tmp_path):
    rng = np.random.default_rng(4)
    mask = CAMVID_CLASSES.colors[np.full((H, W), 3, np.uint8)].copy()
    mask[0] = (0, 0, 0)  # CamVid's 'Unlabelled' colour
    _write_image(tmp_path / "images" / "train" / "x.png", _image(rng))
    _write_mask(tmp_path / "masks" / "train" / "x.png", mask)
    ex = data.build_source(_cfg(tmp_path, mask_format="color", classes="camvid"), "train")[0]
    assert (ex["label"][0] == IGNORE).all() and (ex["label"][1:] == 3).all()


def test_label_values_outside_table(tmp_path):
    rng = np.random.default_rng(5)
    label = np.zeros((H, W), np.uint8)
    label[1, 1], label[2, 2] = 11, 200
    _write_image(tmp_path / "images" / "train" / "bad_ids.png", _image(rng))
    _write_mask(tmp_path / "masks" / "train" / "bad_ids.png", label)
    src = data.build_source(_cfg(tmp_path), "train")
    with pytest.raises(DatasetError) as err:
        src[0]
    msg = str(err.value)
    assert "bad_ids.png" in msg and "11" in msg and "200" in msg


def test_id_remapping_unmapped_become_ignore(tmp_path):
    rng = np.random.default_rng(6)
    label = np.array([[7, 8, 9, 200]] * 2, np.uint8)
    img = rng.integers(0, 256, (2, 4, 3), dtype=np.uint8)
    _write_image(tmp_path / "images" / "train" / "m.png", img)
    _write_mask(tmp_path / "masks" / "train" / "m.png", label)
    cfg = _cfg(tmp_path, id_map=json.dumps({"7": 1, "8": 10, "200": 255}))
    ex = data.build_source(cfg, "train")[0]
    np.testing.assert_array_equal(ex["label"], [[1, 10, IGNORE, IGNORE]] * 2)
    # id maps may also live in a JSON file; a target outside the table is refused by key
    (tmp_path / "map.json").write_text(json.dumps({"7": 42}))
    with pytest.raises(ValueError, match="data.id_map.*map.json.*42"):
        data.build_source(_cfg(tmp_path, id_map=str(tmp_path / "map.json")), "train")


def test_unpaired_files_listed_in_one_error(tmp_path):
    _stem_dataset(tmp_path, n=2)
    _write_image(tmp_path / "images" / "train" / "lonely_image.png", np.zeros((H, W, 3), np.uint8))
    _write_mask(tmp_path / "masks" / "train" / "lonely_mask.png", np.zeros((H, W), np.uint8))
    with pytest.raises(DatasetError) as err:
        data.build_source(_cfg(tmp_path), "train")
    msg = str(err.value)
    assert "lonely_image.png" in msg and "lonely_mask.png" in msg and "2 problem(s)" in msg


def test_list_file_missing_files_and_bad_lines(tmp_path):
    _write_image(tmp_path / "ok.png", np.zeros((H, W, 3), np.uint8))
    _write_mask(tmp_path / "ok_mask.png", np.zeros((H, W), np.uint8))
    (tmp_path / "train.txt").write_text(
        "ok.png ok_mask.png\nghost.png ok_mask.png\nok.png\nok.png phantom_mask.png\n")
    with pytest.raises(DatasetError) as err:
        folder_source(tmp_path, "train", SFS_CLASSES, list_file="{split}.txt")
    msg = str(err.value)
    assert "ghost.png" in msg and "phantom_mask.png" in msg and "train.txt:3" in msg
    with pytest.raises(DatasetError, match="nolist.txt"):
        folder_source(tmp_path, "train", SFS_CLASSES, list_file="nolist.txt")
    with pytest.raises(DatasetError, match="directory not found.*images/train"):
        folder_source(tmp_path, "train", SFS_CLASSES)  # no list file: <root>/images/train


def test_unreadable_image_and_size_mismatch(tmp_path):
    _stem_dataset(tmp_path, n=1)
    (tmp_path / "images" / "train" / "corrupt.png").write_bytes(b"not a png at all")
    _write_mask(tmp_path / "masks" / "train" / "corrupt.png", np.zeros((H, W), np.uint8))
    _write_image(tmp_path / "images" / "train" / "wide.png", np.zeros((H, W + 2, 3), np.uint8))
    _write_mask(tmp_path / "masks" / "train" / "wide.png", np.zeros((H, W), np.uint8))
    _write_image(tmp_path / "images" / "train" / "badmask.png", np.zeros((H, W, 3), np.uint8))
    (tmp_path / "masks" / "train" / "badmask.png").write_bytes(b"\x89PNG truncated")
    src = data.build_source(_cfg(tmp_path), "train")
    by_name = {p.name: i for i, p in enumerate(src.pairs)}
    with pytest.raises(DatasetError, match="cannot read mask .*badmask.png"):
        src[by_name["badmask"]]
    with pytest.raises(DatasetError) as err:
        src[by_name["corrupt"]]
    assert "corrupt.png" in str(err.value) and err.value.path.endswith("corrupt.png")
    with pytest.raises(DatasetError) as err:
        src[by_name["wide"]]
    assert "wide.png" in str(err.value) and "size mismatch" in str(err.value)
    src[by_name["f0"]]  # the good item still reads


def test_colour_mask_in_index_mode_is_refused(tmp_path):
    _write_image(tmp_path / "images" / "train" / "rgbmask.png", np.zeros((H, W, 3), np.uint8))
    mask = np.zeros((H, W, 3), np.uint8)
    mask[..., 0] = 128
    _write_mask(tmp_path / "masks" / "train" / "rgbmask.png", mask)
    with pytest.raises(DatasetError, match="rgbmask.png.*mask_format"):
        data.build_source(_cfg(tmp_path), "train")[0]


def test_duplicate_colours_refused_for_colour_masks(tmp_path):
    _stem_dataset(tmp_path, n=1)
    table = ClassTable.from_dict([
        {"id": 0, "name": "a", "color": [1, 1, 1], "traversable": True},
        {"id": 1, "name": "b", "color": [1, 1, 1], "traversable": True}])
    with pytest.raises(ValueError, match="ambiguous"):
        folder_source(tmp_path, "train", table, mask_format="color")


def test_build_source_dispatch_errors(tmp_path):
    cfg = base_config().data
    with cfg.unlocked():
        cfg.source = "lmdb"
    with pytest.raises(ValueError, match="data.source"):
        data.build_source(cfg, "train")
    with pytest.raises(DatasetError, match="set data.root"):
        data.build_source(_cfg(tmp_path / "absent"), "train")


@pytest.mark.parametrize("split, count", [("train", 367), ("val", 101), ("test", 233)])
def test_camvid_lists(camvid_root, split, count):
    src = camvid_source(camvid_root, split, CAMVID_CLASSES)
    assert len(src) == count
    for i in (0, count // 2, count - 1):  # a few masks, not all
        ex = src[i]
        assert ex["image"].shape == (360, 480, 3) and ex["label"].shape == (360, 480)
        values = set(np.unique(ex["label"]).tolist())
        assert values <= set(range(11)) | {IGNORE}, values
    cfg = base_config().data
    with cfg.unlocked():
        cfg.source, cfg.root = "camvid", str(camvid_root)
    assert data.class_table(cfg) is CAMVID_CLASSES
    assert len(data.build_source(cfg, split)) == count


def test_camvid_unlabelled_becomes_ignore(camvid_root):
    src = camvid_source(camvid_root, "train", CAMVID_CLASSES)
    raw = np.asarray(Image.open(src.pairs[0].mask))
    ex = src[0]
    assert (raw == 11).any()  # the first training mask has unlabelled pixels
    np.testing.assert_array_equal(ex["label"] == IGNORE, raw == 11)
    np.testing.assert_array_equal(ex["label"][raw < 11], raw[raw < 11])
