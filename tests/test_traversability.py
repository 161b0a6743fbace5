"""Traversability policies as data, maps from class ids, per-band summaries and the rendering."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

from sfs_jax.classes import CAMVID_CLASSES, IGNORE, SFS_CLASSES
from sfs_jax.deploy import traversability as trav

EXPECTED_DEFAULT = {  # the paper's delivery-robot example (grass as caution)
    "Non-traversable": 0, "Asphalt road": 0, "Crosswalk": 2, "Sidewalk": 2, "Indoor floor": 2,
    "Braille block": 2, "Pedestrian priority road": 2, "Grass": 1, "Cement road": 2,
    "Traversable curb": 2, "Non-traversable curb": 0,
}


def test_default_policy_file_is_the_papers_example_and_matches_the_builtin():
    policy = trav.default_policy()
    assert str(trav.DEFAULT_POLICY_FILE) in policy.source
    assert policy.to_dict() == trav._BUILTIN_DEFAULT
    lut = policy.lut(SFS_CLASSES)
    assert {n: int(lut[i]) for i, n in enumerate(SFS_CLASSES.names)} == EXPECTED_DEFAULT
    assert policy.unlisted(SFS_CLASSES) == []


def test_map_follows_policy_on_a_hand_made_label_map():
    names = SFS_CLASSES.names
    ids = np.array([[0, 1, 2, 3], [4, 5, 6, 7], [8, 9, 10, IGNORE], [11, 200, 3, 7]], np.int32)
    got = trav.traversability_map(ids, SFS_CLASSES)
    expected = np.array([[EXPECTED_DEFAULT[names[i]] if i < len(names) else 255 for i in row]
                         for row in ids.tolist()], np.uint8)
    np.testing.assert_array_equal(got, expected)
    assert got.dtype == np.uint8 and got.shape == ids.shape
    # uint8 ids and a batch dimension work the same
    np.testing.assert_array_equal(trav.traversability_map(ids.astype(np.uint8)[None],
                                                          SFS_CLASSES)[0], expected)


def test_custom_policy_unlisted_classes_are_unknown_and_names_are_normalised():
    policy = {"traversable": ["indoor_floor", "BRAILLE-block"], "caution": ["  sidewalk "],
              "not_traversable": ["Asphalt Road"]}
    ids = np.arange(11)[None]
    got = trav.traversability_map(ids, SFS_CLASSES, policy)[0]
    expected = np.full(11, 255, np.uint8)
    expected[[SFS_CLASSES.index("Indoor floor"), SFS_CLASSES.index("Braille block")]] = 2
    expected[SFS_CLASSES.index("Sidewalk")] = 1
    expected[SFS_CLASSES.index("Asphalt road")] = 0
    np.testing.assert_array_equal(got, expected)
    assert "Grass" in trav.Policy.from_dict(policy).unlisted(SFS_CLASSES)


def test_unknown_class_name_is_named_with_the_file(tmp_path):
    path = tmp_path / "robot.yaml"
    path.write_text(yaml.safe_dump({"traversable": ["Sidewalk", "Moon dust"]}))
    policy = trav.load_policy(path)
    with pytest.raises(ValueError, match="Moon dust") as err:
        trav.traversability_map(np.zeros((2, 2), np.int32), SFS_CLASSES, path)
    assert "Moon dust" in str(err.value) and str(path) in str(err.value)
    with pytest.raises(ValueError, match="Moon dust"):
        policy.lut(SFS_CLASSES)


@pytest.mark.parametrize("data, match", [
    ({"traversable": ["Grass"], "caution": ["grass"]}, "both"),
    ({"drivable": ["Grass"]}, "unknown key"),
    ({"traversable": "Grass"}, "list of class names"),
    (["Grass"], "mapping"),
])
def test_bad_policies_are_refused_naming_the_file(tmp_path, data, match):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    with pytest.raises(ValueError, match=match) as err:
        trav.load_policy(path)
    assert str(path) in str(err.value)


def test_unparsable_and_missing_policy_files(tmp_path):
    path = tmp_path / "broken.yaml"
    path.write_text("traversable: [Sidewalk\n")
    with pytest.raises(ValueError, match="broken.yaml"):
        trav.load_policy(path)
    with pytest.raises(FileNotFoundError, match="nope.yaml"):
        trav.load_policy(tmp_path / "nope.yaml")


def test_table_without_the_default_classes_falls_back_to_its_flags():
    policy = trav.resolve_policy(None, CAMVID_CLASSES)
    lut = policy.lut(CAMVID_CLASSES)
    np.testing.assert_array_equal(lut[: len(CAMVID_CLASSES)],
                                  np.where(CAMVID_CLASSES.traversable, 2, 0))
    assert lut[IGNORE] == 255


def test_summary_maths_on_a_hand_made_map():
    # 4 rows × 8 columns; the lower half (rows 2, 3) is summarised in 4 bands of 2 columns.
    tmap = np.array([
        [0, 0, 0, 0, 0, 0, 0, 0],      # upper half: ignored
        [2, 2, 2, 2, 2, 2, 2, 2],
        [2, 2, 1, 0, 2, 2, 255, 0],
        [2, 0, 1, 1, 2, 2, 0, 0],
    ], np.uint8)
    s = trav.summarize(tmap, bands=4, lower_fraction=0.5)
    assert s["rows"] == [2, 4] and s["columns"] == [0, 2, 4, 6, 8]
    assert s["traversable"] == [0.75, 0.0, 1.0, 0.0]
    assert s["caution"] == [0.0, 0.75, 0.0, 0.0]
    assert s["not_traversable"] == [0.25, 0.25, 0.0, 0.75]
    assert s["unknown"] == [0.0, 0.0, 0.0, 0.25]
    assert s["overall"] == {"not_traversable": 5 / 16, "caution": 3 / 16, "traversable": 7 / 16,
                            "unknown": 1 / 16}
    assert s["best_band"] == 2
    json.dumps(s)  # plain Python numbers


def test_summary_bands_of_unequal_width_and_centre_tie_break():
    tmap = np.full((10, 7), 2, np.uint8)
    s = trav.summarize(tmap, bands=3, lower_fraction=0.3)
    assert s["rows"] == [7, 10]
    assert s["columns"] == [0, 2, 5, 7]  # round(7/3)=2, round(14/3)=5
    assert s["traversable"] == [1.0, 1.0, 1.0]
    assert s["best_band"] == 1  # all tie: straight ahead wins
    for level in ("traversable", "caution", "not_traversable", "unknown"):
        assert len(s[level]) == 3
    for b in range(3):
        assert sum(s[k][b] for k in ("traversable", "caution", "not_traversable",
                                     "unknown")) == pytest.approx(1.0)


def test_summary_rejects_bad_arguments():
    with pytest.raises(ValueError, match="bands"):
        trav.summarize(np.zeros((4, 3), np.uint8), bands=4)
    with pytest.raises(ValueError, match="lower_fraction"):
        trav.summarize(np.zeros((4, 3), np.uint8), bands=1, lower_fraction=0.0)
    with pytest.raises(ValueError, match="H×W"):
        trav.summarize(np.zeros((1, 4, 3), np.uint8))


def test_render_and_overlay_colours():
    tmap = np.array([[0, 1], [2, 255]], np.uint8)
    rgb = trav.render(tmap)
    np.testing.assert_array_equal(rgb[0, 0], trav.COLORS[0])
    np.testing.assert_array_equal(rgb[0, 1], trav.COLORS[1])
    np.testing.assert_array_equal(rgb[1, 0], trav.COLORS[2])
    np.testing.assert_array_equal(rgb[1, 1], trav.UNKNOWN_COLOR)
    frame = np.full((2, 2, 3), 100, np.uint8)
    over = trav.overlay(frame, tmap, alpha=0.5)
    np.testing.assert_array_equal(over[1, 1], frame[1, 1])  # unknown keeps the frame
    expected = np.floor((100 + trav.COLORS[2].astype(float)) / 2 + 0.5)
    np.testing.assert_array_equal(over[1, 0], expected)


def test_rendering_carries_its_key_and_the_codes_are_named():
    tmap = np.zeros((40, 300), np.uint8)
    tmap[:, 100:] = 2  # no caution pixel, no unknown one
    view = trav.render_with_key(tmap)
    assert view.shape[1] == 300 and view.shape[0] > 40
    np.testing.assert_array_equal(view[:40], trav.render(tmap))
    strip = view[40:]
    for colour in trav.COLORS:  # every level is in the key, present or not
        assert (strip == colour).all(-1).any(), colour
    assert not (strip == trav.UNKNOWN_COLOR).all(-1).any()  # unknown only when present
    tmap[0, 0] = trav.UNKNOWN
    assert (trav.render_with_key(tmap)[40:] == trav.UNKNOWN_COLOR).all(-1).any()
    key = trav.key()
    assert [key[c]["level"] for c in ("0", "1", "2", "255")] == [*trav.LEVELS, "unknown"]
    assert key["1"]["color"] == trav.COLORS[1].tolist()
