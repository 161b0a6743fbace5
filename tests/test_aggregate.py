"""Aggregation: mean ± sample std over seeds (hand-computed), the summary files' content."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import pytest

from sfs_jax import config as config_lib
from sfs_jax.studies import aggregate as agg


def write_run(root: Path, name: str, overrides: dict, evaluation: dict | None) -> dict:
    workdir = root / name
    workdir.mkdir(parents=True)
    config = config_lib.apply_overrides(config_lib.base_config(), overrides)
    (workdir / "config.json").write_text(config_lib.to_json(config))
    if evaluation is not None:
        (workdir / "eval.json").write_text(json.dumps(evaluation))
    return {"name": name, "group": name.split("/")[0], "label": None, "seed": overrides["seed"],
            "overrides": overrides, "state": "done" if evaluation else "failed"}


def ev(miou, a, b):
    return {"miou": miou, "iou": {"Asphalt road": a, "Grass": b}, "num_images": 4,
            "split": "test"}


@pytest.fixture
def sweep_dir(tmp_path: Path) -> Path:
    """BiSeNet vanilla: 3 seeds; BiSeNet DCRM: 1 seed done + 1 failed; SwiftNet: nothing done."""
    runs = []
    van = {"model.name": "bisenet", "model.dcrm.enabled": False}
    dcrm = {"model.name": "bisenet", "model.dcrm.enabled": True}
    runs.append(write_run(tmp_path, "v/seed=0", {**van, "seed": 0},
                          {**ev(0.50, 0.2, 0.1), "train_seconds": 5400.0}))
    runs.append(write_run(tmp_path, "v/seed=1", {**van, "seed": 1}, ev(0.54, 0.4, 0.1)))
    runs.append(write_run(tmp_path, "v/seed=2", {**van, "seed": 2}, ev(0.58, None, 0.1)))
    runs.append(write_run(tmp_path, "d/seed=0", {**dcrm, "seed": 0}, ev(0.60, 0.7, 0.3)))
    failed = write_run(tmp_path, "d/seed=1", {**dcrm, "seed": 1}, None)
    failed["error"] = "Traceback ...\nRuntimeError: out of memory"
    runs.append(failed)
    runs.append({"name": "s/seed=0", "group": "s", "label": None, "seed": 0, "state": "pending",
                 "overrides": {"model.name": "swiftnet", "model.dcrm.enabled": False, "seed": 0}})
    (tmp_path / "sweep.json").write_text(json.dumps({
        "name": "demo", "group_by": ["model.name", "model.dcrm.enabled"], "seed_key": "seed",
        "display": {"model.name": [["bisenet", "BiSeNet"]],
                    "model.dcrm.enabled": [[False, "vanilla"], [True, "DCRM"]]},
        "runs": runs}))
    return tmp_path


def test_mean_std_by_hand():
    s = agg.mean_std([0.50, 0.54, 0.58])
    assert s.n == 3 and s.mean == pytest.approx(54.0) and s.std == pytest.approx(4.0)
    s = agg.mean_std([0.2, None, 0.4, float("nan")])
    assert s.n == 2 and s.mean == pytest.approx(30.0) and s.std == pytest.approx(math.sqrt(200))
    s = agg.mean_std([0.6])
    assert (s.mean, s.std, s.n) == (pytest.approx(60.0), None, 1)
    assert agg.mean_std([None]) == agg.Stat(None, None, 0)


def test_summarise_groups_and_statistics(sweep_dir):
    summary = agg.aggregate(sweep_dir)
    assert [g.label for g in summary.groups] == ["BiSeNet / vanilla", "BiSeNet / DCRM"]
    van, dcrm = summary.groups
    assert van.runs == ("v/seed=0", "v/seed=1", "v/seed=2")
    assert van.miou.mean == pytest.approx(54.0) and van.miou.std == pytest.approx(4.0)
    assert van.iou["Asphalt road"].n == 2
    assert van.iou["Asphalt road"].std == pytest.approx(14.142135623730951)
    assert van.iou["Grass"].mean == pytest.approx(10.0) and van.iou["Grass"].std == pytest.approx(0)
    assert dcrm.runs == ("d/seed=0",) and dcrm.miou.std is None
    assert summary.class_names == ("Asphalt road", "Grass") and summary.split == "test"
    assert [r.state for r in summary.results] == ["done"] * 4 + ["failed", "pending"]


def test_summary_files(sweep_dir):
    agg.aggregate(sweep_dir)
    md = (sweep_dir / "summary.md").read_text()
    assert "| model.name / dcrm.enabled | n | mIoU | Asphalt road | Grass |" in md
    assert "| BiSeNet / vanilla | 3 | 54.00 ± 4.00 | 30.00 ± 14.14 (n=2) | 10.00 ± 0.00 |" in md
    assert "| BiSeNet / DCRM | 1 | **60.00** | **70.00** | **30.00** |" in md
    assert "| d/seed=1 | failed |  |" in md and "RuntimeError: out of memory" in md
    assert "| v/seed=0 | done | 50.00 | 1.50 |" in md and "| v/seed=1 | done | 54.00 |  |" in md
    rows = list(csv.DictReader((sweep_dir / "summary.csv").open()))
    assert [r["group"] for r in rows] == ["BiSeNet / vanilla", "BiSeNet / DCRM"]
    assert rows[0]["model.name"] == "bisenet" and rows[0]["model.dcrm.enabled"] == "false"
    assert float(rows[0]["mIoU mean (%)"]) == pytest.approx(54.0)
    assert float(rows[0]["mIoU std (%)"]) == pytest.approx(4.0)
    assert rows[0]["Asphalt road n"] == "2" and rows[0]["n"] == "3"
    assert rows[1]["mIoU std (%)"] == "" and rows[1]["mIoU n"] == "1"
    png = (sweep_dir / "summary.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000


def test_without_sweep_json_groups_by_differing_keys(tmp_path, capsys):
    for i, (enabled, miou) in enumerate([(False, 0.4), (False, 0.6), (True, 0.7)]):
        write_run(tmp_path, f"run{i}/seed={i}",
                  {"model.dcrm.enabled": enabled, "seed": i, "data.root": f"/d{i}"},
                  ev(miou, miou, miou))
    assert agg.main([str(tmp_path)]) == 0
    out = capsys.readouterr().out
    # seed and data.root differ too but are not experiment factors.
    assert "| dcrm.enabled | n |" in out
    assert "| dcrm.enabled=False | 2 | 50.00 ± 14.14 |" in out
    assert "| dcrm.enabled=True | 1 | **70.00** |" in out
    assert agg.main([str(tmp_path / "missing")]) == 2


def test_no_finished_run_writes_a_summary_without_plot(tmp_path):
    (tmp_path / "sweep.json").write_text(json.dumps({"name": "empty", "group_by": None,
                                                     "runs": [{"name": "a/seed=0", "group": "a",
                                                               "state": "pending"}]}))
    summary = agg.aggregate(tmp_path)
    assert summary.groups == ()
    assert "No run has finished yet." in (tmp_path / "summary.md").read_text()
    assert not (tmp_path / "summary.png").exists()


def test_classes_follow_the_class_table_order(tmp_path):
    # eval.json is written with sorted keys; the table shows the classes in index order.
    iou = {"Asphalt road": 0.5, "Non-traversable": 0.25, "Non-traversable curb": 0.75, "Zz": 0.1}
    write_run(tmp_path, "r/seed=0", {"seed": 0}, {"miou": 0.4, "iou": iou, "num_images": 1})
    summary = agg.aggregate(tmp_path)
    assert summary.class_names == ("Non-traversable", "Asphalt road", "Non-traversable curb", "Zz")
    assert summary.groups[0].iou["Non-traversable curb"].mean == pytest.approx(75.0)


def test_safety_table_from_stored_and_older_eval_files(tmp_path):
    """Two seeds of one row: one eval.json with its traversability section, one written before
    it (only the confusion matrix): both count, the older one through the table's flags."""
    import numpy as np

    from sfs_jax import classes, metrics

    table = classes.SFS_CLASSES
    names, curb = table.names, table.index("Non-traversable curb")
    sidewalk = table.index("Sidewalk")
    shares = []
    for seed, wrong in enumerate((10, 30)):  # of 100 curb pixels, `wrong` called sidewalk
        cm = np.diag(np.full(len(names), 100))
        cm[curb, curb], cm[curb, sidewalk] = 100 - wrong, wrong
        summary = metrics.summarize(cm, names, table.traversable)
        shares.append(summary["traversability"]["unsafe"])
        if seed == 1:
            del summary["traversability"]
        write_run(tmp_path, f"r/seed={seed}", {"seed": seed}, {**summary, "num_images": 1})
    summary = agg.aggregate(tmp_path)
    (group,) = summary.groups
    assert group.unsafe_per_class["Non-traversable curb"].mean == pytest.approx(20.0)
    assert group.unsafe_per_class["Non-traversable"].mean == pytest.approx(0.0)
    assert group.unsafe.mean == pytest.approx(50 * sum(shares)) and group.unsafe.n == 2
    md = (tmp_path / "summary.md").read_text()
    assert "## Traversability" in md
    assert "| all non-traversable | Non-traversable | Asphalt road | Non-traversable curb |" in md
    assert "20.00 ± 14.14" in md.split("## Traversability")[1]
    rows = list(csv.DictReader((tmp_path / "summary.csv").open()))
    assert float(rows[0]["unsafe: Non-traversable curb mean (%)"]) == pytest.approx(20.0)
