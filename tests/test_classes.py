import json

import numpy as np
import pytest

from sfs_jax.classes import (
    CAMVID_CLASSES,
    IGNORE,
    SFS_CLASSES,
    ClassInfo,
    ClassTable,
    get_class_table,
    load_class_table,
)

SFS_ORDER = ["Non-traversable", "Asphalt road", "Crosswalk", "Sidewalk", "Indoor floor",
             "Braille block", "Pedestrian priority road", "Grass", "Cement road",
             "Traversable curb", "Non-traversable curb"]


def test_sfs_table_order_colours_traversability():
    assert IGNORE == 255
    assert SFS_CLASSES.names == SFS_ORDER
    assert len(SFS_CLASSES) == 11
    colors = SFS_CLASSES.colors
    assert colors.shape == (11, 3) and colors.dtype == np.uint8
    assert len({tuple(c) for c in colors.tolist()}) == 11  # distinct
    trav = dict(zip(SFS_CLASSES.names, SFS_CLASSES.traversable.tolist(), strict=True))
    assert SFS_CLASSES.traversable.dtype == bool
    for name in ("Sidewalk", "Crosswalk", "Braille block", "Indoor floor",
                 "Pedestrian priority road", "Cement road", "Traversable curb", "Grass"):
        assert trav[name], name
    for name in ("Asphalt road", "Non-traversable curb", "Non-traversable"):
        assert not trav[name], name
    assert [c.id for c in SFS_CLASSES.classes] == list(range(11))


def test_camvid_table_matches_readme_colours():
    assert len(CAMVID_CLASSES) == 11
    assert CAMVID_CLASSES.names[3] == "Road" and CAMVID_CLASSES.names[10] == "Bicyclist"
    assert tuple(CAMVID_CLASSES.colors[4]) == (60, 40, 222)  # Pavement
    assert tuple(CAMVID_CLASSES.colors[0]) == (128, 128, 128)  # Sky
    assert CAMVID_CLASSES.ignore_color == (0, 0, 0)


def test_dict_round_trip_and_frozen():
    again = ClassTable.from_dict(SFS_CLASSES.to_dict())
    assert again == SFS_CLASSES
    again = ClassTable.from_dict(json.loads(json.dumps(CAMVID_CLASSES.to_dict())))
    assert again == CAMVID_CLASSES
    with pytest.raises(AttributeError):
        SFS_CLASSES.classes[0].name = "x"


def _entries():
    return [{"id": 1, "name": "road", "color": [128, 64, 128], "traversable": False},
            {"id": 0, "name": "walk", "color": [0, 255, 0], "traversable": True}]


def test_load_json_and_yaml(tmp_path):
    pytest.importorskip("yaml")
    import yaml

    j = tmp_path / "mine.json"
    j.write_text(json.dumps(_entries()))
    table = load_class_table(j)
    assert table.name == "mine" and table.names == ["walk", "road"]  # sorted by id
    assert table.traversable.tolist() == [True, False]
    y = tmp_path / "other.yaml"
    y.write_text(yaml.safe_dump({"name": "two", "classes": _entries()}))
    table = get_class_table(str(y))
    assert table.name == "two" and table.colors.tolist() == [[0, 255, 0], [128, 64, 128]]


@pytest.mark.parametrize("mutate, needle", [
    (lambda e: e[0].update(id=5), "'road' has id 5"),
    (lambda e: e[1].update(color=[1, 2]), "entry 1 ('walk') color"),
    (lambda e: e[0].pop("traversable"), "lacks ['traversable']"),
    (lambda e: e[1].update(traversable="yes"), "traversable must be true/false"),
])
def test_bad_table_names_file_and_entry(tmp_path, mutate, needle):
    entries = _entries()
    mutate(entries)
    path = tmp_path / "bad_table.json"
    path.write_text(json.dumps(entries))
    with pytest.raises(ValueError) as err:
        load_class_table(path)
    assert "bad_table.json" in str(err.value) and needle in str(err.value)


def test_unparseable_file_and_unknown_spec(tmp_path):
    path = tmp_path / "broken.json"
    path.write_text("{not json")
    with pytest.raises(ValueError, match="broken.json"):
        load_class_table(path)
    with pytest.raises(ValueError, match="unknown class table 'cityscapes'"):
        get_class_table("cityscapes")
    with pytest.raises(FileNotFoundError, match="nowhere.json"):
        get_class_table(str(tmp_path / "nowhere.json"))


def test_builtin_specs_and_direct_construction():
    assert get_class_table("sfs") is SFS_CLASSES
    assert get_class_table("CamVid") is CAMVID_CLASSES
    with pytest.raises(ValueError, match="contiguous"):
        ClassTable("t", (ClassInfo(1, "a", (0, 0, 0), True),))
    assert SFS_CLASSES.index("Braille block") == 5


def test_default_policy_agrees_with_the_sfs_traversable_flags():
    """The safety figure of eval.json counts what the table flags non-traversable; the robot's
    default policy forbids exactly those classes and allows (or treats with caution) the rest."""
    from sfs_jax.deploy import traversability

    policy = traversability.default_policy()
    flags = dict(zip(SFS_CLASSES.names, SFS_CLASSES.traversable.tolist(), strict=True))
    assert sorted(policy.not_traversable) == sorted(n for n, f in flags.items() if not f)
    assert sorted(policy.traversable + policy.caution) == sorted(n for n, f in flags.items() if f)
