"""The distance diagnostic: curb pixels binned by distance to the nearest braille pixel, counted
against a hand-made scene, and ``python -m sfs_jax.studies.distance`` on a tiny trained run."""

from __future__ import annotations

import json

import _tiny_net
import numpy as np
import pytest

from sfs_jax import classes
from sfs_jax import config as config_lib
from sfs_jax import data as data_lib
from sfs_jax.data.synthetic import render_scene
from sfs_jax.studies import distance
from sfs_jax.training import evaluate, train

# A table in another order than the SFS one: the ids are found by name, not assumed.
TABLE = classes.ClassTable("hand", (
    classes.ClassInfo(0, "Sidewalk", (244, 35, 232), True),
    classes.ClassInfo(1, "Non-traversable curb", (255, 0, 0), False),
    classes.ClassInfo(2, "Braille block", (255, 215, 0), True),
    classes.ClassInfo(3, "Traversable curb", (0, 255, 0), True),
))
SIDE, NT, BR, TR = 0, 1, 2, 3


def hand_scene():
    """Frame 1: braille at (10, 5) and (10, 6); curb pixels at hand-computed distances to the
    nearer of them (2, 4, 5, 11, 12.81 for traversable; 12, 16, 17 for non-traversable). Frame 2:
    no braille at all."""
    label = np.full((20, 40), SIDE, np.uint8)
    pred = np.full((20, 40), SIDE, np.uint8)
    label[10, 5] = label[10, 6] = BR
    pixels = [  # (row, col, true, predicted)  distance to braille, bin
        (10, 8, TR, TR),    # 2 px              0–4, correct
        (10, 10, TR, NT),   # 4 px (the edge)   0–4, as the other curb
        (13, 10, TR, SIDE),  # √(9+16) = 5      4–8, elsewhere
        (10, 17, TR, NT),   # 11 px             8–11.5, as the other curb
        (0, 14, TR, TR),    # √(100+64) ≈ 12.8  11.5–16, correct
        (10, 18, NT, TR),   # 12 px             11.5–16, as the other curb
        (10, 22, NT, NT),   # 16 px (the edge)  11.5–16, correct
        (10, 23, NT, TR),   # 17 px             >16, as the other curb
    ]
    for r, c, t, p in pixels:
        label[r, c], pred[r, c] = t, p
    label[5, 30], pred[5, 30] = classes.IGNORE, TR  # ignored: counts nowhere
    pred[2, 2] = NT  # a sidewalk pixel taken for a curb: not a curb pixel, counts nowhere
    label2 = np.full((8, 12), SIDE, np.uint8)
    pred2 = np.full((8, 12), SIDE, np.uint8)
    for (r, c), t, p in zip([(1, 1), (1, 2), (1, 3), (5, 5)], [NT, NT, NT, TR],
                            [NT, TR, SIDE, NT], strict=True):
        label2[r, c], pred2[r, c] = t, p
    return [(label, pred), (label2, pred2)]


# Per bin: (pixels, correct, as the other curb, elsewhere) of traversable, then non-traversable.
EXPECTED = {
    "0–4": ((2, 1, 1, 0), (0, 0, 0, 0)),
    "4–8": ((1, 0, 0, 1), (0, 0, 0, 0)),
    "8–11.5": ((1, 0, 1, 0), (0, 0, 0, 0)),
    "11.5–16": ((1, 1, 0, 0), (2, 1, 1, 0)),
    ">16": ((0, 0, 0, 0), (1, 0, 1, 0)),
    "no braille": ((1, 0, 1, 0), (3, 1, 1, 1)),
}


def test_ids_by_name():
    assert distance.class_ids(TABLE) == {"traversable": TR, "non_traversable": NT, "braille": BR}
    sfs = distance.class_ids(classes.SFS_CLASSES)
    assert [classes.SFS_CLASSES[i].name for i in sfs.values()] == [
        "Traversable curb", "Non-traversable curb", "Braille block"]
    with pytest.raises(KeyError, match="Traversable curb"):
        distance.class_ids(classes.CAMVID_CLASSES)


