import json
import pickle

import cv2
import numpy as np
import pytest

from sfs_jax.classes import CAMVID_CLASSES, ClassTable
from sfs_jax.data import synthetic
from sfs_jax.data.synthetic import (
    BRAILLE,
    NONTRAV_CURB,
    TRAV_CURB,
    SyntheticSource,
    context_radius,
    render_scene,
)

SIZE = (96, 128)
N = 16  # scenes per statistical test


@pytest.fixture(scope="module")
def scenes():
    return [render_scene(0, i, SIZE) for i in range(N)]


def test_deterministic_in_seed_and_index():
    a, b = render_scene(3, 5, SIZE), render_scene(3, 5, SIZE)
    np.testing.assert_array_equal(a["image"], b["image"])
    np.testing.assert_array_equal(a["label"], b["label"])
    for other in (render_scene(4, 5, SIZE), render_scene(3, 6, SIZE),
                  render_scene(3, 5, SIZE, split="val")):
        assert (other["image"] != a["image"]).mean() > 0.5


def test_any_size_and_valid_labels():
    for size in ((40, 56), (96, 128), (120, 90)):
        s = render_scene(0, 1, size)
        assert s["image"].shape == (*size, 3) and s["image"].dtype == np.uint8
        assert s["label"].shape == size and s["label"].dtype == np.uint8
        assert s["label"].max() <= NONTRAV_CURB
    with pytest.raises(ValueError, match="split"):
        render_scene(0, 0, SIZE, split="holdout")


def test_every_layout_renders_curbs():
    for layout in synthetic.LAYOUTS:
        s = render_scene(0, 2, SIZE, layout=layout)
        assert s["layout"] == layout
        assert np.isin(s["label"], (TRAV_CURB, NONTRAV_CURB)).any()


def test_curbs_everywhere_both_classes_mostly(scenes):
    both = 0
    for s in scenes:
        counts = np.bincount(s["label"].ravel(), minlength=11)
        assert counts[TRAV_CURB] + counts[NONTRAV_CURB] >= 0.002 * s["label"].size, s["name"]
        both += counts[TRAV_CURB] > 0 and counts[NONTRAV_CURB] > 0
    assert both >= 0.6 * len(scenes), both
    present = np.zeros(11, bool)
    for i in range(40):
        present |= np.bincount(render_scene(0, i, SIZE)["label"].ravel(), minlength=11) > 0
    assert present.all(), np.flatnonzero(~present)  # all 11 classes occur


def test_curb_classes_share_colour_statistics(scenes):
    """Per scene, traversable and non-traversable curb pixels have the same colour distribution:
    per-channel means within 10 and standard deviations within 8 grey levels (0..255)."""
    compared = 0
    for s in scenes:
        img = s["image"].reshape(-1, 3).astype(np.float64)
        lab = s["label"].ravel()
        t, n = img[lab == TRAV_CURB], img[lab == NONTRAV_CURB]
        if len(t) < 20 or len(n) < 20:
            continue
        compared += 1
        assert np.abs(t.mean(0) - n.mean(0)).max() <= 10, (s["name"], t.mean(0), n.mean(0))
        assert np.abs(t.std(0) - n.std(0)).max() <= 8, (s["name"], t.std(0), n.std(0))
        # ... while the braille blocks that tell them apart look very different
        b = img[lab == BRAILLE]
        assert np.abs(b.mean(0) - t.mean(0)).max() > 30
    assert compared >= 5


def _min_distances(points: np.ndarray, targets: np.ndarray) -> np.ndarray:
    d = points[:, None, :].astype(np.float64) - targets[None, :, :]
    return np.sqrt((d ** 2).sum(-1)).min(1)


