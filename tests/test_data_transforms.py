import numpy as np
import pytest

from sfs_jax.classes import IGNORE
from sfs_jax.config import apply_overrides, base_config
from sfs_jax.data import transforms as T

LEVELS = np.array([32, 96, 160, 224], np.uint8)


def _quantised(image):
    return (image[..., 0] // 64) * 4 + image[..., 1] // 64


def _blocky(h=40, w=56, block=8, seed=0):
    """Constant colour blocks whose label is the image quantised: 16 labels from R and G."""
    rng = np.random.default_rng(seed)
    small = LEVELS[rng.integers(0, 4, (h // block + 1, w // block + 1, 3))]
    image = np.ascontiguousarray(np.repeat(np.repeat(small, block, 0), block, 1)[:h, :w])
    return {"image": image, "label": _quantised(image).astype(np.uint8), "name": "blocky"}


@pytest.mark.parametrize("seed", range(6))
def test_augment_keeps_image_and_label_aligned(seed):
    cfg = T.AugmentConfig(crop=(48, 64), scale_range=(0.5, 2.0), flip=0.5)
    ex = _blocky()
    out = T.augment(ex, np.random.default_rng(seed), cfg)
    img, lab = out["image"], out["label"]
    assert img.shape == (48, 64, 3) and img.dtype == np.uint8
    assert lab.shape == (48, 64) and lab.dtype == np.uint8
    assert set(np.unique(lab).tolist()) <= set(range(16)) | {IGNORE}  # nearest: no new values
    np.testing.assert_array_equal(img.sum(-1) == 0, lab == IGNORE)  # padding in both, aligned
    valid = lab != IGNORE
    # pixels the bilinear resize did not blend carry exactly the label's colour
    clean = valid & np.isin(img[..., 0], LEVELS) & np.isin(img[..., 1], LEVELS)
    assert clean.sum() > 0.5 * valid.sum()
    assert (_quantised(img) == lab)[clean].mean() > 0.98
    assert (_quantised(img) == lab)[valid].mean() > 0.85
    # 16 random labels per block: a label shifted by whole blocks would match ~1/16 of them
    shifted = np.roll(lab, 16, axis=1)
    assert (_quantised(img) == shifted)[clean & (shifted != IGNORE)].mean() < 0.5


def test_same_rng_same_output_and_crops_vary():
    cfg = T.AugmentConfig(crop=(24, 24), scale_range=(0.8, 1.5), flip=0.5, color_jitter=0.3)
    ex = _blocky()
    a = T.augment(ex, np.random.default_rng(7), cfg)
    b = T.augment(ex, np.random.default_rng(7), cfg)
    np.testing.assert_array_equal(a["image"], b["image"])
    np.testing.assert_array_equal(a["label"], b["label"])
    outs = {T.augment(ex, np.random.default_rng(s), cfg)["label"].tobytes() for s in range(8)}
    assert len(outs) > 4


def test_pad_with_zero_and_ignore():
    ex = _blocky(10, 12, block=3)
    out = T.random_crop(ex, np.random.default_rng(0), (16, 20))
    np.testing.assert_array_equal(out["image"][:10, :12], ex["image"])
    np.testing.assert_array_equal(out["label"][:10, :12], ex["label"])
    assert (out["label"][10:] == IGNORE).all() and (out["label"][:, 12:] == IGNORE).all()
    assert (out["image"][10:] == 0).all() and (out["image"][:, 12:] == 0).all()


def test_flip_and_fixed_scale():
    ex = _blocky(8, 12, block=3)
    out = T.random_flip(ex, np.random.default_rng(0), p=1.0)
    np.testing.assert_array_equal(out["image"], ex["image"][:, ::-1])
    np.testing.assert_array_equal(out["label"], ex["label"][:, ::-1])
    assert T.random_flip(ex, np.random.default_rng(0), p=0.0)["image"] is ex["image"]
    big = T.random_scale(ex, np.random.default_rng(0), (2.0, 2.0))
    assert big["label"].shape == (16, 24)
    # nearest neighbour, pixel-centre aligned: every label pixel repeats 2x2
    np.testing.assert_array_equal(big["label"][::2, ::2], ex["label"])
    np.testing.assert_array_equal(big["label"][1::2, 1::2], ex["label"])


def test_colour_jitter_changes_image_only():
    ex = _blocky()
    out = T.color_jitter(ex, np.random.default_rng(1), 0.4)
    assert out["image"].dtype == np.uint8 and out["image"].shape == ex["image"].shape
    assert not np.array_equal(out["image"], ex["image"])
    assert out["label"] is ex["label"]
    np.testing.assert_array_equal(T.color_jitter(ex, np.random.default_rng(1), 0)["image"],
                                  ex["image"])


def test_colour_jitter_brightness_matches_numpy():
    ex = {"image": np.full((4, 4, 3), 100, np.uint8), "label": np.zeros((4, 4), np.uint8)}
    rng = np.random.default_rng(3)
    b, c, s = np.random.default_rng(3).uniform(0.5, 1.5, 3)
    out = T.color_jitter(ex, rng, 0.5)
    # a grey image: contrast around its own mean and saturation leave it alone -> 100 * b
    np.testing.assert_allclose(out["image"].astype(float), np.round(100 * b), atol=1)


def test_eval_resize_and_identity():
    ex = _blocky(40, 56)
    out = T.eval_transform(ex, (20, 28))
    assert out["image"].shape == (20, 28, 3) and out["label"].shape == (20, 28)
    assert set(np.unique(out["label"])) <= set(np.unique(ex["label"]))
    same = T.eval_transform(ex, None)
    assert same["image"] is ex["image"] and same["name"] == "blocky"


def test_augment_config_from_data_config():
    data_config = apply_overrides(base_config(), {"data.crop": (96, 128),
                                                  "data.scale_range": (0.5, 2.0),
                                                  "data.flip": 0.5}).data
    cfg = T.AugmentConfig.from_data_config(data_config)
    assert cfg.crop == (96, 128) and cfg.scale_range == (0.5, 2.0) and cfg.flip == 0.5
    bad = apply_overrides(base_config(), {"data.crop": (0, 10)}).data
    with pytest.raises(ValueError, match="data.crop"):
        T.AugmentConfig.from_data_config(bad)
    bad = apply_overrides(base_config(), {"data.scale_range": (2.0, 1.0)}).data
    with pytest.raises(ValueError, match="data.scale_range"):
        T.AugmentConfig.from_data_config(bad)
    resized = apply_overrides(base_config(), {"data.train_resize": (30, 40)}).data
    cfg = T.AugmentConfig.from_data_config(resized)
    out = T.augment(_blocky(), np.random.default_rng(0),
                    T.AugmentConfig((30, 40), (1.0, 1.0), 0.0, 0.0, cfg.resize))
    assert out["label"].shape == (30, 40) and (out["label"] != IGNORE).all()