def test_binning_of_a_hand_made_scene():
    result = distance.count_frames(hand_scene(), TABLE)
    assert [row["bin"] for row in result["bins"]] == list(EXPECTED)
    for row in result["bins"]:
        for key, want in zip(distance.CURBS, EXPECTED[row["bin"]], strict=True):
            got = tuple(row[key][f] for f in distance.FIELDS)
            assert got == want, (row["bin"], key)
    assert result["num_frames"] == 2 and result["frames_without_braille"] == 1
    first = result["bins"][0]
    assert first["traversable"]["confusion"] == 0.5 and first["traversable"]["accuracy"] == 0.5
    assert first["non_traversable"]["confusion"] is None  # no pixels: no share
    assert result["total"]["traversable"]["pixels"] == 6
    assert result["total"]["non_traversable"]["as_other_curb"] == 3
    assert json.loads(json.dumps(result)) == result  # plain data
    text = distance.to_markdown(result, "hand")
    assert "| 0–4 | 2 | 50.0 | 50.0 | 0 | – | – |" in text
    assert "| all | 6 | 50.0 | 33.3 | 6 | 50.0 | 33.3 |" in text


def test_each_panel_of_the_figure_shows_its_tallest_bar():
    """The reverse confusion next to the radius is often several times the other panel's
    largest: neither panel's scale may cut a bar."""
    import copy

    small = copy.deepcopy(distance.count_frames(hand_scene(), TABLE))
    # the left panel's rates made ten times smaller than the right's
    for row in small["bins"]:
        if row["traversable"]["confusion"] is not None:
            row["traversable"]["confusion"] *= 0.1
    fig = distance.rates_figure([("hand", small), ("again", small)], "hand")
    try:
        tops = []
        for ax in fig.axes:
            tallest = max(p.get_height() for p in ax.patches if np.isfinite(p.get_height()))
            assert 0 < tallest <= ax.get_ylim()[1]
            tops.append(ax.get_ylim()[1])
        assert tops[0] < tops[1]  # independent scales
    finally:
        import matplotlib.pyplot as plt
        plt.close(fig)


def test_bins_split_the_benchmark_labels_at_the_labelling_radius():
    """On 128×192 scenes (radius 0.06 · 192 = 11.52 px) the ground truth itself has traversable
    curbs only up to 11.5 px from braille and non-traversable ones only beyond."""
    labels = [render_scene(0, i, (128, 192), "val")["label"] for i in range(4)]
    result = distance.count_frames([(lab, lab) for lab in labels], classes.SFS_CLASSES)
    inside = {"0–4", "4–8", "8–11.5"}
    for row in result["bins"]:
        assert row["traversable" if row["bin"] in inside else "non_traversable"]["pixels"] > 0
        assert row["non_traversable" if row["bin"] in inside else "traversable"]["pixels"] == 0
        assert row["traversable"]["as_other_curb"] == row["non_traversable"]["as_other_curb"] == 0


def test_frame_counts_checks():
    label, pred = hand_scene()[0]
    ids = distance.class_ids(TABLE)
    with pytest.raises(ValueError, match="differ in size"):
        distance.frame_counts(label, pred[:-1], ids)
    with pytest.raises(ValueError, match="increasing"):
        distance.frame_counts(label, pred, ids, edges=(4.0, 4.0))
    assert distance.bin_names((2, 5.5)) == ["0–2", "2–5.5", ">5.5", "no braille"]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """``tiny_rel`` (one strided conv) trained 4 steps on 24×32 synthetic scenes."""
    workdir = tmp_path_factory.mktemp("distance") / "run"
    train.run(_tiny_net.tiny_config(**{"data.synthetic_size": (24, 32),
                                       "data.crop": (24, 32)}), workdir)
    return workdir