def test_braille_near_traversable_curbs_only(scenes):
    k = context_radius(SIZE[1])
    checked = 0
    for s in scenes:
        lab = s["label"]
        braille = np.argwhere(lab == BRAILLE)
        trav = (lab == TRAV_CURB).astype(np.uint8)
        nontrav = np.argwhere(lab == NONTRAV_CURB)
        if len(braille) and len(nontrav):
            assert _min_distances(nontrav, braille).min() > k, s["name"]
        if not trav.any():
            continue
        assert len(braille), s["name"]
        n, comp = cv2.connectedComponents(trav, connectivity=8)
        for c in range(1, n):
            assert _min_distances(np.argwhere(comp == c), braille).min() <= k, s["name"]
            checked += 1
    assert checked >= 5


def test_context_rule_follows_braille():
    lab = np.zeros((20, 40), np.uint8)
    lab[10, :] = NONTRAV_CURB
    lab[13, 5:8] = BRAILLE
    out = synthetic.curb_context_rule(lab, radius=4)
    xs = np.flatnonzero(out[10] == TRAV_CURB)
    # curb pixels within 4 px of a braille pixel at rows 13, cols 5..7 (3 rows below the curb)
    assert xs.min() == 5 - 2 and xs.max() == 7 + 2
    assert (out[10][out[10] != TRAV_CURB] == NONTRAV_CURB).all()


def test_source_len_items_pickle():
    src = SyntheticSource(5, (32, 48), seed=1, split="val")
    assert len(src) == 5 and src.image_size == (32, 48)
    a = src[2]
    assert set(a) == {"image", "label", "name"} and a["name"] == "synthetic_val_00002"
    again = pickle.loads(pickle.dumps(src))
    assert again._cache == {}
    np.testing.assert_array_equal(again[2]["label"], a["label"])
    with pytest.raises(IndexError):
        src[5]
    with pytest.raises(ValueError, match="data.classes"):
        SyntheticSource(5, table=ClassTable.from_dict(CAMVID_CLASSES.to_dict()["classes"][:3]))


def test_val_and_test_counts_of_the_synthetic_sources():
    from sfs_jax import data
    from sfs_jax.config import apply_overrides, base_config

    def lengths(**kw):
        cfg = apply_overrides(base_config(), {f"data.{k}": v for k, v in kw.items()}).data
        return [len(data.build_source(cfg, s)) for s in ("train", "val", "test")]

    assert lengths(synthetic_count=1251) == [1251, 312, 312]  # the default: a quarter each
    assert lengths(synthetic_count=1251, synthetic_val_count=355,
                   synthetic_test_count=256) == [1251, 355, 256]
    stream = lengths(source="synthetic_stream", synthetic_count=256)
    assert stream[1:] == [256, 256]
    assert lengths(source="synthetic_stream", synthetic_count=256,
                   synthetic_val_count=355)[1:] == [355, 256]
    # The fixed set's test scenes with synthetic_test_count are the stream's test scenes.
    both = [apply_overrides(base_config(), {"data.source": src, "data.synthetic_count": n,
                                            "data.synthetic_size": (24, 32), **extra}).data
            for src, n, extra in (("synthetic", 1251, {"data.synthetic_test_count": 256}),
                                  ("synthetic_stream", 256, {}))]
    a, b = (data.build_source(cfg, "test")[255] for cfg in both)
    assert a["name"] == b["name"] and np.array_equal(a["label"], b["label"])
    for key, value in (("synthetic_val_count", -1), ("synthetic_test_count", True)):
        cfg = apply_overrides(base_config(), {f"data.{key}": value}).data
        with pytest.raises(ValueError, match=f"data.{key}"):
            data.build_source(cfg, key.split("_")[1])


def test_runs_recorded_before_the_count_keys_are_the_same_experiment():
    from sfs_jax import config as config_lib
    from sfs_jax import run

    old = json.loads(config_lib.to_json(config_lib.base_config()))
    for key in ("synthetic_val_count", "synthetic_test_count"):
        del old["data"][key]  # a config.json written before the keys existed
    assert run.experiment_diff(old, config_lib.from_dict(old)) == []
    moved = config_lib.apply_overrides(config_lib.from_dict(old), {"data.synthetic_val_count": 355})
    assert run.experiment_diff(old, moved) == ["data.synthetic_val_count: 0 → 355"]