@pytest.mark.slow  # about 25 s on a busy 2-core CPU, most of it the tiny run's training
def test_cli_on_a_tiny_run(tiny_run, tmp_path, capsys):
    out = tmp_path / "out"
    rc = distance.main([str(tiny_run), str(tiny_run), "--labels", "a", "b", "--out", str(out),
                        "--no-progress"])
    assert rc == 0, capsys.readouterr().err
    result = json.loads((out / "a" / "distance_val.json").read_text())
    assert (out / "a" / "distance_val.md").is_file() and (out / "b" / "distance_val.json").is_file()
    assert (out / "distance_val.md").is_file() and (out / "distance_val.png").stat().st_size > 0
    assert result["split"] == "val" and result["checkpoint"] == "best" and result["step"] > 0
    # Every val frame's curb pixels, at the frames' own size.
    cfg = _tiny_net.tiny_config(**{"data.synthetic_size": (24, 32), "data.crop": (24, 32)})
    source = data_lib.build_source(cfg.data, "val")
    labels = np.stack([source[i]["label"] for i in range(len(source))])
    ids = distance.class_ids(classes.SFS_CLASSES)
    assert result["num_frames"] == len(source) and result["frame_sizes"] == [[24, 32]]
    for key in distance.CURBS:
        total = result["total"][key]
        assert total["pixels"] == int((labels == ids[key]).sum())
        assert total["pixels"] == total["correct"] + total["as_other_curb"] + total["elsewhere"]
    # The predictions are the evaluation's: its confusion matrix holds the same curb counts.
    summary, _ = evaluate.evaluate_workdir(tiny_run, out=tmp_path / "eval.json", progress=False)
    cm = np.asarray(summary["confusion"])
    t, n = ids["traversable"], ids["non_traversable"]
    assert result["total"]["traversable"]["correct"] == cm[t, t]
    assert result["total"]["traversable"]["as_other_curb"] == cm[t, n]
    assert result["total"]["non_traversable"]["as_other_curb"] == cm[n, t]
    # --limit, and the files next to the run without --out.
    assert distance.main([str(tiny_run), "--limit", "1", "--no-progress"]) == 0
    assert json.loads((tiny_run / "distance_val.json").read_text())["num_frames"] == 1


def test_cli_refuses_run_dirs_without_checkpoints(tmp_path, capsys):
    bare = tmp_path / "archived"  # an archived run: config and results, no checkpoints
    bare.mkdir()
    (bare / "config.json").write_text(config_lib.to_json(_tiny_net.tiny_config()))
    assert distance.main([str(bare), str(tmp_path / "none")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "no checkpoints" in err[0] and "no config.json" in err[1]
    with pytest.raises(SystemExit):
        distance.main([str(bare), "--edges", "8", "4"])
    assert "increasing" in capsys.readouterr().err


def test_saved_results_are_redrawn_without_checkpoints(tmp_path, capsys):
    """Archived runs keep no checkpoints: their saved results redraw the comparison as the
    prediction would have written it, and a result of another split is refused by name."""
    result = distance.count_frames(hand_scene(), TABLE)
    result.update(split="val", checkpoint="best", step=7, workdir="gone")
    for label in ("a", "b"):
        distance.write_run(result, tmp_path / label, label)
    saved = [str(tmp_path / label / "distance_val.json") for label in ("a", "b")]
    out = tmp_path / "out"
    assert distance.main([*saved, "--out", str(out), "--no-progress"]) == 0, \
        capsys.readouterr().err
    reread = json.loads(json.dumps(result))
    assert (out / "distance_val.md").read_text() == distance.side_by_side(
        [("a", reread), ("b", reread)])
    assert (out / "distance_val.png").stat().st_size > 0
    assert not (out / "a").exists()  # nothing predicted, nothing rewritten
    # Without --out the comparison lands in the results' common folder.
    assert distance.main(saved) == 0
    assert (tmp_path / "distance_val.md").is_file()
    capsys.readouterr()
    assert distance.main([*saved, "--split", "test"]) == 2
    err = capsys.readouterr().err
    assert saved[0] in err and "--split val" in err
    (tmp_path / "bad.json").write_text("{}")
    assert distance.main([saved[0], str(tmp_path / "bad.json")]) == 2
    assert "bad.json: not a distance result" in capsys.readouterr().err
